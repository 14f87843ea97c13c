//! `replay`: the replay service as its own process (`replay serve`). Its benchmarks are
//! `cargo bench -p pedreg-replay --bench transport`.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use pedreg_proto::auth::Tokens;
use pedreg_replay::{
    DEFAULT_SHM_SERVICE, OnMismatch, ReplayConfig, ReplayError, ReplayStore, ShmIngest,
};

#[derive(Parser, Debug)]
#[command(name = "replay", version, about = "pedreg's replay service")]
struct Cli {
    /// --quiet, -v: for every subcommand.
    #[command(flatten)]
    log: pedreg_cli::LogArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Serve the replay store over gRPC and shared memory.
    Serve(ServeArgs),
}

#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
enum Mismatch {
    Refuse,
    Adapt,
}

#[derive(clap::Args, Debug)]
struct ServeArgs {
    /// Address to listen on (port 0 picks a free one; the chosen address is printed).
    #[arg(long, env = "PEDREG_REPLAY_LISTEN", default_value = "127.0.0.1:50052")]
    listen: SocketAddr,
    /// TOML file with the replay configuration (the fields of `ReplayConfig`).
    #[arg(long, env = "PEDREG_REPLAY_CONFIG")]
    config: Option<PathBuf>,
    /// Overrides `capacity` of the config.
    #[arg(long, env = "PEDREG_REPLAY_CAPACITY")]
    capacity: Option<usize>,
    /// Overrides `frame.size` (pixels) of the config.
    #[arg(long, env = "PEDREG_FRAME_SIZE")]
    frame_size: Option<u32>,
    /// Overrides `min_size_to_sample`.
    #[arg(long, env = "PEDREG_REPLAY_MIN_SIZE")]
    min_size_to_sample: Option<usize>,
    /// iceoryx2 service name for same-host actors.
    #[arg(long, env = "PEDREG_SHM_SERVICE", default_value = DEFAULT_SHM_SERVICE)]
    shm_service: String,
    /// Do not subscribe to shared memory (gRPC only).
    #[arg(long)]
    no_shm: bool,
    /// Directory for snapshots (written on an interval and on shutdown).
    #[arg(long, env = "PEDREG_REPLAY_SNAPSHOT_DIR")]
    snapshot_dir: Option<PathBuf>,
    /// Seconds between snapshots (0: only on shutdown).
    #[arg(long, env = "PEDREG_REPLAY_SNAPSHOT_INTERVAL", default_value_t = 300)]
    snapshot_interval: u64,
    /// Load the newest complete snapshot from --snapshot-dir on start (an empty directory
    /// starts empty).
    #[arg(long)]
    restore: bool,
    /// What to do when the snapshot was written under a different config.
    #[arg(long, value_enum, default_value = "refuse")]
    on_mismatch: Mismatch,
    #[command(flatten)]
    tokens: pedreg_cli::TokenArgs,
    /// Turn token checks off (loopback development only).
    #[arg(long)]
    insecure_no_auth: bool,
    /// Serve over TLS with this certificate (PEM); needs --tls-key. Clients then connect with
    /// https:// and trust the CA that signed it (the learner: replay_source.external_ca; actors:
    /// --tls-ca).
    #[arg(long, env = "PEDREG_REPLAY_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The private key (PEM) of --tls-cert.
    #[arg(long, env = "PEDREG_REPLAY_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
}

/// The server identity of --tls-cert and --tls-key, read now so that a missing file fails
/// before anything starts.
fn tls_identity(args: &ServeArgs) -> anyhow::Result<Option<tonic::transport::Identity>> {
    let (Some(cert), Some(key)) = (&args.tls_cert, &args.tls_key) else {
        return Ok(None);
    };
    Ok(Some(pedreg_proto::read_tls_identity(cert, key)?))
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    cli.log.init();
    pedreg_cli::run("replay", || match cli.command {
        Command::Serve(args) => serve(args),
    })
}

fn load_config(args: &ServeArgs) -> anyhow::Result<ReplayConfig> {
    let mut config = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?
        }
        None => ReplayConfig::default(),
    };
    if let Some(c) = args.capacity {
        config.capacity = c;
        config.min_size_to_sample = config.min_size_to_sample.min(c);
    }
    if let Some(s) = args.frame_size {
        config.frame.size = s;
    }
    if let Some(m) = args.min_size_to_sample {
        config.min_size_to_sample = m;
    }
    config.validate()?;
    Ok(config)
}

fn tokens(args: &ServeArgs) -> anyhow::Result<Tokens> {
    match (
        &args.tokens.actor_token,
        &args.tokens.robot_token,
        args.insecure_no_auth,
    ) {
        (_, _, true) => {
            tracing::warn!("token checks are OFF (--insecure-no-auth)");
            Ok(Tokens::disabled())
        }
        (Some(a), Some(r), false) => Tokens::new(a.clone(), r.clone()).map_err(anyhow::Error::msg),
        _ => anyhow::bail!(
            "set --actor-token and --robot-token (or PEDREG_ACTOR_TOKEN / PEDREG_ROBOT_TOKEN), or pass --insecure-no-auth for loopback development"
        ),
    }
}

fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let config = load_config(&args)?;
    let tokens = tokens(&args)?;
    let tls = tls_identity(&args)?;
    let store = match (&args.snapshot_dir, args.restore) {
        (Some(dir), true) => {
            let on_mismatch = match args.on_mismatch {
                Mismatch::Refuse => OnMismatch::Refuse,
                Mismatch::Adapt => OnMismatch::Adapt,
            };
            match ReplayStore::load_snapshot(dir, config.clone(), on_mismatch) {
                Ok(s) => {
                    tracing::info!(size = s.stats().size, dir = %dir.display(), "replay restored");
                    s
                }
                Err(ReplayError::NoSnapshot(_)) => {
                    tracing::info!(dir = %dir.display(), "no snapshot yet: starting empty");
                    ReplayStore::new(config)?
                }
                Err(e) => return Err(e).context("restoring the replay snapshot"),
            }
        }
        (None, true) => anyhow::bail!("--restore needs --snapshot-dir"),
        _ => ReplayStore::new(config)?,
    };
    let store = Arc::new(store);

    let ingest = if args.no_shm {
        None
    } else {
        Some(ShmIngest::start(store.clone(), &args.shm_service)?)
    };

    // Interval snapshots on their own thread; the store keeps serving while one is written.
    let (stop_tx, stop_rx) = std::sync::mpsc::channel::<()>();
    let snapshotter = match (&args.snapshot_dir, args.snapshot_interval) {
        (Some(dir), secs) if secs > 0 => {
            let (dir, store) = (dir.clone(), store.clone());
            Some(std::thread::spawn(move || {
                while let Err(std::sync::mpsc::RecvTimeoutError::Timeout) =
                    stop_rx.recv_timeout(Duration::from_secs(secs))
                {
                    if let Err(e) = store.write_snapshot(&dir) {
                        tracing::error!(error = %e, "interval snapshot failed");
                    }
                }
            }))
        }
        _ => None,
    };

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    runtime.block_on(async {
        // Before the address is announced: a SIGTERM from then on shuts down gracefully.
        let signals = pedreg_proto::shutdown::ShutdownSignals::install()
            .context("installing the SIGINT/SIGTERM handlers")?;
        let listener = tokio::net::TcpListener::bind(args.listen)
            .await
            .with_context(|| format!("binding {}", args.listen))?;
        let addr = listener.local_addr()?;
        // The one line on stdout: scripts and tests read the bound address from it.
        println!("replay listening on {addr}");
        tracing::info!(%addr, shm = !args.no_shm, tls = tls.is_some(), "replay serving");
        pedreg_replay::grpc::serve(listener, store.clone(), tokens, tls, signals.recv()).await?;
        anyhow::Ok(())
    })?;
    runtime.shutdown_timeout(Duration::from_secs(5));

    tracing::info!("shutting down");
    drop(stop_tx);
    if let Some(t) = snapshotter {
        let _ = t.join();
    }
    if let Some(ingest) = ingest {
        ingest.stop();
    }
    if let Some(dir) = &args.snapshot_dir {
        let info = store.write_snapshot(dir)?;
        tracing::info!(path = %info.path.display(), "final snapshot written");
    }
    let st = store.stats();
    tracing::info!(
        size = st.size,
        inserted = st.inserted_total,
        rejected = st.rejected_total,
        duplicates = st.duplicates_total,
        "replay stopped"
    );
    Ok(())
}
