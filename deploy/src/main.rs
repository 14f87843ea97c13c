//! `deploy`: the robot side of pedreg.
//!
//! - `deploy run`: weights from the learner (or a file), one decision per image from the
//!   simulator, a PNG directory or a PNG stream; or the learner's planner RPC.
//! - `deploy eval`: the paper's evaluation with baselines; a table (Markdown, CSV) and plots.
//! - `deploy bench`: decision latency (PNG decode + network) per backend.
//! - `deploy frames`: renders simulator frames to PNG files (a stand-in camera feed).

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use pedreg_deploy::{
    BackendKind, Case, DeployError, EvalPlan, FeedConfig, FeedStatus, FrameSource, NetConfig,
    Planner, PngDir, PngStream, Policy, RemotePlanner, Weights, WeightsFeed, boundary_starts,
    decode_png, encode_png, oracle_position, paper_starts, plots, random_weights, read_hri_map,
    read_weights, summarize, table_csv, table_markdown,
};
use pedreg_sim::{Calibration, Env, Ratio, RobotMode, Scenario, SimConfig};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Parser, Debug)]
#[command(
    name = "deploy",
    version,
    about = "The robot side of pedreg: plan, evaluate, benchmark"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Plan online: one image in, one of up/down/left/right out, with Q-values.
    Run(RunArgs),
    /// The paper's evaluation (cases 1-3) for policies and baselines: table and plots.
    Eval(EvalArgs),
    /// Decision latency (image decoding included) of each backend on one core.
    Bench(BenchArgs),
    /// Writes simulator frames as PNG files, the format `run --source png-dir` reads.
    Frames(FramesArgs),
}

#[derive(Args, Debug)]
struct RunArgs {
    /// The learner (`host:port` or URL) to fetch weights from (get, then subscribe).
    #[arg(long, env = "PEDREG_LEARNER")]
    learner: Option<String>,
    /// Robot (read-only) token for the learner.
    #[arg(long, env = "PEDREG_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// PEM CA certificate that signed a TLS learner's certificate (then host:port means https).
    #[arg(long, env = "PEDREG_TLS_CA", requires = "learner")]
    tls_ca: Option<PathBuf>,
    /// A safetensors checkpoint instead of the learner.
    #[arg(long, conflicts_with = "learner")]
    weights: Option<PathBuf>,
    /// `local`: run the network here; `remote`: ask the learner's planner RPC for each decision.
    #[arg(long, default_value = "local", env = "PEDREG_PLANNER")]
    planner: String,
    /// Network backend for local planning: `pure` (no libtorch) or `tch`.
    #[arg(long, default_value = "pure", env = "PEDREG_BACKEND")]
    backend: String,
    /// Image source: `sim`, `png-dir` (with --frames DIR) or `png-stream` (PNG files on stdin).
    #[arg(long, default_value = "sim")]
    source: String,
    /// Directory of PNG frames, read in name order.
    #[arg(long)]
    frames: Option<PathBuf>,
    /// Keep watching the frame directory for new files.
    #[arg(long)]
    follow: bool,
    /// Simulator: inflow ratio q1:q2.
    #[arg(long, default_value = "1:3")]
    ratio: String,
    /// Simulator: robot start `x,y` in metres on the 0.2 m grid.
    #[arg(long, default_value = "0.4,2")]
    start: String,
    /// Simulator: episode seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Simulator: the named calibration (see `sim run --help`).
    #[arg(long, default_value_t = Calibration::default(), env = "PEDREG_CALIBRATION")]
    calibration: Calibration,
    /// Simulator: episode length in seconds.
    #[arg(long, default_value_t = 400)]
    seconds: u32,
    /// Image side in pixels (the network's input size).
    #[arg(long, default_value_t = 200, env = "PEDREG_RESOLUTION")]
    resolution: u32,
    /// Milliseconds between decisions (1000: the paper's one per second; 0: as fast as possible).
    #[arg(long, default_value_t = 1000)]
    period_ms: u64,
    /// Stop after this many decisions (0: when the source ends).
    #[arg(long, default_value_t = 0)]
    steps: u64,
    /// Seconds to wait for the first weights from the learner (0: forever).
    #[arg(long, default_value_t = 0)]
    wait_weights: u64,
    /// Print one JSON object per decision instead of a text line.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct EvalArgs {
    /// A policy to evaluate: `checkpoint:FILE`, `learner:ADDR` (uses --token) or `untrained[:SEED]`.
    #[arg(long = "policy")]
    policies: Vec<String>,
    /// Token for `learner:` policies.
    #[arg(long, env = "PEDREG_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// PEM CA certificate of a TLS learner, for `learner:` policies.
    #[arg(long, env = "PEDREG_TLS_CA")]
    tls_ca: Option<PathBuf>,
    /// Baselines: any of `none` (no robot), `random`, `oracle` (needs --hri-map), comma separated.
    #[arg(long, default_value = "none,random,oracle")]
    baselines: String,
    /// A robot fixed at `x,y` (repeatable).
    #[arg(long = "fixed")]
    fixed: Vec<String>,
    /// An HRI map from `sim hri-map`, as `FILE` (with a ratio column) or `RATIO=FILE` (repeatable).
    #[arg(long = "hri-map")]
    hri_maps: Vec<String>,
    /// Cases to run, comma separated.
    #[arg(long, default_value = "1,2,3")]
    cases: String,
    /// Runs per (case, policy, start), each with its own seed.
    #[arg(long, default_value_t = 10)]
    runs: u32,
    /// Shorten episodes: cases 1 and 2 last this long, case 3 1.5 times as long.
    #[arg(long)]
    seconds: Option<u32>,
    /// Random boundary start positions besides [0.4, 2] and [3.4, 7.4].
    #[arg(long, default_value_t = 10)]
    boundary_starts: usize,
    /// Seed of the crowds and the boundary starts.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Observation side in pixels.
    #[arg(long, default_value_t = 200, env = "PEDREG_RESOLUTION")]
    resolution: u32,
    /// The simulator's named calibration (see `sim run --help`); every --hri-map must have been
    /// made with it.
    #[arg(long, default_value_t = Calibration::default(), env = "PEDREG_CALIBRATION")]
    calibration: Calibration,
    /// Worker threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Output directory for results.md, results.csv, episodes.csv and the plots.
    #[arg(long, default_value = "eval-out")]
    out: PathBuf,
    /// No plots, only the tables.
    #[arg(long)]
    no_plots: bool,
}

#[derive(Args, Debug)]
struct BenchArgs {
    /// Backends to time, comma separated (`pure`, `tch`).
    #[arg(long, default_value = "pure,tch")]
    backends: String,
    /// Image side in pixels.
    #[arg(long, default_value_t = 200)]
    size: u32,
    /// Decisions to time per backend.
    #[arg(long, default_value_t = 2000)]
    iters: usize,
}

#[derive(Args, Debug)]
struct FramesArgs {
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value = "1:3")]
    ratio: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 20)]
    count: u32,
    #[arg(long, default_value_t = 200)]
    resolution: u32,
    /// A fixed robot at `x,y` in the frames.
    #[arg(long)]
    robot: Option<String>,
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Run(a) => run(a),
        Command::Eval(a) => eval(a),
        Command::Bench(a) => bench(a),
        Command::Frames(a) => frames(a),
    }
}

fn parse_xy(text: &str) -> Result<(f32, f32)> {
    let (x, y) = text
        .split_once(',')
        .with_context(|| format!("position {text:?} must be `x,y` in metres, e.g. 0.4,2"))?;
    let parse = |v: &str| {
        v.trim()
            .parse::<f32>()
            .with_context(|| format!("{v:?} in position {text:?} is not a number"))
    };
    Ok((parse(x)?, parse(y)?))
}

fn parse_ratio(text: &str) -> Result<Ratio> {
    Ok(text.parse::<Ratio>()?)
}

// ------------------------------------------------------------------------------------------
// deploy run

enum Source {
    Sim { env: Box<Env>, steps_left: u32 },
    Frames(Box<dyn FrameSource>),
}

enum Brain {
    Local(Planner),
    Remote(Box<RemotePlanner>),
}

fn run(a: RunArgs) -> Result<()> {
    let backend: BackendKind = a.backend.parse()?;
    let remote = match a.planner.as_str() {
        "local" => false,
        "remote" => true,
        other => bail!("--planner {other:?} is unknown; use `local` or `remote`"),
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    let tls_ca = a
        .tls_ca
        .as_deref()
        .map(pedreg_proto::client::read_ca_pem)
        .transpose()?;
    let feed_config = a
        .learner
        .as_ref()
        .map(|addr| FeedConfig::new(addr.clone(), a.token.clone()).with_tls_ca(tls_ca));
    let mut feed = None;
    let mut brain = if remote {
        let config = feed_config
            .clone()
            .context("--planner remote needs --learner ADDR")?;
        let _guard = runtime.enter();
        Brain::Remote(Box::new(RemotePlanner::new(
            config,
            Duration::from_secs(2),
        )?))
    } else if let Some(path) = &a.weights {
        Brain::Local(Planner::from_file(backend, path)?)
    } else if let Some(config) = feed_config.clone() {
        let addr = config.addr.clone();
        let mut f = {
            let _guard = runtime.enter();
            WeightsFeed::spawn(config)
        };
        tracing::info!(%addr, "waiting for the first weights from the learner");
        let wait = a.wait_weights;
        let first = runtime.block_on(async {
            let fut = f.wait_for_version(0);
            if wait == 0 {
                Ok(fut.await)
            } else {
                tokio::time::timeout(Duration::from_secs(wait), fut).await
            }
        });
        let first = first.map_err(|_| {
            anyhow::anyhow!("no weights from {addr} within {wait} s: {:?}", f.status())
        })?;
        let planner =
            Planner::from_safetensors(backend, &first.blob, first.network.as_ref(), first.version)?;
        tracing::info!(version = first.version, backend = %backend, "planning with the learner's weights");
        feed = Some(f);
        Brain::Local(planner)
    } else {
        bail!("give --learner ADDR or --weights FILE (or --planner remote --learner ADDR)");
    };
    let size = match &brain {
        Brain::Local(p) => p.config().input_size,
        Brain::Remote(_) => a.resolution,
    };
    let mut source = match a.source.as_str() {
        "sim" => {
            let (x, y) = parse_xy(&a.start)?;
            let scenario = Scenario::with_ratio(parse_ratio(&a.ratio)?)
                .robot(RobotMode::Controlled { x, y })
                .seconds(a.seconds);
            let mut env = Env::new(SimConfig {
                params: a.calibration.params(),
                resolution: size,
            })?;
            env.reset(a.seed, &scenario)?;
            Source::Sim {
                env: Box::new(env),
                steps_left: a.seconds,
            }
        }
        "png-dir" => {
            let dir = a
                .frames
                .clone()
                .context("--source png-dir needs --frames DIR")?;
            let mut d = PngDir::open(&dir, size)?;
            if a.follow {
                d = d.follow(Duration::from_millis(100));
            }
            Source::Frames(Box::new(d))
        }
        "png-stream" => Source::Frames(Box::new(PngStream::new(std::io::stdin(), size))),
        other => bail!("--source {other:?} is unknown; use sim, png-dir or png-stream"),
    };
    let period = Duration::from_millis(a.period_ms);
    let mut next_tick = Instant::now();
    let mut t = 0u64;
    let mut last_status = None;
    loop {
        if a.steps > 0 && t >= a.steps {
            break;
        }
        // Newer weights from the learner replace the planner's; bad ones are refused.
        if let (Some(f), Brain::Local(planner)) = (&feed, &mut brain) {
            if let Some(r) = f.latest()
                && r.version > planner.version()
            {
                match planner.replace(&r.blob, r.network.as_ref(), r.version) {
                    Ok(()) => tracing::info!(version = r.version, "planning with new weights"),
                    Err(e) => {
                        tracing::error!(version = r.version, error = %e, "new weights refused; keeping the last good ones")
                    }
                }
            }
            let status = f.status();
            if last_status.as_ref() != Some(&status) {
                if let FeedStatus::Unreachable {
                    last_version,
                    error,
                    ..
                } = &status
                {
                    eprintln!(
                        "learner unreachable ({error}); planning on the last good weights v{}",
                        last_version.unwrap_or(planner.version())
                    );
                }
                last_status = Some(status);
            }
        }
        let (name, image) = match &mut source {
            Source::Sim { env, steps_left } => {
                if *steps_left == 0 {
                    break;
                }
                (format!("sim t={t}"), env.observation().to_vec())
            }
            Source::Frames(frames) => match frames.next_frame() {
                None => break,
                Some(Ok(f)) => (f.name, f.data),
                Some(Err(e)) => {
                    eprintln!("refused: {e}");
                    continue;
                }
            },
        };
        let started = Instant::now();
        let decision = match &mut brain {
            Brain::Local(p) => p.decide(&image).map_err(anyhow::Error::from),
            Brain::Remote(r) => runtime
                .block_on(r.plan(&image, size))
                .map_err(anyhow::Error::from),
        };
        let latency = started.elapsed();
        let stale = matches!(last_status, Some(FeedStatus::Unreachable { .. }));
        match &decision {
            Ok(d) if a.json => println!(
                "{}",
                serde_json::json!({
                    "t": t, "frame": name, "action": d.action_name(), "q_values": d.q_values,
                    "weights_version": d.weights_version, "latency_ms": latency.as_secs_f64() * 1e3,
                    "learner_unreachable": stale,
                })
            ),
            Ok(d) => println!(
                "t={t} frame={name} action={} q=[{}] weights=v{} latency={:.2}ms{}",
                d.action_name(),
                d.q_values
                    .iter()
                    .map(|q| format!("{q:.4}"))
                    .collect::<Vec<_>>()
                    .join(", "),
                d.weights_version,
                latency.as_secs_f64() * 1e3,
                if stale {
                    " (learner unreachable: last good weights)"
                } else {
                    ""
                }
            ),
            Err(e) => eprintln!("t={t} frame={name}: no decision: {e}"),
        }
        if let Source::Sim { env, steps_left } = &mut source {
            // The simulator's own frames always fit the network; a failure here is a bug.
            let d = decision?;
            let action =
                pedreg_sim::Action::from_index(d.action as u32).context("action out of range")?;
            let step = env.step(action);
            *steps_left -= 1;
            if step.done {
                eprintln!(
                    "episode done: accumulated outflow {:.1}, raw exits {}",
                    step.info.accumulated_outflow, step.info.raw_exits_total
                );
                *steps_left = 0;
            }
        }
        t += 1;
        if !period.is_zero() {
            next_tick += period;
            let now = Instant::now();
            if next_tick > now {
                std::thread::sleep(next_tick - now);
            } else {
                next_tick = now;
            }
        }
    }
    drop(feed);
    Ok(())
}

// ------------------------------------------------------------------------------------------
// deploy eval

fn fetch_once(
    addr: &str,
    token: Option<String>,
    tls_ca: Option<Vec<u8>>,
) -> Result<(Weights, u64)> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    runtime.block_on(async {
        let mut feed = WeightsFeed::spawn(FeedConfig::new(addr, token).with_tls_ca(tls_ca));
        let got = tokio::time::timeout(Duration::from_secs(60), feed.wait_for_version(0))
            .await
            .map_err(|_| {
                anyhow::anyhow!("no weights from {addr} within 60 s: {:?}", feed.status())
            })?;
        Ok((read_weights(&got.blob, got.network.as_ref())?, got.version))
    })
}

fn policy_from(
    spec: &str,
    token: &Option<String>,
    tls_ca: &Option<Vec<u8>>,
    resolution: u32,
) -> Result<Policy> {
    let (kind, arg) = spec.split_once(':').unwrap_or((spec, ""));
    let (name, weights) = match kind {
        "checkpoint" => {
            let path = Path::new(arg);
            let blob = std::fs::read(path).with_context(|| format!("reading checkpoint {arg}"))?;
            let stem = path
                .file_stem()
                .map_or(arg.into(), |s| s.to_string_lossy().into_owned());
            (format!("network {stem}"), read_weights(&blob, None)?)
        }
        "learner" => {
            let (w, version) = fetch_once(arg, token.clone(), tls_ca.clone())?;
            (format!("network learner v{version}"), w)
        }
        "untrained" => {
            let seed = if arg.is_empty() {
                0
            } else {
                arg.parse().context("untrained:SEED needs a number")?
            };
            (
                format!("untrained network (seed {seed})"),
                random_weights(NetConfig::paper(resolution), seed)?,
            )
        }
        _ => bail!("--policy {spec:?}: use checkpoint:FILE, learner:ADDR or untrained[:SEED]"),
    };
    Ok(Policy::Network {
        name,
        weights: Arc::new(weights),
    })
}

fn eval(a: EvalArgs) -> Result<()> {
    let cases: Vec<Case> = a
        .cases
        .split(',')
        .map(str::parse)
        .collect::<Result<_, DeployError>>()?;
    let mut policies = Vec::new();
    let mut want_oracle = false;
    for b in a
        .baselines
        .split(',')
        .map(str::trim)
        .filter(|b| !b.is_empty())
    {
        match b {
            "none" => policies.push(Policy::NoRobot),
            "random" => policies.push(Policy::Random),
            "oracle" => want_oracle = true,
            other => bail!("--baselines: {other:?} is unknown; use none, random, oracle"),
        }
    }
    for f in &a.fixed {
        let (x, y) = parse_xy(f)?;
        policies.push(Policy::Fixed { x, y });
    }
    let mut oracle = HashMap::new();
    if want_oracle {
        let mut points = Vec::new();
        for spec in &a.hri_maps {
            let (ratio, path) = match spec.split_once('=') {
                Some((r, p)) => (Some(parse_ratio(r)?), p),
                None => (None, spec.as_str()),
            };
            check_map_calibration(Path::new(path), a.calibration)?;
            points.extend(read_hri_map(Path::new(path), ratio)?);
        }
        if points.is_empty() {
            eprintln!("no --hri-map given: the oracle baseline is left out");
        } else {
            for &case in &cases {
                let pos = oracle_position(&points, case)?;
                eprintln!("oracle for {case}: fixed at [{}, {}]", pos.0, pos.1);
                oracle.insert(case, pos);
            }
            policies.push(Policy::Oracle);
        }
    }
    let tls_ca = a
        .tls_ca
        .as_deref()
        .map(pedreg_proto::client::read_ca_pem)
        .transpose()?;
    for spec in &a.policies {
        policies.push(policy_from(spec, &a.token, &tls_ca, a.resolution)?);
    }
    let mut starts = paper_starts();
    starts.extend(boundary_starts(a.boundary_starts, a.seed));
    let plan = EvalPlan {
        cases,
        policies,
        starts,
        runs: a.runs,
        seconds: a.seconds,
        seed: a.seed,
        sim: SimConfig {
            params: a.calibration.params(),
            resolution: a.resolution,
        },
        oracle,
    };
    plan.validate()?;
    if a.threads > 0 {
        rayon::ThreadPoolBuilder::new()
            .num_threads(a.threads)
            .build_global()?;
    }
    let jobs = plan.jobs().len() as u64;
    let bar = indicatif::ProgressBar::new(jobs);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {pos}/{len} episodes, eta {eta}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    let started = Instant::now();
    let episodes = plan.run(|| bar.inc(1))?;
    bar.finish();
    eprintln!(
        "{jobs} episodes in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let rows = summarize(&plan, &episodes);
    let md = format!(
        "Simulator calibration: {}\n\n{}",
        a.calibration,
        table_markdown(&rows)
    );
    std::fs::write(a.out.join("results.md"), &md)?;
    std::fs::write(a.out.join("results.csv"), table_csv(&rows))?;
    let mut per = String::from("case,policy,start,run,seed,accumulated_outflow,raw_exits\n");
    for e in &episodes {
        let start = e.job.start.map_or("-".into(), |s| plan.starts[s].label());
        per.push_str(&format!(
            "{},\"{}\",\"{}\",{},{},{:.3},{}\n",
            e.job.case.number(),
            plan.policies[e.job.policy].label(),
            start,
            e.job.run,
            e.job.seed,
            e.accumulated_outflow,
            e.raw_exits
        ));
    }
    std::fs::write(a.out.join("episodes.csv"), per)?;
    print!("{md}");
    if !a.no_plots {
        write_plots(&plan, &episodes, &rows, &a.out)?;
    }
    eprintln!("wrote {}", a.out.display());
    Ok(())
}

/// Refuses an HRI map made with another calibration than the evaluation's: its oracle would be
/// another simulator's. The map's `meta.txt` names it; maps older than the names have none and
/// were made with `geodesic-v3`. A map made with `--set` overrides is another simulator too.
fn check_map_calibration(map: &Path, calibration: Calibration) -> Result<()> {
    let meta = map.with_file_name("meta.txt");
    let Ok(text) = std::fs::read_to_string(&meta) else {
        return Ok(());
    };
    let made_with = text
        .lines()
        .find_map(|l| l.strip_prefix("calibration "))
        .map_or(Calibration::GeodesicV3.name(), str::trim);
    if made_with != calibration.name() {
        bail!(
            "--hri-map {} was made with calibration {made_with} ({}), but this evaluation runs {calibration}; pass --calibration {made_with} or a map of {calibration}",
            map.display(),
            meta.display()
        );
    }
    Ok(())
}

fn slug(text: &str) -> String {
    let s: String = text
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '-'
            }
        })
        .collect();
    s.split('-')
        .filter(|p| !p.is_empty())
        .collect::<Vec<_>>()
        .join("-")
}

fn write_plots(
    plan: &EvalPlan,
    episodes: &[pedreg_deploy::Episode],
    rows: &[pedreg_deploy::Row],
    out: &Path,
) -> Result<()> {
    let no_robot = plan
        .policies
        .iter()
        .position(|p| matches!(p, Policy::NoRobot));
    for &case in &plan.cases {
        let c = case.number();
        let find = |p: usize, s: Option<usize>, run: u32| {
            episodes.iter().find(|e| {
                e.job.case == case && e.job.policy == p && e.job.start == s && e.job.run == run
            })
        };
        let baseline = no_robot.and_then(|p| find(p, None, 0));
        for (p, policy) in plan.policies.iter().enumerate().filter(|(_, p)| p.moves()) {
            let tag = slug(&policy.label());
            for (s, start) in plan.starts.iter().enumerate().filter(|(_, s)| s.named) {
                let Some(e) = find(p, Some(s), 0) else {
                    continue;
                };
                let where_ = slug(&start.label());
                plots::trajectory(
                    &out.join(format!("case{c}-{tag}-start-{where_}-trajectory.png")),
                    &format!("case {c}, {}, start {}", policy.label(), start.label()),
                    (start.x, start.y),
                    &e.track,
                )?;
                if let Some(b) = baseline {
                    plots::outflow(
                        &out.join(format!("case{c}-{tag}-start-{where_}-outflow.png")),
                        &format!(
                            "case {c}: q_t with {} from {} ({:.0}) and without robot ({:.0})",
                            policy.label(),
                            start.label(),
                            e.accumulated_outflow,
                            b.accumulated_outflow
                        ),
                        &e.outflow,
                        &b.outflow,
                    )?;
                }
            }
            let tracks: Vec<Vec<(f32, f32)>> = plan
                .starts
                .iter()
                .enumerate()
                .filter(|(_, s)| !s.named)
                .filter_map(|(s, _)| find(p, Some(s), 0).map(|e| e.track.clone()))
                .collect();
            if !tracks.is_empty() {
                plots::position_band(
                    &out.join(format!("case{c}-{tag}-boundary-starts-xy.png")),
                    &format!(
                        "case {c}, {}, {} boundary starts",
                        policy.label(),
                        tracks.len()
                    ),
                    &tracks,
                )?;
            }
        }
        let bars: Vec<(String, f64, f64)> = rows
            .iter()
            .filter(|r| r.case == case)
            .map(|r| {
                (
                    if r.start == "—" {
                        r.policy.clone()
                    } else {
                        format!("{} {}", r.policy, r.start)
                    },
                    r.mean,
                    r.std,
                )
            })
            .collect();
        plots::bars(
            &out.join(format!("case{c}-bars.png")),
            &format!("case {c}: accumulated outflow, mean ± std"),
            &bars,
        )?;
    }
    Ok(())
}

// ------------------------------------------------------------------------------------------
// deploy bench

fn bench(a: BenchArgs) -> Result<()> {
    // Real frames: a no-robot episode and one with a robot, rendered and PNG-encoded.
    let mut env = Env::new(SimConfig {
        resolution: a.size,
        ..Default::default()
    })?;
    let scenario = Scenario::case2()
        .robot(RobotMode::Fixed { x: 3.0, y: 3.0 })
        .seconds(60);
    env.reset(1, &scenario)?;
    let mut pngs = Vec::new();
    for t in 0..60 {
        let step = env.step(pedreg_sim::Action::Up);
        if t % 3 == 2 {
            pngs.push(encode_png(step.observation, a.size)?);
        }
    }
    let blob = random_weights(NetConfig::paper(a.size), 1)?.to_safetensors();
    println!(
        "decision latency at {} px: PNG decode + Q-values + argmax, batch 1, one thread, {} decisions, {} distinct frames (mean PNG {} bytes)",
        a.size,
        a.iters,
        pngs.len(),
        pngs.iter().map(Vec::len).sum::<usize>() / pngs.len()
    );
    #[cfg(feature = "tch")]
    {
        tch::set_num_threads(1);
        tch::set_num_interop_threads(1);
    }
    for name in a.backends.split(',').map(str::trim) {
        let kind: BackendKind = name.parse()?;
        if !BackendKind::available().contains(&kind) {
            println!("{name}: not in this build (built without the `tch` feature)");
            continue;
        }
        let mut planner = Planner::from_safetensors(kind, &blob, None, 0)?;
        let mut decode = Vec::with_capacity(a.iters);
        let mut total = Vec::with_capacity(a.iters);
        for i in 0..(a.iters + 50) {
            let png = &pngs[i % pngs.len()];
            let t0 = Instant::now();
            let image = decode_png(png, "bench", a.size)?;
            let t1 = Instant::now();
            let d = planner.decide(&image)?;
            let t2 = Instant::now();
            std::hint::black_box(d);
            if i >= 50 {
                decode.push((t1 - t0).as_secs_f64() * 1e3);
                total.push((t2 - t0).as_secs_f64() * 1e3);
            }
        }
        let pct = |v: &mut Vec<f64>, p: f64| {
            v.sort_by(f64::total_cmp);
            v[((v.len() as f64 - 1.0) * p).round() as usize]
        };
        println!(
            "{name}: decision median {:.3} ms, p99 {:.3} ms (PNG decode median {:.3} ms)",
            pct(&mut total, 0.5),
            pct(&mut total, 0.99),
            pct(&mut decode, 0.5)
        );
    }
    Ok(())
}

// ------------------------------------------------------------------------------------------
// deploy frames

fn frames(a: FramesArgs) -> Result<()> {
    let mode = match &a.robot {
        Some(p) => {
            let (x, y) = parse_xy(p)?;
            RobotMode::Fixed { x, y }
        }
        None => RobotMode::Absent,
    };
    let scenario = Scenario::with_ratio(parse_ratio(&a.ratio)?)
        .robot(mode)
        .seconds(a.count.max(1));
    let mut env = Env::new(SimConfig {
        resolution: a.resolution,
        ..Default::default()
    })?;
    env.reset(a.seed, &scenario)?;
    std::fs::create_dir_all(&a.out)?;
    for t in 0..a.count {
        let step = env.step(pedreg_sim::Action::Up);
        std::fs::write(
            a.out.join(format!("frame-{t:05}.png")),
            encode_png(step.observation, a.resolution)?,
        )?;
    }
    eprintln!("wrote {} frames to {}", a.count, a.out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_map_of_another_calibration_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let map = dir.path().join("map.csv");
        // No meta.txt: nothing to check against.
        check_map_calibration(&map, Calibration::ClosedV2).unwrap();
        // A map from before the names: geodesic-v3.
        std::fs::write(dir.path().join("meta.txt"), "ratio 2:1\nseconds 400\n").unwrap();
        check_map_calibration(&map, Calibration::GeodesicV3).unwrap();
        let e = check_map_calibration(&map, Calibration::ClosedV2)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("geodesic-v3") && e.contains("--calibration geodesic-v3"),
            "{e}"
        );
        std::fs::write(
            dir.path().join("meta.txt"),
            "calibration closed-v2 with --set v0=3\nratio 2:1\n",
        )
        .unwrap();
        let e = check_map_calibration(&map, Calibration::ClosedV2)
            .unwrap_err()
            .to_string();
        assert!(e.contains("closed-v2 with --set v0=3"), "{e}");
        std::fs::write(
            dir.path().join("meta.txt"),
            "calibration closed-v2
ratio 2:1
",
        )
        .unwrap();
        check_map_calibration(&map, Calibration::ClosedV2).unwrap();
        assert!(check_map_calibration(&map, Calibration::GeodesicV3).is_err());
    }
}
