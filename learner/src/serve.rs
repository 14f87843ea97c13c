//! `learner serve`: the embedded replay (or a client of an external `replay serve`), the trainer
//! thread, and one gRPC port with the Learner, Replay and health services; Prometheus text on its
//! own port; checkpoints on an interval and on shutdown; `--resume` from the newest checkpoint.
//!
//! With `replay_source.external` set, the learner samples from that replay, and its own Replay
//! service forwards every call there (inserts, sampling, priorities, status) with the learner's
//! token for it, so actors keep pointing at the learner for weights and inserts alike; same-host
//! actors on shared memory use that replay's shm service instead.

use std::future::Future;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use pedreg_proto::auth::Tokens;
use pedreg_qnet::{NetConfig, QNet};
use pedreg_replay::{OnMismatch, ReplayStore};
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tonic::transport::Server;

use crate::board::Board;
use crate::config::{ReplaySourceConfig, ServerConfig};
use crate::embedded::EmbeddedReplay;
use crate::forward::ForwardReplay;
use crate::metrics::start_prometheus;
use crate::service::{LearnerService, ReplayStatsFn};
use crate::{
    Baselines, BatchSource, DoubleDqn, Evaluator, LearnerConfig, LearnerError, LoopOptions,
    LoopOutcome, Progress, RemoteReplay, RemoteReplayConfig, Trainer, ValidConfig, Watch,
    latest_checkpoint, load_checkpoint,
};

/// Choices of one run that are not hyper-parameters.
#[derive(Debug, Clone, Default)]
pub struct ServeOptions {
    /// Continue from the newest checkpoint in `<output.dir>/checkpoints` (a fresh start if none).
    pub resume: bool,
    /// The terminal's live lines: the trainer's progress is redrawn there; without one it goes to
    /// the log as a summary line every `output.summary_every_s`.
    pub terminal: Option<indicatif::MultiProgress>,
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

/// θ of a fresh start: random, or the weights file `init_weights` (which must hold `network`).
fn initial_network(
    network: NetConfig,
    init_weights: Option<&str>,
    device: tch::Device,
) -> Result<QNet, LearnerError> {
    let Some(path) = init_weights else {
        return Ok(QNet::new(network, device).map_err(pedreg_qnet::QNetError::from)?);
    };
    let bytes =
        std::fs::read(path).map_err(LearnerError::io(format!("train.init_weights = {path:?}")))?;
    let net =
        QNet::from_safetensors(&bytes, device).map_err(|error| LearnerError::InitWeights {
            path: path.to_owned(),
            error,
        })?;
    if *net.config() != network {
        return Err(LearnerError::Config(format!(
            "train.init_weights = {path:?} holds another network ({:?}) than [network] \
             ({network:?}); use weights of this network, or set network.* to theirs",
            net.config()
        )));
    }
    tracing::info!(path = %path, "main and target networks start from these weights");
    Ok(net)
}

/// Runs until `shutdown` completes (or `train.max_updates` or `train.max_seconds` is reached),
/// then stops the actors and the trainer, writes the final checkpoint and drains the server.
pub async fn serve(
    config: ValidConfig,
    options: ServeOptions,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<ServeOutcome, LearnerError> {
    let device = config.train.device.device()?;
    if config.train.threads > 0 {
        tch::set_num_threads(config.train.threads as i32);
    }
    tch::manual_seed(config.train.seed as i64);
    let tokens = server_tokens(&config.server)?;
    let ckpt_dir = checkpoint_dir(&config);
    let start = TrainingStart::new(&config, &ckpt_dir, options.resume, device)?;
    let next_episode = start.progress.next_episode;
    let replay = ReplayBackend::start(&config, start.replay_snapshot.as_deref())?;
    let source = replay.source(config.returns());

    let shm = replay.start_shm_ingest(&config.replay_source);

    let board = Board::new(config.network);
    let loop_options = loop_options(&config, ckpt_dir.clone());
    let calibration: pedreg_sim::Calibration = config
        .calibration
        .parse()
        .map_err(LearnerError::Calibration)?;
    let baselines = Baselines::new(calibration, Some(config.output.dir.join("baselines.json")));
    let watch = Watch::new(
        options.terminal.as_ref(),
        Duration::from_secs(config.output.summary_every_s),
        baselines,
    );
    let trainer = Trainer::new(
        start.dqn,
        source.clone(),
        board.clone(),
        loop_options,
        start.progress,
    )
    .with_watch(watch);
    let time_spent = Arc::new(AtomicBool::new(false));
    let trainer = trainer.with_evaluator(
        Evaluator::new(&config.evaluation, &config.calibration, &config.output.dir)?,
        time_spent.clone(),
    );
    let stop = Arc::new(AtomicBool::new(false));
    let cancel = CancellationToken::new();
    let trainer_thread = spawn_trainer(trainer, stop.clone(), cancel.clone())?;

    // One port: Learner + Replay + health.
    let addr = listener
        .local_addr()
        .map_err(LearnerError::io("reading the listener's address"))?;
    let (health, health_service) = tonic_health::server::health_reporter();
    let server_stop = CancellationToken::new();
    let replay_stats = {
        let source = source.clone();
        Arc::new(move || source.stats()) as ReplayStatsFn
    };
    let learner_service = LearnerService::new(
        board.clone(),
        tokens.clone(),
        replay_stats.clone(),
        server_stop.clone(),
    );
    let (embedded_service, forward_service) = replay.grpc_service(&tokens)?;
    health
        .set_serving::<pedreg_proto::v1::learner_server::LearnerServer<LearnerService>>()
        .await;
    let server = server_builder(&config.server)?
        .add_service(health_service)
        .add_service(learner_service.into_server())
        .add_optional_service(embedded_service)
        .add_optional_service(forward_service)
        .serve_with_incoming_shutdown(pedreg_replay::grpc::nodelay_incoming(listener), {
            let server_stop = server_stop.clone();
            async move { server_stop.cancelled().await }
        });
    let server = tokio::spawn(server);
    tracing::info!(%addr, tls = !config.server.tls_cert.is_empty(), replay = %replay.location(), network = ?config.network, "learner serving");

    let prometheus = start_prometheus(
        &config.output.prometheus_listen,
        board.clone(),
        replay_stats,
        cancel.clone(),
    )
    .await?;

    if config.train.demonstration_loss > 0.0 && !config.pilot.is_on() {
        tracing::warn!(
            "train.demonstration_loss is on but every pilot share is 0: only actors started elsewhere with --pilot-share send demonstrations"
        );
    }
    let mut actors = if config.spawn_actors > 0 {
        Some(spawn_actors(
            config.spawn_actors,
            addr,
            &config,
            next_episode,
        )?)
    } else {
        None
    };

    let budget = async {
        match config.train.max_seconds {
            0 => std::future::pending().await,
            s => tokio::time::sleep(Duration::from_secs(s)).await,
        }
    };
    tokio::select! {
        () = shutdown => tracing::info!("shutdown requested: stopping the trainer"),
        () = cancel.cancelled() => tracing::info!("trainer finished"),
        () = budget => {
            tracing::info!(seconds = config.train.max_seconds, "train.max_seconds reached: stopping the actors and the trainer");
            time_spent.store(true, Ordering::Relaxed);
        }
    }
    if let Some(child) = actors.as_mut() {
        stop_child(child);
    }
    // Release: the trainer that sees the stop also sees `time_spent`.
    stop.store(true, Ordering::Release);
    let outcome = tokio::task::spawn_blocking(move || trainer_thread.join())
        .await?
        .map_err(|_| LearnerError::TrainerPanicked)?;
    cancel.cancel();
    // The final weights are published; now end subscriptions and drain the server.
    server_stop.cancel();
    drain(server).await;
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

/// Token checks as `server` asks for them (none only with `insecure_no_auth`, on loopback).
fn server_tokens(server: &ServerConfig) -> Result<Tokens, LearnerError> {
    if server.insecure_no_auth {
        tracing::warn!("token checks are OFF (server.insecure_no_auth, loopback only)");
        return Ok(Tokens::disabled());
    }
    Tokens::new(server.actor_token.clone(), server.robot_token.clone())
        .map_err(LearnerError::Config)
}

/// Networks, optimiser and counters, fresh or from the newest checkpoint in `checkpoints`
/// (with `resume`), and that checkpoint's replay snapshot if it has one.
struct TrainingStart {
    dqn: DoubleDqn,
    progress: Progress,
    replay_snapshot: Option<PathBuf>,
}

impl TrainingStart {
    fn new(
        config: &LearnerConfig,
        checkpoints: &Path,
        resume: bool,
        device: tch::Device,
    ) -> Result<Self, LearnerError> {
        let resume_from = if resume {
            latest_checkpoint(checkpoints)?
        } else {
            None
        };
        // A resume overwrites θ from the checkpoint: the given weights only seed a fresh start.
        let init_weights = Some(config.train.init_weights.as_str())
            .filter(|path| resume_from.is_none() && !path.is_empty());
        let net = initial_network(config.network, init_weights, device)?;
        let mut dqn = DoubleDqn::new(net, &config.train)?;
        let Some(path) = resume_from else {
            if resume {
                tracing::info!(dir = %checkpoints.display(), "no checkpoint to resume from: fresh start");
            }
            return Ok(Self {
                dqn,
                progress: Progress::default(),
                replay_snapshot: None,
            });
        };
        let state = load_checkpoint(&path, &mut dqn)?;
        tracing::info!(path = %path.display(), updates = state.counters.updates, "resumed from checkpoint");
        Ok(Self {
            dqn,
            progress: Progress {
                main_version: state.main_version,
                episodes: state.episodes,
                next_episode: state.next_episode,
            },
            replay_snapshot: Some(path.join("replay")).filter(|dir| dir.is_dir()),
        })
    }
}

/// Runs `trainer` on its own thread (libtorch blocks) until `stop`; its end, by reaching
/// `max_updates` or by failing, cancels `cancel` and so ends the whole serve.
fn spawn_trainer(
    trainer: Trainer,
    stop: Arc<AtomicBool>,
    cancel: CancellationToken,
) -> Result<std::thread::JoinHandle<Result<LoopOutcome, LearnerError>>, LearnerError> {
    std::thread::Builder::new()
        .name("learner-train".into())
        .spawn(move || {
            let outcome = trainer.run(&stop);
            cancel.cancel();
            outcome
        })
        .map_err(LearnerError::io("spawning the training thread"))
}

/// Waits for the stopped gRPC server to finish. Actors' insert streams never end by
/// themselves: in-flight RPCs get a moment, then the connections are dropped (the checkpoint
/// is already written, nothing accepted is lost).
async fn drain<T>(server: tokio::task::JoinHandle<T>) {
    let abort = server.abort_handle();
    if tokio::time::timeout(Duration::from_secs(3), server)
        .await
        .is_err()
    {
        tracing::info!("closing client streams still open after 3 s");
        abort.abort();
    }
}

/// How the trainer runs under `serve`: checkpoints, metrics and the curve in `output.dir`.
fn loop_options(config: &LearnerConfig, checkpoint_dir: PathBuf) -> LoopOptions {
    LoopOptions {
        batch_size: config.train.batch_size,
        prefetch: config.train.prefetch,
        min_replay: config.train.min_replay,
        publish_every: config.server.publish_every,
        log_every: config.output.log_every,
        max_updates: config.train.max_updates,
        priority_eps: config.train.priority_eps,
        checkpoint_dir: Some(checkpoint_dir),
        checkpoint_every: (config.output.checkpoint_every_s > 0)
            .then(|| Duration::from_secs(config.output.checkpoint_every_s)),
        checkpoints_kept: config.output.checkpoints_kept,
        // An external replay snapshots itself.
        snapshot_source: config.replay_source.external.is_empty(),
        metrics_jsonl: Some(config.output.dir.join("metrics.jsonl")),
        curve_png: Some(config.output.dir.join("training-curve.png")),
        curve_every: Duration::from_secs(config.output.curve_every_s),
    }
}

/// Starts `actor` from next to this executable with [`actor_args`].
fn spawn_actors(
    count: u32,
    addr: SocketAddr,
    config: &LearnerConfig,
    first_episode: u64,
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
    let mut command = std::process::Command::new(&actor);
    command.args(actor_args(count, addr, config, first_episode));
    if !config.server.actor_token.is_empty() {
        command.env("PEDREG_ACTOR_TOKEN", &config.server.actor_token);
    }
    let child = command
        .spawn()
        .map_err(LearnerError::io(format!("starting {}", actor.display())))?;
    tracing::info!(pid = child.id(), count, calibration = %config.calibration, run_seed = config.train.seed, first_episode, actor = %actor.display(), "actors started");
    Ok(child)
}

/// `actor --count N --learner http://ADDR --run-seed <train.seed> --first-episode E` and the
/// configuration's actor flags: E is 0 for a fresh run, where a resumed run's actors go on.
fn actor_args(
    count: u32,
    addr: SocketAddr,
    config: &LearnerConfig,
    first_episode: u64,
) -> Vec<String> {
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
    let mut args = vec![
        format!("--count={count}"),
        format!("--learner={scheme}://{host}:{}", addr.port()),
        format!("--shm-service={}", config.replay_source.shm_service),
        format!("--calibration={}", config.calibration),
        // One seed for the run: the network's initialisation and the actors' crowds and draws.
        format!("--run-seed={}", config.train.seed),
        // A resumed run's actors go on with their ε schedule and crowds.
        format!("--first-episode={first_episode}"),
        format!("--switch-share={}", config.switch_share),
        format!("--paper-start-share={}", config.paper_start_share),
    ];
    args.extend(config.pilot.actor_args(config.train.gamma));
    if !config.replay_source.external.is_empty() {
        // Through the learner, which forwards inserts to the external replay (the learner's shm
        // service does not exist then).
        args.push("--transport=grpc".into());
    }
    args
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

/// The replay a serve runs with.
enum ReplayBackend {
    Embedded(Arc<ReplayStore>),
    /// `token` is what the learner presents to that replay.
    External {
        remote: Arc<RemoteReplay>,
        token: Option<String>,
    },
}

/// The embedded Replay service or the one that forwards to an external replay (one is `None`).
type ReplayServices = (
    Option<pedreg_proto::v1::replay_server::ReplayServer<pedreg_replay::ReplayService>>,
    Option<pedreg_proto::v1::replay_server::ReplayServer<ForwardReplay>>,
);

impl ReplayBackend {
    /// A client of `replay_source.external` when set, else the embedded store, loaded from the
    /// checkpoint's replay `snapshot` when there is one.
    fn start(config: &LearnerConfig, snapshot: Option<&Path>) -> Result<Self, LearnerError> {
        if config.replay_source.external.is_empty() {
            let store = match snapshot {
                Some(dir) => {
                    ReplayStore::load_snapshot(dir, config.replay.clone(), OnMismatch::Adapt)
                }
                None => ReplayStore::new(config.replay.clone()),
            }?;
            return Ok(Self::Embedded(Arc::new(store)));
        }
        if let Some(dir) = snapshot {
            tracing::info!(dir = %dir.display(), "the checkpoint's replay snapshot is not loaded: the replay is external");
        }
        let external_ca = Some(&config.replay_source.external_ca)
            .filter(|path| !path.is_empty())
            .map(|path| pedreg_proto::client::read_ca_pem(Path::new(path)))
            .transpose()
            .map_err(LearnerError::io("replay_source.external_ca"))?;
        // The replay's write token: its own when given, else the learner's actor token.
        let token = [
            &config.replay_source.external_token,
            &config.server.actor_token,
        ]
        .into_iter()
        .find(|t| !t.is_empty())
        .cloned();
        let remote = RemoteReplay::start(RemoteReplayConfig {
            endpoint: config.replay_source.external.clone(),
            ca_pem: external_ca,
            token: token.clone(),
            batch_size: config.train.batch_size,
            returns: config.returns(),
            queue: config.train.prefetch,
            network: config.network,
        })?;
        Ok(Self::External {
            remote: Arc::new(remote),
            token,
        })
    }

    /// What the trainer samples from, with `returns`.
    fn source(&self, returns: pedreg_replay::Returns) -> Arc<dyn BatchSource> {
        match self {
            Self::Embedded(store) => Arc::new(EmbeddedReplay::new(store.clone(), returns)),
            Self::External { remote, .. } => remote.clone(),
        }
    }

    /// The Replay service this learner's port offers, with its own `tokens`.
    fn grpc_service(&self, tokens: &Tokens) -> Result<ReplayServices, LearnerError> {
        Ok(match self {
            Self::Embedded(store) => (
                Some(pedreg_replay::grpc_service(store.clone(), tokens.clone())),
                None,
            ),
            Self::External { remote, token } => (
                None,
                Some(
                    ForwardReplay::start(remote.clone(), tokens.clone(), token.clone())?
                        .into_server(),
                ),
            ),
        })
    }

    /// The shared-memory ingest into the embedded store when `replay_source.shm` asks for it
    /// (`None`, with a warning, where iceoryx2 cannot start: actors then use gRPC).
    fn start_shm_ingest(&self, source: &ReplaySourceConfig) -> Option<pedreg_replay::ShmIngest> {
        if !source.shm {
            return None;
        }
        let Self::Embedded(store) = self else {
            tracing::info!(
                "no shared-memory ingest here: same-host actors use the external replay's"
            );
            return None;
        };
        match pedreg_replay::ShmIngest::start(store.clone(), &source.shm_service) {
            Ok(ingest) => Some(ingest),
            Err(e) => {
                tracing::warn!(error = %e, "shared-memory ingest not started; actors must use gRPC");
                None
            }
        }
    }

    /// Where the replay is, for the logs.
    fn location(&self) -> &str {
        match self {
            Self::Embedded(_) => "embedded",
            Self::External { remote, .. } => remote.uri(),
        }
    }
}

/// A gRPC server builder with TLS when `server.tls_cert` is set.
fn server_builder(server: &ServerConfig) -> Result<Server, LearnerError> {
    let builder = Server::builder();
    if server.tls_cert.is_empty() {
        return Ok(builder);
    }
    let identity =
        pedreg_proto::read_tls_identity(Path::new(&server.tls_cert), Path::new(&server.tls_key))
            .map_err(LearnerError::io("server.tls_cert/tls_key"))?;
    builder
        .tls_config(tonic::transport::ServerTlsConfig::new().identity(identity))
        .map_err(LearnerError::Tls)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spawned_actors_start_at_the_runs_next_episode() {
        let config = LearnerConfig::default();
        let addr: SocketAddr = "0.0.0.0:50051".parse().unwrap();
        let fresh = actor_args(2, addr, &config, 0);
        for flag in [
            "--count=2",
            "--learner=http://127.0.0.1:50051",
            "--first-episode=0",
        ] {
            assert!(fresh.contains(&flag.to_string()), "{flag} not in {fresh:?}");
        }
        let resumed = actor_args(2, addr, &config, 1234);
        assert!(
            resumed.contains(&"--first-episode=1234".to_string()),
            "{resumed:?}"
        );
    }
}
