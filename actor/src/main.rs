//! `actor --count N --learner ADDR [--transport shm|grpc]`: start and supervise N actor processes.

use anyhow::{Context, bail};
use clap::{Args, Parser, Subcommand};
use pedreg_actor::demonstrations::Demonstrations;
use pedreg_actor::schedule::EpsilonSchedule;
use pedreg_actor::shaping::Shaping;
use pedreg_actor::supervisor::{SUPERVISOR_PID_ENV, SupervisorConfig, SupervisorStats, supervise};
use pedreg_actor::worker::{self, Transport, WorkerConfig};
use pedreg_sim::ShapingPotential;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(
    name = "actor",
    version,
    about = "Run N pedreg actor processes that feed a learner"
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    log: pedreg_cli::LogArgs,
    /// Number of actor processes to start and supervise (1..=256).
    #[arg(long, default_value_t = 1, env = "PEDREG_ACTORS")]
    count: u32,
    /// Seconds without a heartbeat after which an actor counts as hung and is replaced.
    #[arg(long, default_value_t = 60.0, env = "PEDREG_HANG_TIMEOUT_S")]
    hang_timeout_s: f64,
    /// Stop after this many seconds and print a JSON summary of throughput and time split on
    /// stdout (0: run until Ctrl-C or SIGTERM). Used by scripts/bench-actors.sh.
    #[arg(long, default_value_t = 0.0)]
    duration_s: f64,
    #[command(flatten)]
    common: Common,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// One actor process (started by the supervisor; not for direct use).
    #[command(hide = true)]
    Worker {
        #[arg(long)]
        index: u32,
        #[arg(long)]
        count: u32,
        #[command(flatten)]
        common: Common,
    },
}

#[derive(Args, Debug, Clone)]
struct Common {
    /// The learner's gRPC address (host:port or http://host:port).
    #[arg(long, default_value = "http://127.0.0.1:50051", env = "PEDREG_LEARNER")]
    learner: String,
    /// The actor (write) token, if the learner checks tokens.
    #[arg(long, env = "PEDREG_ACTOR_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// PEM CA certificate that signed a TLS learner's certificate: connect over https (a bare
    /// host:port then means https://host:port).
    #[arg(long, env = "PEDREG_TLS_CA")]
    tls_ca: Option<std::path::PathBuf>,
    /// How transitions travel: shm (iceoryx2, learner on this host) or grpc. Default: shm when the
    /// learner's address is loopback, grpc otherwise.
    #[arg(long, value_enum, env = "PEDREG_TRANSPORT")]
    transport: Option<Transport>,
    /// iceoryx2 service name the learner's replay subscribes to.
    #[arg(long, default_value = pedreg_replay::DEFAULT_SHM_SERVICE, env = "PEDREG_SHM_SERVICE")]
    shm_service: String,
    /// Environments simulated by each actor process, batched through one inference (1..=64).
    #[arg(long, default_value_t = 1, env = "PEDREG_ENVS_PER_ACTOR")]
    envs_per_actor: u32,
    /// The run's seed; actor i's seed is derived from it and i.
    #[arg(long, default_value_t = 0, env = "PEDREG_RUN_SEED")]
    run_seed: u64,
    /// Decisions (simulated seconds) per episode (1..=3600).
    #[arg(long, default_value_t = 400, env = "PEDREG_EPISODE_SECONDS")]
    seconds: u32,
    /// The simulator's named calibration (see `sim run --help`).
    #[arg(long, default_value_t = pedreg_sim::Calibration::default(), env = "PEDREG_CALIBRATION")]
    calibration: pedreg_sim::Calibration,
    /// Exploration: the paper's epoch schedule or Ape-X's per-actor constant ε.
    #[arg(long, value_enum, default_value_t = Exploration::Paper, env = "PEDREG_EXPLORATION")]
    exploration: Exploration,
    /// Episodes per environment before the actor exits, counted from episode 0 (0: until
    /// stopped).
    #[arg(long, default_value_t = 0)]
    max_episodes: u64,
    /// Each worker's first episode number: ε under the paper's schedule and the crowds' seeds
    /// follow from it, so a resumed run goes on instead of replaying its start (`learner serve
    /// --resume` passes the run's next one; the supervisor, a restarted worker's).
    #[arg(long, default_value_t = 0)]
    first_episode: u64,
    /// Actor id of this host's first process: its N processes are actors K .. K+N-1 (actor ids
    /// and seeds). Give each actor host of a fleet its own range (host h: h*N); ε still uses the
    /// process's place 0 .. N-1 on this host.
    #[arg(long, default_value_t = 0, env = "PEDREG_FIRST_INDEX")]
    first_index: u32,
    /// This host's place in a fleet of actor hosts: sets --first-index to H * --count (for
    /// Kubernetes, the StatefulSet pod index).
    #[arg(long, env = "PEDREG_HOST_INDEX", conflicts_with = "first_index")]
    host_index: Option<u32>,
    /// Share of the episodes (0..=1) that the pilot drives instead of the network: it follows
    /// the HRI map of the episode's ratio (--pilot-map) to the map's best cells, with the actor's
    /// ε of random moves. Episodes of ratios without a map are the network's.
    #[arg(long, default_value_t = 0.0, env = "PEDREG_PILOT_SHARE")]
    pilot_share: f64,
    /// An HRI map for the pilot, as RATIO=FILE from `sim hri-map` (repeatable).
    #[arg(long = "pilot-map", value_name = "RATIO=FILE")]
    pilot_maps: Vec<String>,
    /// Another share for one ratio, RATIO=SHARE (repeatable; a training ratio with a --pilot-map).
    #[arg(long = "pilot-ratio-share", value_name = "RATIO=SHARE")]
    pilot_ratio_shares: Vec<String>,
    /// ε of the pilot's episodes (0..=1) instead of --exploration's, so that the pilot
    /// demonstrates from the start (the paper's schedule keeps ε = 1 for 250 episodes).
    #[arg(long, env = "PEDREG_PILOT_EPSILON")]
    pilot_epsilon: Option<f32>,
    /// Share of the episodes (0..=1) whose ratio switches once, as in the paper's case 3: at a
    /// second in the episode's middle half, to another training ratio (0: none switch).
    #[arg(long, default_value_t = 0.0)]
    switch_share: f64,
    /// Share of the episodes (0..=1) that start within 0.4 m of one of the paper's two starts,
    /// [0.4, 2] or [3.4, 7.4], instead of anywhere on the grid (0: every start uniform).
    #[arg(long, default_value_t = 0.0)]
    paper_start_share: f64,
    /// Scale β of the reward shaping by the --pilot-map maps (0: none): each move's reward gains
    /// γ Φ(after) − Φ(before), Φ being β × the map's per-second gain at the robot's cell over
    /// 1 − γ. It leaves the best policy as it was and credits a move when it is made.
    #[arg(long, default_value_t = 0.0)]
    shaping: f64,
    /// γ of the shaping: the learner's discount, so that the terms telescope in its returns.
    #[arg(long, default_value_t = 0.99)]
    shaping_gamma: f64,
    /// Shape only this ratio's phases (repeatable; a ratio with a --pilot-map). None: every
    /// ratio with a map.
    #[arg(long = "shaping-ratio", value_name = "RATIO")]
    shaping_ratios: Vec<String>,
    /// What Φ is worth: staying on the cell (cell), driving the pilot's route from it to the
    /// map's best cells (route), which rises along the route across worse cells, or minus the
    /// pilot's moves from it to those cells, each worth the map's best gain (moves).
    #[arg(long, default_value_t = ShapingPotential::Cell)]
    shaping_potential: ShapingPotential,
    /// Another potential for one ratio, RATIO=POTENTIAL, e.g. 1:3=route (repeatable; a ratio
    /// with a --pilot-map).
    #[arg(long = "shaping-potential-ratio", value_name = "RATIO=POTENTIAL")]
    shaping_potential_ratios: Vec<String>,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum Exploration {
    Paper,
    ApeX,
}

impl Common {
    /// `index` is the actor id (`first_index` + the process's place on this host).
    fn worker_config(&self, index: u32, count: u32) -> anyhow::Result<WorkerConfig> {
        if index < self.first_index || index - self.first_index >= count {
            bail!(
                "--index {index} is outside this host's actors {} .. {}",
                self.first_index,
                u64::from(self.first_index) + u64::from(count)
            );
        }
        if !(1..=64).contains(&self.envs_per_actor) {
            bail!(
                "--envs-per-actor {} is out of range: use 1..=64",
                self.envs_per_actor
            );
        }
        if !(1..=3600).contains(&self.seconds) {
            bail!("--seconds {} is out of range: use 1..=3600", self.seconds);
        }
        for (flag, share) in [
            ("--switch-share", self.switch_share),
            ("--paper-start-share", self.paper_start_share),
        ] {
            if !(0.0..=1.0).contains(&share) {
                bail!("{flag} {share} is out of range: use 0..=1");
            }
        }
        let tls_ca = self
            .tls_ca
            .as_deref()
            .map(pedreg_proto::client::read_ca_pem)
            .transpose()?;
        let learner = normalise_address(&self.learner, tls_ca.is_some())?;
        let transport = self.transport.unwrap_or(if is_loopback(&learner) {
            Transport::Shm
        } else {
            Transport::Grpc
        });
        // A ratio share without its map is refused, not ignored.
        let demonstrations = if self.pilot_share > 0.0
            || !self.pilot_maps.is_empty()
            || !self.pilot_ratio_shares.is_empty()
        {
            let demos = Demonstrations::load(self.pilot_share, &self.pilot_maps)
                .and_then(|d| d.with_ratio_shares(&self.pilot_ratio_shares))
                .and_then(|d| d.with_epsilon(self.pilot_epsilon))
                .map_err(anyhow::Error::msg)?;
            Some(Arc::new(demos))
        } else {
            None
        };
        let shaping = if self.shaping == 0.0 {
            if !self.shaping_ratios.is_empty() {
                anyhow::bail!("--shaping-ratio shapes nothing without --shaping β above 0");
            }
            if self.shaping_potential != ShapingPotential::Cell
                || !self.shaping_potential_ratios.is_empty()
            {
                anyhow::bail!(
                    "--shaping-potential and --shaping-potential-ratio shape nothing without --shaping β above 0"
                );
            }
            None
        } else {
            let ratio_worths = self
                .shaping_potential_ratios
                .iter()
                .map(|spec| {
                    ShapingPotential::parse_for_ratio(spec)
                        .map_err(|e| anyhow::anyhow!("--shaping-potential-ratio {spec:?}: {e}"))
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            // A ratio that --shaping-ratio leaves out would take its potential to no phase.
            if let Some((ratio, _)) = ratio_worths.iter().find(|(r, _)| {
                !self.shaping_ratios.is_empty()
                    && !self.shaping_ratios.iter().any(|s| s.parse() == Ok(*r))
            }) {
                anyhow::bail!(
                    "--shaping-potential-ratio {ratio} is not a --shaping-ratio, so nothing is shaped by it: add --shaping-ratio {ratio} or drop it"
                );
            }
            let shaping = Shaping::load(
                self.shaping,
                self.shaping_gamma,
                self.shaping_potential,
                &ratio_worths,
                &self.pilot_maps,
            )
            .and_then(|s| s.only(&self.shaping_ratios))
            .map_err(anyhow::Error::msg)?;
            Some(Arc::new(shaping))
        };
        let schedule = match self.exploration {
            Exploration::Paper => EpsilonSchedule::PAPER,
            Exploration::ApeX => EpsilonSchedule::APE_X,
        };
        Ok(WorkerConfig {
            index,
            first_index: self.first_index,
            count,
            learner,
            token: self.token.clone(),
            tls_ca,
            transport,
            shm_service: self.shm_service.clone(),
            envs: self.envs_per_actor,
            run_seed: self.run_seed,
            seconds: self.seconds,
            calibration: self.calibration,
            schedule,
            max_episodes: self.max_episodes,
            first_episode: self.first_episode,
            demonstrations,
            switch_share: self.switch_share,
            paper_start_share: self.paper_start_share,
            shaping,
        })
    }

    /// The flags that reproduce this configuration in a worker process.
    fn to_args(&self) -> Vec<String> {
        let mut args = vec![
            format!("--learner={}", self.learner),
            format!("--shm-service={}", self.shm_service),
            format!("--envs-per-actor={}", self.envs_per_actor),
            format!("--run-seed={}", self.run_seed),
            format!("--seconds={}", self.seconds),
            format!("--calibration={}", self.calibration),
            format!("--max-episodes={}", self.max_episodes),
            format!("--first-index={}", self.first_index),
            format!(
                "--exploration={}",
                match self.exploration {
                    Exploration::Paper => "paper",
                    Exploration::ApeX => "ape-x",
                }
            ),
        ];
        if let Some(ca) = &self.tls_ca {
            args.push(format!("--tls-ca={}", ca.display()));
        }
        args.push(format!("--pilot-share={}", self.pilot_share));
        args.extend(self.pilot_maps.iter().map(|m| format!("--pilot-map={m}")));
        args.extend(
            self.pilot_ratio_shares
                .iter()
                .map(|s| format!("--pilot-ratio-share={s}")),
        );
        if let Some(e) = self.pilot_epsilon {
            args.push(format!("--pilot-epsilon={e}"));
        }
        args.push(format!("--switch-share={}", self.switch_share));
        args.push(format!("--paper-start-share={}", self.paper_start_share));
        args.push(format!("--shaping={}", self.shaping));
        args.push(format!("--shaping-gamma={}", self.shaping_gamma));
        args.extend(
            self.shaping_ratios
                .iter()
                .map(|r| format!("--shaping-ratio={r}")),
        );
        args.push(format!("--shaping-potential={}", self.shaping_potential));
        args.extend(
            self.shaping_potential_ratios
                .iter()
                .map(|p| format!("--shaping-potential-ratio={p}")),
        );
        if let Some(transport) = self.transport {
            args.push(format!(
                "--transport={}",
                if transport == Transport::Shm {
                    "shm"
                } else {
                    "grpc"
                }
            ));
        }
        // The token travels in the environment, not on the command line, where `ps` would show it.
        args
    }
}

/// `address` as a URL (see [`pedreg_proto::client::url`]), checked to have a host and a port.
fn normalise_address(address: &str, tls: bool) -> anyhow::Result<String> {
    let with_scheme = pedreg_proto::client::url(address, tls);
    let uri: http_uri::Uri = with_scheme
        .parse()
        .with_context(|| format!("--learner {address:?} is not an address; use host:port"))?;
    if uri.host().is_none() || uri.port_u16().is_none() {
        bail!("--learner {address:?} needs a host and a port, e.g. 127.0.0.1:50051");
    }
    Ok(with_scheme)
}

fn is_loopback(address: &str) -> bool {
    let host = address
        .parse::<http_uri::Uri>()
        .ok()
        .and_then(|u| u.host().map(|h| h.trim_matches(['[', ']']).to_string()));
    match host.as_deref() {
        Some("localhost") => true,
        Some(h) => h
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback()),
        None => false,
    }
}

mod http_uri {
    pub use tonic::codegen::http::Uri;
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    cli.log.init();
    pedreg_cli::run("actor", || run(cli))
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Some(Command::Worker {
            index,
            count,
            common,
        }) => {
            let config = common.worker_config(index, count)?;
            let stop = Arc::new(AtomicBool::new(false));
            for signal in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
                signal_hook::flag::register(signal, stop.clone())
                    .context("cannot install signal handlers")?;
            }
            stop_with_supervisor(&stop);
            let times = worker::run(config, stop)?;
            tracing::info!(actor = index, steps = times.steps, "actor exiting");
            Ok(())
        }
        None => {
            let mut cli = cli;
            if !(1..=256).contains(&cli.count) {
                bail!("--count {} is out of range: use 1..=256", cli.count);
            }
            if let Some(host) = cli.common.host_index.take() {
                cli.common.first_index = host.checked_mul(cli.count).with_context(|| {
                    format!(
                        "--host-index {host} * --count {} overflows the actor ids",
                        cli.count
                    )
                })?;
            }
            if !(cli.hang_timeout_s.is_finite() && cli.hang_timeout_s >= 1.0) {
                bail!("--hang-timeout-s {} must be at least 1", cli.hang_timeout_s);
            }
            if !(cli.duration_s.is_finite() && cli.duration_s >= 0.0) {
                bail!(
                    "--duration-s {} must be a number of seconds >= 0",
                    cli.duration_s
                );
            }
            if cli.common.first_index.checked_add(cli.count).is_none() {
                bail!(
                    "--first-index {} + --count {} overflows the actor ids",
                    cli.common.first_index,
                    cli.count
                );
            }
            // Validate once here, so a bad flag fails now rather than in N restarting children.
            let first = cli
                .common
                .worker_config(cli.common.first_index, cli.count)?;
            tracing::info!(count = cli.count, first_index = first.index, learner = %first.learner, transport = ?first.transport, "starting actors");
            let exe = std::env::current_exe().context("cannot find the actor executable")?;
            let (common, count, log) = (cli.common.clone(), cli.count, cli.log);
            let first_index = cli.common.first_index;
            let config = SupervisorConfig {
                count,
                worker_command: Arc::new(move |index, first_episode| {
                    let mut args = vec![
                        "worker".into(),
                        format!("--index={}", first_index + index),
                        format!("--count={count}"),
                        format!("--first-episode={first_episode}"),
                    ];
                    args.extend(common.to_args());
                    args.extend(log.to_args());
                    (exe.clone(), args)
                }),
                first_episode: cli.common.first_episode,
                hang_timeout: Duration::from_secs_f64(cli.hang_timeout_s),
                // A stopping worker flushes its sink (up to 5 s over shared memory) and writes its
                // exit report; 2 s killed workers mid-flush on a loaded 2-core machine.
                grace: Duration::from_secs(10),
                backoff_initial: Duration::from_millis(250),
                backoff_max: Duration::from_secs(4),
                healthy_after: Duration::from_secs(30),
            };
            let runtime = tokio::runtime::Runtime::new()?;
            let duration = (cli.duration_s > 0.0).then(|| Duration::from_secs_f64(cli.duration_s));
            let stats = Arc::new(SupervisorStats::default());
            let supervised = stats.clone();
            runtime.block_on(async move {
                let shutdown = tokio_util::sync::CancellationToken::new();
                let signals = shutdown.clone();
                if let Some(duration) = duration {
                    let timer = shutdown.clone();
                    tokio::spawn(async move {
                        tokio::time::sleep(duration).await;
                        timer.cancel();
                    });
                }
                // Installed before the workers start, so an early SIGTERM stops them cleanly.
                let caught = pedreg_proto::shutdown::ShutdownSignals::install()
                    .expect("installing the SIGINT/SIGTERM handlers");
                tokio::spawn(async move {
                    caught.recv().await;
                    tracing::info!("stopping actors");
                    signals.cancel();
                });
                supervise(config, shutdown, supervised).await;
            });
            if duration.is_some() {
                println!("{}", summary(&stats, count));
            }
            Ok(())
        }
    }
}

/// Throughput and time split of a timed run, as one JSON line.
fn summary(stats: &SupervisorStats, count: u32) -> String {
    let slots = stats.slots.lock().expect("slots lock");
    let rates: Vec<f64> = slots.iter().map(|s| s.rate().unwrap_or(0.0)).collect();
    let mut ns = [0u64; 4];
    for beat in slots.iter().filter_map(|s| s.last.map(|(_, b)| b)) {
        ns[0] += beat.step_ns.saturating_sub(beat.render_ns);
        ns[1] += beat.render_ns;
        ns[2] += beat.infer_ns;
        ns[3] += beat.send_ns;
    }
    let total = ns.iter().sum::<u64>().max(1) as f64;
    let adoption = stats.adoption.lock().expect("adoption lock");
    serde_json::json!({
        "actors": count,
        "steps_per_s_total": rates.iter().sum::<f64>(),
        "steps_per_s_per_actor": rates,
        "share_simulate": ns[0] as f64 / total,
        "share_render": ns[1] as f64 / total,
        "share_infer": ns[2] as f64 / total,
        "share_send": ns[3] as f64 / total,
        "restarts": stats.restarts.load(std::sync::atomic::Ordering::Relaxed),
        // From the learner publishing weights to an actor acting with them (ms; one clock).
        "weights_adopted": adoption.count,
        "adoption_ms_p50": adoption.quantile(0.5),
        "adoption_ms_p99": adoption.quantile(0.99),
        "adoption_ms_max": adoption.quantile(1.0),
    })
    .to_string()
}

/// Makes the kernel send this worker SIGTERM when its supervisor dies, even by SIGKILL, so no
/// worker outlives it; and stops at once if the supervisor is already gone.
fn stop_with_supervisor(stop: &AtomicBool) {
    // SAFETY: prctl(PR_SET_PDEATHSIG) only sets a flag of the calling process.
    unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) };
    let expected = std::env::var(SUPERVISOR_PID_ENV)
        .ok()
        .and_then(|p| p.parse::<u32>().ok());
    if expected.is_some_and(|pid| pid != std::os::unix::process::parent_id()) {
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn common(flags: &[&str]) -> Common {
        let cli = Cli::try_parse_from(std::iter::once("actor").chain(flags.iter().copied()))
            .expect("flags parse");
        cli.common
    }

    #[test]
    fn shares_outside_0_to_1_are_refused_by_name() {
        for flag in ["--switch-share", "--paper-start-share"] {
            let err = common(&[&format!("{flag}=1.5")])
                .worker_config(0, 1)
                .expect_err("share 1.5")
                .to_string();
            assert!(err.contains(flag) && err.contains("0..=1"), "{err}");
        }
    }

    #[test]
    fn the_workers_get_the_supervisors_start_share() {
        let supervisor = common(&["--paper-start-share=0.25"]);
        let args = supervisor.to_args();
        let worker = common(&args.iter().map(String::as_str).collect::<Vec<_>>());
        let config = worker.worker_config(0, 1).expect("a valid configuration");
        assert_eq!(config.paper_start_share, 0.25);
    }

    #[test]
    fn the_workers_get_the_supervisors_shaping_and_it_needs_a_map() {
        let supervisor = common(&[
            "--shaping=0.5",
            "--shaping-gamma=0.95",
            "--pilot-map=2:1=../docs/hri/2-1/map.csv",
            "--shaping-ratio=2:1",
            "--shaping-potential=route",
            "--shaping-potential-ratio=2:1=moves",
        ]);
        let args = supervisor.to_args();
        assert!(
            args.contains(&"--shaping-potential-ratio=2:1=moves".to_string()),
            "{args:?}"
        );
        assert!(args.contains(&"--shaping=0.5".to_string()), "{args:?}");
        assert!(
            args.contains(&"--shaping-potential=route".to_string()),
            "{args:?}"
        );
        assert!(
            args.contains(&"--shaping-ratio=2:1".to_string()),
            "{args:?}"
        );
        assert!(
            args.contains(&"--shaping-gamma=0.95".to_string()),
            "{args:?}"
        );
        let worker = common(&args.iter().map(String::as_str).collect::<Vec<_>>());
        assert!(worker.worker_config(0, 1).unwrap().shaping.is_some());
        assert!(common(&[]).worker_config(0, 1).unwrap().shaping.is_none());
        let err = common(&["--shaping=0.5"])
            .worker_config(0, 1)
            .expect_err("no map")
            .to_string();
        assert!(err.contains("--pilot-map"), "{err}");
        let err = common(&[
            "--shaping=0.5",
            "--pilot-map=2:1=../docs/hri/2-1/map.csv",
            "--shaping-ratio=5:1",
        ])
        .worker_config(0, 1)
        .expect_err("a shaped ratio without a map")
        .to_string();
        assert!(err.contains("--shaping-ratio 5:1"), "{err}");
        let err = common(&["--shaping-potential=route"])
            .worker_config(0, 1)
            .expect_err("a potential without shaping")
            .to_string();
        assert!(err.contains("--shaping-potential"), "{err}");
        let map = "--pilot-map=2:1=../docs/hri/2-1/map.csv";
        let refused = |flags: &[&str]| {
            let mut all = vec!["--shaping=0.5", map];
            all.extend_from_slice(flags);
            common(&all).worker_config(0, 1).unwrap_err().to_string()
        };
        let err = refused(&["--shaping-potential-ratio=2:1=path"]);
        assert!(
            err.contains("--shaping-potential-ratio \"2:1=path\""),
            "{err}"
        );
        let err = refused(&["--shaping-potential-ratio=5:1=moves"]);
        assert!(err.contains("--pilot-map 5:1=FILE"), "{err}");
        let err = refused(&["--shaping-ratio=2:1", "--shaping-potential-ratio=1:3=moves"]);
        assert!(err.contains("not a --shaping-ratio"), "{err}");
    }
}
