//! `learner serve` (train and serve weights) and `learner bench` (updates per second).

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, bail};
use clap::{Args, Parser, Subcommand};
use pedreg_learner::{
    Board, DoubleDqn, LearnerConfig, LoopOptions, MemorySource, PRESETS, Progress, ServeOptions,
    Trainer,
};
use pedreg_qnet::QNet;

#[derive(Parser)]
#[command(name = "learner", version, about = "pedreg's double-DQN learner")]
struct Cli {
    #[command(subcommand)]
    command: Command,
    #[command(flatten)]
    log: pedreg_cli::LogArgs,
}

#[derive(Subcommand)]
enum Command {
    /// Train from the replay and serve weights, the planner and status over gRPC.
    #[command(after_long_help = after_help())]
    Serve(ServeArgs),
    /// Measure updates per second of the paper network on random in-memory batches.
    Bench(BenchArgs),
    /// Print the configuration a preset (and file and overrides) resolves to.
    PrintConfig(ConfigArgs),
    /// Ask a running learner for its Status: updates, weights, replay and every actor's count.
    Status(StatusArgs),
}

#[derive(Args)]
struct StatusArgs {
    /// The learner's address (host:port, http:// or https://).
    #[arg(long, env = "PEDREG_LEARNER", default_value = "127.0.0.1:50051")]
    learner: String,
    /// The actor or robot token (none when the learner runs with --insecure-no-auth).
    #[arg(long, env = "PEDREG_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// The CA certificate (PEM) that signed a TLS learner's certificate.
    #[arg(long, env = "PEDREG_TLS_CA")]
    tls_ca: Option<PathBuf>,
}

#[derive(Args)]
struct ConfigArgs {
    /// Starting point: `paper` (200 px, for a GPU) or `cpu` (84 px).
    #[arg(long, env = "PEDREG_PRESET", default_value = "paper")]
    preset: String,
    /// TOML file overlaid on the preset (every key is optional; see below for all of them).
    #[arg(long, env = "PEDREG_CONFIG")]
    config: Option<PathBuf>,
    /// `section.key=value` overrides applied last, e.g. `--set train.gamma=1.0` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// server.listen
    #[arg(long, env = "PEDREG_LISTEN")]
    listen: Option<String>,
    /// output.dir (checkpoints, metrics.jsonl, training-curve.png)
    #[arg(long, env = "PEDREG_RUN_DIR")]
    run_dir: Option<PathBuf>,
    /// server.actor_token and server.robot_token
    #[command(flatten)]
    tokens: pedreg_cli::TokenArgs,
    /// server.insecure_no_auth: no token checks (loopback addresses only)
    #[arg(long)]
    insecure_no_auth: bool,
    /// server.tls_cert (PEM); TLS with server.tls_key
    #[arg(long, env = "PEDREG_TLS_CERT")]
    tls_cert: Option<String>,
    /// server.tls_key (PEM)
    #[arg(long, env = "PEDREG_TLS_KEY")]
    tls_key: Option<String>,
    /// train.device: auto, cpu or cuda
    #[arg(long, env = "PEDREG_DEVICE")]
    device: Option<String>,
    /// train.max_updates (0: until shutdown)
    #[arg(long)]
    max_updates: Option<u64>,
    /// output.prometheus_listen ("" turns it off)
    #[arg(long)]
    prometheus: Option<String>,
    /// replay_source.external: sample from an external `replay serve` at ADDR (host:port);
    /// this learner's Replay service then forwards inserts and status to it
    #[arg(long, value_name = "ADDR", env = "PEDREG_REPLAY")]
    replay: Option<String>,
    /// replay_source.external_token: that replay's actor (write) token; the actor token when unset
    #[arg(long, env = "PEDREG_REPLAY_TOKEN", hide_env_values = true)]
    replay_token: Option<String>,
    /// spawn_actors: start `actor --count N --learner <this server>`
    #[arg(long)]
    spawn_actors: Option<u32>,
}

#[derive(Args)]
struct ServeArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Continue from the newest checkpoint in <output.dir>/checkpoints.
    #[arg(long)]
    resume: bool,
}

#[derive(Args)]
struct BenchArgs {
    /// Input resolution(s) in pixels.
    #[arg(long, value_delimiter = ',', default_value = "84,200")]
    sizes: Vec<u32>,
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Timed updates per size (after 5 warm-up updates).
    #[arg(long, default_value_t = 50)]
    updates: u64,
    /// cpu or cuda
    #[arg(long, default_value = "auto")]
    device: String,
    /// libtorch threads (0: libtorch's default)
    #[arg(long, default_value_t = 0)]
    threads: i32,
}

fn after_help() -> String {
    format!(
        "Presets: {}. Every hyper-parameter, with the `paper` preset's value \
         (`cpu` differs in network.input_size and replay.frame.size = 84); set them in a TOML file \
         (--config) or with --set section.key=value:\n\n{}",
        PRESETS.join(", "),
        LearnerConfig::paper().to_toml()
    )
}

fn resolve(args: &ConfigArgs) -> anyhow::Result<LearnerConfig> {
    let mut config = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading the config file {}", path.display()))?;
            LearnerConfig::from_toml(&args.preset, &text)?
        }
        None => LearnerConfig::preset(&args.preset)?,
    };
    let mut sets = Vec::new();
    let quoted = |s: &str| toml::Value::String(s.to_owned()).to_string();
    if let Some(v) = &args.listen {
        sets.push(format!("server.listen={}", quoted(v)));
    }
    if let Some(v) = &args.run_dir {
        sets.push(format!("output.dir={}", quoted(&v.display().to_string())));
    }
    if let Some(v) = &args.tls_cert {
        sets.push(format!("server.tls_cert={}", quoted(v)));
    }
    if let Some(v) = &args.tls_key {
        sets.push(format!("server.tls_key={}", quoted(v)));
    }
    if let Some(v) = &args.device {
        sets.push(format!("train.device={}", quoted(v)));
    }
    if let Some(v) = args.max_updates {
        sets.push(format!("train.max_updates={v}"));
    }
    if let Some(v) = &args.prometheus {
        sets.push(format!("output.prometheus_listen={}", quoted(v)));
    }
    if let Some(v) = &args.replay {
        sets.push(format!("replay_source.external={}", quoted(v)));
    }
    if let Some(v) = args.spawn_actors {
        sets.push(format!("spawn_actors={v}"));
    }
    if args.insecure_no_auth {
        sets.push("server.insecure_no_auth=true".into());
    }
    sets.extend(args.overrides.iter().cloned());
    config = config.with_overrides(&sets)?;
    // Secrets never go through the printable override path.
    if let Some(v) = &args.tokens.actor_token {
        config.server.actor_token = v.clone();
    }
    if let Some(v) = &args.tokens.robot_token {
        config.server.robot_token = v.clone();
    }
    if let Some(v) = &args.replay_token {
        config.replay_source.external_token = v.clone();
    }
    Ok(config)
}

fn bench(args: &BenchArgs) -> anyhow::Result<()> {
    if args.threads > 0 {
        tch::set_num_threads(args.threads);
    }
    let device = match args.device.as_str() {
        "auto" => tch::Device::cuda_if_available(),
        "cpu" => tch::Device::Cpu,
        "cuda" => tch::Device::Cuda(0),
        other => bail!("--device {other}: expected auto, cpu or cuda"),
    };
    println!(
        "learner bench: batch {}, {} timed updates, device {device:?}, {} libtorch threads",
        args.batch,
        args.updates,
        tch::get_num_threads()
    );
    for &size in &args.sizes {
        tch::manual_seed(0);
        let mut config = LearnerConfig::paper();
        config.network = pedreg_qnet::NetConfig::paper(size);
        config.train.target_sync_every = 1000;
        let net = QNet::new(config.network, device)?;
        let dqn = DoubleDqn::new(net, &config.train)?;
        let source = Arc::new(MemorySource::random(256, 3, size, 1));
        let board = Board::new(config.network);
        let warm_up = 5;
        let options = LoopOptions {
            batch_size: args.batch,
            prefetch: config.train.prefetch,
            min_replay: 1,
            publish_every: u64::MAX,
            log_every: u64::MAX,
            max_updates: warm_up,
            ..LoopOptions::default()
        };
        let stop = std::sync::atomic::AtomicBool::new(false);
        let warm = Trainer::new(
            dqn,
            source.clone(),
            board.clone(),
            options.clone(),
            Progress::default(),
        )
        .run(&stop)?;
        let timed = LoopOptions {
            max_updates: warm_up + args.updates,
            ..options
        };
        let outcome =
            Trainer::new(warm.dqn, source, board, timed, Progress::default()).run(&stop)?;
        println!(
            "  {size} px: {:.2} updates/s ({:.1} ms/update), data wait {:.2}% of loop time",
            args.updates as f64 / outcome.loop_seconds,
            1000.0 * outcome.loop_seconds / args.updates as f64,
            100.0 * outcome.wait_seconds / outcome.loop_seconds.max(1e-9),
        );
    }
    Ok(())
}

/// `learner status`: one Status call, printed for a person (and for scripts that grep it).
fn status(args: &StatusArgs) -> anyhow::Result<()> {
    use pedreg_proto::client::{connect_with_ca, describe_status, learner_client, read_ca_pem};
    let runtime = tokio::runtime::Runtime::new()?;
    let status = runtime.block_on(async {
        let ca = args.tls_ca.as_deref().map(read_ca_pem).transpose()?;
        let channel = connect_with_ca(&args.learner, ca.as_deref())
            .await
            .with_context(|| format!("connecting to the learner at {}", args.learner))?;
        let request = pedreg_proto::auth::with_token(
            tonic::Request::new(pedreg_proto::v1::StatusRequest {}),
            args.token.as_deref(),
        )
        .map_err(|s| anyhow::anyhow!(describe_status(&s)))?;
        let reply = learner_client(channel).status(request).await.map_err(|s| {
            anyhow::anyhow!("the learner at {}: {}", args.learner, describe_status(&s))
        })?;
        anyhow::Ok(reply.into_inner())
    })?;
    println!(
        "learner at {}: {} updates ({:.1}/s), main weights v{}, loss {:.4}, mean Q {:.3}, {} episodes",
        args.learner,
        status.updates,
        status.updates_per_second,
        status.main_version,
        status.last_loss,
        status.mean_q,
        status.episodes
    );
    if let Some(r) = &status.replay {
        println!(
            "replay: {} of {} transitions stored, {} inserted, {} sampled, {} refused, {} resent \
             duplicates dropped",
            r.size,
            r.capacity,
            r.inserted_total,
            r.sampled_total,
            r.rejected_total,
            r.duplicates_total
        );
        for a in &r.actors {
            println!(
                "actor {}: {} transitions, {} episodes, acting with v{}",
                a.actor_id, a.transitions, a.episodes, a.last_weights_version
            );
        }
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    // Only `serve` runs long enough for a live view.
    let terminal = matches!(cli.command, Command::Serve(_))
        .then(|| cli.log.terminal())
        .flatten();
    cli.log.init_with(terminal.as_ref());
    pedreg_cli::run("learner", || run(cli.command, terminal))
}

fn run(command: Command, terminal: Option<indicatif::MultiProgress>) -> anyhow::Result<()> {
    match command {
        Command::PrintConfig(args) => {
            let mut config = resolve(&args)?;
            // Everything but the tokens, which are secrets and usually come from the
            // environment only where the learner runs.
            let mut check = config.clone();
            if !check.server.insecure_no_auth {
                check.server.actor_token = "token-not-shown".into();
                check.server.robot_token = "other-token-not-shown".into();
            }
            check.validate()?;
            config.server.actor_token = String::new();
            config.server.robot_token = String::new();
            config.replay_source.external_token = String::new();
            print!("{}", config.to_toml());
            Ok(())
        }
        Command::Bench(args) => bench(&args),
        Command::Status(args) => status(&args),
        Command::Serve(args) => {
            let config = resolve(&args.config)?.validate()?;
            let runtime = tokio::runtime::Runtime::new()?;
            let served = runtime.block_on(async move {
                // Before anything is served: a SIGTERM from then on stops with a checkpoint.
                let signals = pedreg_proto::shutdown::ShutdownSignals::install()
                    .context("installing the SIGINT/SIGTERM handlers")?;
                let listener = tokio::net::TcpListener::bind(&config.server.listen)
                    .await
                    .with_context(|| {
                        format!(
                            "binding server.listen {} (pass --listen ADDR to use another address)",
                            config.server.listen
                        )
                    })?;
                let outcome = pedreg_learner::serve(
                    config,
                    ServeOptions {
                        resume: args.resume,
                        terminal,
                    },
                    listener,
                    signals.recv(),
                )
                .await?;
                tracing::info!(updates = outcome.updates, checkpoint = ?outcome.checkpoint, "learner stopped");
                anyhow::Ok(())
            });
            // Inserts of actors that outlive this learner may still wait on the rate limiter
            // in blocking threads: the checkpoint is written, so they must not hold up the exit.
            runtime.shutdown_timeout(std::time::Duration::from_secs(1));
            served
        }
    }
}
