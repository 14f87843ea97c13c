//! `learner serve`: the embedded replay, the trainer thread, and one gRPC port with the
//! Learner, Replay and health services; Prometheus text on its own port; checkpoints on an
//! interval and on shutdown; `--resume` from the newest checkpoint.

use std::future::Future;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use pedreg_proto::auth::Tokens;
use pedreg_qnet::QNet;
use pedreg_replay::{OnMismatch, ReplayStore};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

use crate::board::Board;
use crate::embedded::EmbeddedReplay;
use crate::service::LearnerService;
use crate::{
    BatchSource, DoubleDqn, LearnerConfig, LearnerError, LoopOptions, Trainer, latest_checkpoint,
    load_checkpoint, prometheus_text,
};

/// Choices of one run that are not hyper-parameters.
#[derive(Debug, Clone, Default)]
pub struct ServeOptions {
    /// Continue from the newest checkpoint in `<output.dir>/checkpoints` (a fresh start if none).
    pub resume: bool,
}

/// What a finished `serve` reports.
#[derive(Debug, Clone)]
pub struct ServeOutcome {
    pub updates: u64,
    pub checkpoint: Option<PathBuf>,
}

/// Paths inside the output directory.
pub fn checkpoint_dir(config: &LearnerConfig) -> PathBuf {
    config.output.dir.join("checkpoints")
}

/// Runs until `shutdown` completes (or `train.max_updates` is reached), then stops the
/// trainer, writes the final checkpoint and drains the server.
pub async fn serve(
    config: LearnerConfig,
    options: ServeOptions,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<ServeOutcome, LearnerError> {
    config.validate()?;
    if !config.replay_source.external.is_empty() {
        return Err(LearnerError::Config(format!(
            "replay_source.external = {:?}: sampling from an external replay is not built yet; leave it empty to embed the replay",
            config.replay_source.external
        )));
    }
    let device = config.train.device.device()?;
    if config.train.threads > 0 {
        tch::set_num_threads(config.train.threads as i32);
    }
    tch::manual_seed(config.train.seed as i64);
    let tokens = if config.server.insecure_no_auth {
        tracing::warn!("token checks are OFF (server.insecure_no_auth, loopback only)");
        Tokens::disabled()
    } else {
        Tokens::new(
            config.server.actor_token.clone(),
            config.server.robot_token.clone(),
        )
        .map_err(LearnerError::Config)?
    };

    // Networks, optimiser and counters: fresh or from the newest checkpoint.
    let ckpt_dir = checkpoint_dir(&config);
    let resume_from = if options.resume {
        latest_checkpoint(&ckpt_dir)?
    } else {
        None
    };
    let net = QNet::new(config.network, device).map_err(pedreg_qnet::QNetError::from)?;
    let mut dqn = DoubleDqn::new(net, &config.train)?;
    let (mut main_version, mut episodes) = (0, 0);
    let store = match &resume_from {
        Some(path) => {
            let state = load_checkpoint(path, &mut dqn)?;
            main_version = state.main_version;
            episodes = state.episodes;
            tracing::info!(path = %path.display(), updates = state.counters.updates, "resumed from checkpoint");
            let replay_dir = path.join("replay");
            if replay_dir.is_dir() {
                ReplayStore::load_snapshot(&replay_dir, config.replay.clone(), OnMismatch::Adapt)
                    .map_err(|e| LearnerError::Replay(e.to_string()))?
            } else {
                ReplayStore::new(config.replay.clone())
                    .map_err(|e| LearnerError::Replay(e.to_string()))?
            }
        }
        None => {
            if options.resume {
                tracing::info!(dir = %ckpt_dir.display(), "no checkpoint to resume from: fresh start");
            }
            ReplayStore::new(config.replay.clone())
                .map_err(|e| LearnerError::Replay(e.to_string()))?
        }
    };
    let store = Arc::new(store);
    let source: Arc<dyn BatchSource> = Arc::new(EmbeddedReplay(store.clone()));

    let shm = if config.replay_source.shm {
        match pedreg_replay::ShmIngest::start(store.clone(), &config.replay_source.shm_service) {
            Ok(ingest) => Some(ingest),
            Err(e) => {
                tracing::warn!(error = %e, "shared-memory ingest not started; actors must use gRPC");
                None
            }
        }
    } else {
        None
    };

    let board = Board::new(config.network);
    let loop_options = LoopOptions {
        batch_size: config.train.batch_size,
        prefetch: config.train.prefetch,
        min_replay: config.train.min_replay,
        publish_every: config.server.publish_every,
        log_every: config.output.log_every,
        max_updates: config.train.max_updates,
        priority_eps: config.train.priority_eps,
        checkpoint_dir: Some(ckpt_dir.clone()),
        checkpoint_every: (config.output.checkpoint_every_s > 0)
            .then(|| Duration::from_secs(config.output.checkpoint_every_s)),
        checkpoints_kept: config.output.checkpoints_kept,
        snapshot_source: true,
        metrics_jsonl: Some(config.output.dir.join("metrics.jsonl")),
        curve_png: Some(config.output.dir.join("training-curve.png")),
        curve_every: Duration::from_secs(config.output.curve_every_s),
    };
    let trainer = Trainer::new(
        dqn,
        source.clone(),
        board.clone(),
        loop_options,
        main_version,
        episodes,
    );
    let stop = Arc::new(AtomicBool::new(false));
    let cancel = CancellationToken::new();
    let trainer_thread = {
        let (stop, cancel) = (stop.clone(), cancel.clone());
        std::thread::Builder::new()
            .name("learner-train".into())
            .spawn(move || {
                let outcome = trainer.run(&stop);
                // Reaching max_updates (or failing) ends the whole serve.
                cancel.cancel();
                outcome
            })
            .map_err(LearnerError::io("spawning the training thread"))?
    };

    // One port: Learner + Replay + health.
    let addr = listener
        .local_addr()
        .map_err(LearnerError::io("reading the listener's address"))?;
    let (health, health_service) = tonic_health::server::health_reporter();
    let server_stop = CancellationToken::new();
    let replay_stats = {
        let store = store.clone();
        Arc::new(move || Some(store.stats())) as crate::service::ReplayStatsFn
    };
    let learner_service = LearnerService::new(
        board.clone(),
        tokens.clone(),
        replay_stats,
        server_stop.clone(),
    );
    health
        .set_serving::<pedreg_proto::v1::learner_server::LearnerServer<LearnerService>>()
        .await;
    let mut builder = tonic::transport::Server::builder();
    if !config.server.tls_cert.is_empty() {
        let read = |p: &str| std::fs::read(p).map_err(LearnerError::io(format!("reading {p}")));
        let identity = tonic::transport::Identity::from_pem(
            read(&config.server.tls_cert)?,
            read(&config.server.tls_key)?,
        );
        builder = builder
            .tls_config(tonic::transport::ServerTlsConfig::new().identity(identity))
            .map_err(|e| LearnerError::Config(format!("TLS: {e}")))?;
    }
    let server = builder
        .add_service(health_service)
        .add_service(learner_service.into_server())
        .add_service(pedreg_replay::grpc_service(store.clone(), tokens))
        .serve_with_incoming_shutdown(pedreg_replay::grpc::nodelay_incoming(listener), {
            let server_stop = server_stop.clone();
            async move { server_stop.cancelled().await }
        });
    let server = tokio::spawn(server);
    tracing::info!(%addr, tls = !config.server.tls_cert.is_empty(), network = ?config.network, "learner serving");

    let prometheus = if config.output.prometheus_listen.is_empty() {
        None
    } else {
        let listen: SocketAddr = config.output.prometheus_listen.parse().expect("validated");
        let listener = TcpListener::bind(listen)
            .await
            .map_err(LearnerError::io(format!(
                "binding the Prometheus endpoint {listen}"
            )))?;
        tracing::info!(addr = %listener.local_addr().map_err(LearnerError::io("prometheus address"))?, "Prometheus text at /metrics");
        Some(tokio::spawn(serve_prometheus(
            listener,
            board.clone(),
            store.clone(),
            cancel.clone(),
        )))
    };

    let mut actors = if config.spawn_actors > 0 {
        Some(spawn_actors(config.spawn_actors, addr, &config)?)
    } else {
        None
    };

    tokio::select! {
        () = shutdown => tracing::info!("shutdown requested: stopping the trainer"),
        () = cancel.cancelled() => tracing::info!("trainer finished"),
    }
    if let Some(child) = actors.as_mut() {
        stop_child(child);
    }
    stop.store(true, Ordering::Relaxed);
    let outcome = tokio::task::spawn_blocking(move || trainer_thread.join())
        .await
        .map_err(|e| LearnerError::Checkpoint(format!("joining the trainer: {e}")))?
        .map_err(|_| LearnerError::Checkpoint("the training thread panicked".into()))?;
    cancel.cancel();
    // The final weights are published; now end subscriptions and drain the server.
    server_stop.cancel();
    // Actors' insert streams never end by themselves: give in-flight RPCs a moment, then drop
    // the connections (the checkpoint is already written, nothing accepted is lost).
    let abort = server.abort_handle();
    if tokio::time::timeout(Duration::from_secs(3), server)
        .await
        .is_err()
    {
        tracing::info!("closing client streams still open after 3 s");
        abort.abort();
    }
    if let Some(p) = prometheus {
        let _ = p.await;
    }
    if let Some(ingest) = shm {
        ingest.stop();
    }
    let outcome = outcome?;
    Ok(ServeOutcome {
        updates: outcome.dqn.updates(),
        checkpoint: outcome.checkpoint,
    })
}

/// A minimal HTTP/1.1 responder: `GET /metrics` gets the Prometheus text, anything else 404.
async fn serve_prometheus(
    listener: TcpListener,
    board: Arc<Board>,
    store: Arc<ReplayStore>,
    cancel: CancellationToken,
) {
    loop {
        let accepted = tokio::select! {
            a = listener.accept() => a,
            () = cancel.cancelled() => return,
        };
        let Ok((mut stream, _)) = accepted else {
            continue;
        };
        let (board, store) = (board.clone(), store.clone());
        tokio::spawn(async move {
            let mut buf = [0u8; 2048];
            let Ok(Ok(n)) =
                tokio::time::timeout(Duration::from_secs(5), stream.read(&mut buf)).await
            else {
                return;
            };
            let request = String::from_utf8_lossy(&buf[..n]);
            let (status, body) = if request.starts_with("GET /metrics") {
                let stats = store.stats();
                ("200 OK", prometheus_text(&board.metrics(), Some(&stats)))
            } else {
                ("404 Not Found", "try GET /metrics\n".to_owned())
            };
            let response = format!(
                "HTTP/1.1 {status}\r\nContent-Type: text/plain; version=0.0.4\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                body.len()
            );
            let _ = stream.write_all(response.as_bytes()).await;
        });
    }
}

/// Starts `actor --count N --learner http://ADDR` from next to this executable.
fn spawn_actors(
    count: u32,
    addr: SocketAddr,
    config: &LearnerConfig,
) -> Result<std::process::Child, LearnerError> {
    let exe =
        std::env::current_exe().map_err(LearnerError::io("locating the current executable"))?;
    let actor = exe
        .parent()
        .map(|d| d.join("actor"))
        .filter(|p| p.is_file())
        .ok_or_else(|| {
            LearnerError::Config(format!(
                "--spawn-actors needs the `actor` binary next to {}; build it with `cargo build -p pedreg-actor` (same profile)",
                exe.display()
            ))
        })?;
    let host = if addr.ip().is_unspecified() {
        "127.0.0.1".to_owned()
    } else {
        addr.ip().to_string()
    };
    let scheme = if config.server.tls_cert.is_empty() {
        "http"
    } else {
        "https"
    };
    let mut command = std::process::Command::new(&actor);
    command
        .arg("--count")
        .arg(count.to_string())
        .arg("--learner")
        .arg(format!("{scheme}://{host}:{}", addr.port()))
        .arg("--shm-service")
        .arg(&config.replay_source.shm_service);
    if !config.server.actor_token.is_empty() {
        command.env("PEDREG_ACTOR_TOKEN", &config.server.actor_token);
    }
    let child = command
        .spawn()
        .map_err(LearnerError::io(format!("starting {}", actor.display())))?;
    tracing::info!(pid = child.id(), count, actor = %actor.display(), "actors started");
    Ok(child)
}

fn stop_child(child: &mut std::process::Child) {
    // SIGTERM first so the supervisor can stop its workers; then wait a little and kill.
    // SAFETY: kill(2) on our own child, not yet reaped (try_wait below reaps it).
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
    for _ in 0..50 {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let _ = child.kill();
    let _ = child.wait();
}

/// Whether `dir` holds a checkpoint `--resume` would pick.
pub fn has_checkpoint(dir: &Path) -> bool {
    latest_checkpoint(dir).ok().flatten().is_some()
}
