//! Where batches come from: a small trait the update loop samples through (the embedded replay
//! store, an external `replay serve` over gRPC ([`RemoteReplay`]), or an in-memory source for
//! tests and benchmarks), and a prefetch thread that samples and moves batches to the device
//! while the update runs.

use std::collections::VecDeque;
use std::sync::Mutex;
use std::sync::atomic::AtomicU64;
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, atomic::AtomicBool, atomic::Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use pedreg_proto::auth::with_token;
use pedreg_proto::v1::replay_client::ReplayClient;
use pedreg_proto::v1::{
    EpisodeReport, ReplayStats, SampleBatch, SampleRequest, StatusRequest, UpdatePrioritiesRequest,
};
use pedreg_qnet::NetConfig;
use pedreg_replay::{Batch, FrameShape, Returns};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::Device;
use tokio::sync::mpsc as async_mpsc;
use tokio_util::sync::CancellationToken;
use tonic::transport::{Channel, Endpoint};
use tonic::{Code, Request, Status};

use crate::LearnerError;
use crate::dqn::DeviceBatch;

/// An empty batch with room for `n` transitions of `shape` images.
pub(crate) fn empty_batch(n: usize, shape: FrameShape) -> Batch {
    let image = shape.bytes();
    Batch {
        keys: Vec::with_capacity(n),
        observations: Vec::with_capacity(n * image),
        next_observations: Vec::with_capacity(n * image),
        actions: Vec::with_capacity(n),
        rewards: Vec::with_capacity(n),
        dones: Vec::with_capacity(n),
        steps: Vec::with_capacity(n),
        weights: Vec::with_capacity(n),
        weights_versions: Vec::with_capacity(n),
        shape,
    }
}

/// What the update loop samples from.
pub trait BatchSource: Send + Sync {
    /// A batch, or `None` when none could be had in a short wait (not enough data yet).
    fn sample(&self, batch_size: usize) -> Result<Option<Batch>, LearnerError>;
    /// New priorities for sampled keys (prioritized replay only).
    fn update_priorities(&self, keys: &[u64], priorities: &[f32]) -> Result<(), LearnerError>;
    /// Whether the source samples by priority (and wants [`BatchSource::update_priorities`]).
    fn prioritized(&self) -> bool;
    /// Transitions held now.
    fn len(&self) -> u64;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Episode reports that arrived since the last call (actors send them with transitions).
    fn drain_episode_reports(&self) -> Vec<pedreg_proto::v1::EpisodeReport> {
        Vec::new()
    }
    /// Counts and rates of the replay, when the source is one.
    fn stats(&self) -> Option<pedreg_proto::v1::ReplayStats> {
        None
    }
    /// Writes a snapshot of the stored data into `dir` (for checkpoints); nothing by default.
    fn write_snapshot(&self, _dir: &std::path::Path) -> Result<(), LearnerError> {
        Ok(())
    }
}

/// One stored transition of a [`MemorySource`].
#[derive(Debug, Clone, PartialEq)]
pub struct MemoryTransition {
    pub observation: Vec<u8>,
    pub action: u32,
    pub reward: f32,
    pub next_observation: Vec<u8>,
    pub done: bool,
}

/// A fixed set of transitions sampled uniformly with replacement (tests, benchmarks).
pub struct MemorySource {
    transitions: Vec<MemoryTransition>,
    shape: FrameShape,
    rng: Mutex<ChaCha8Rng>,
}

impl MemorySource {
    pub fn new(transitions: Vec<MemoryTransition>, channels: u32, size: u32, seed: u64) -> Self {
        Self {
            transitions,
            shape: FrameShape { channels, size },
            rng: Mutex::new(ChaCha8Rng::seed_from_u64(seed)),
        }
    }

    /// `count` transitions of random images and rewards (for benchmarks).
    pub fn random(count: usize, channels: u32, size: u32, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let image = channels as usize * size as usize * size as usize;
        let mut frame = || (0..image).map(|_| rng.random::<u8>()).collect::<Vec<u8>>();
        let mut transitions = Vec::with_capacity(count);
        for i in 0..count {
            transitions.push(MemoryTransition {
                observation: frame(),
                action: (i % 4) as u32,
                reward: (i % 7) as f32 * 0.5,
                next_observation: frame(),
                done: i % 50 == 49,
            });
        }
        Self::new(transitions, channels, size, seed)
    }
}

impl BatchSource for MemorySource {
    fn sample(&self, batch_size: usize) -> Result<Option<Batch>, LearnerError> {
        if self.transitions.is_empty() {
            return Ok(None);
        }
        let picks: Vec<usize> = {
            let mut rng = self.rng.lock().expect("rng lock");
            (0..batch_size)
                .map(|_| rng.random_range(0..self.transitions.len()))
                .collect()
        };
        let mut batch = empty_batch(batch_size, self.shape);
        batch.weights.resize(batch_size, 1.0);
        batch.weights_versions.resize(batch_size, 0);
        batch.steps.resize(batch_size, 1);
        for i in picks {
            let t = &self.transitions[i];
            batch.keys.push(i as u64);
            batch.observations.extend_from_slice(&t.observation);
            batch
                .next_observations
                .extend_from_slice(&t.next_observation);
            batch.actions.push(t.action);
            batch.rewards.push(t.reward);
            batch.dones.push(t.done);
        }
        Ok(Some(batch))
    }

    fn update_priorities(&self, _: &[u64], _: &[f32]) -> Result<(), LearnerError> {
        Ok(())
    }

    fn prioritized(&self) -> bool {
        false
    }

    fn len(&self) -> u64 {
        self.transitions.len() as u64
    }
}

/// Samples on its own thread and keeps up to `depth` device batches ready, so the update
/// never waits on data it could have fetched while the previous update ran.
pub struct Prefetcher {
    receiver: Receiver<Result<DeviceBatch, LearnerError>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Prefetcher {
    /// Starts sampling once the source holds at least `min_len` transitions.
    pub fn start(
        source: Arc<dyn BatchSource>,
        batch_size: usize,
        depth: usize,
        min_len: u64,
        device: Device,
    ) -> Self {
        let (sender, receiver) = std::sync::mpsc::sync_channel(depth);
        let stop = Arc::new(AtomicBool::new(false));
        let thread_stop = stop.clone();
        let thread = std::thread::Builder::new()
            .name("learner-prefetch".into())
            .spawn(move || {
                prefetch_loop(&*source, batch_size, min_len, device, &sender, &thread_stop)
            })
            .expect("spawning the prefetch thread");
        Self {
            receiver,
            stop,
            thread: Some(thread),
        }
    }

    /// The next batch, waiting at most `timeout`.
    pub fn next(&self, timeout: Duration) -> Result<Option<DeviceBatch>, LearnerError> {
        match self.receiver.recv_timeout(timeout) {
            Ok(batch) => batch.map(Some),
            Err(RecvTimeoutError::Timeout) => Ok(None),
            Err(RecvTimeoutError::Disconnected) => {
                Err(LearnerError::Batch("the prefetch thread stopped".into()))
            }
        }
    }
}

impl Drop for Prefetcher {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Drain so a sender blocked on a full queue wakes up and sees the flag.
        while self.receiver.try_recv().is_ok() {}
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

fn prefetch_loop(
    source: &dyn BatchSource,
    batch_size: usize,
    min_len: u64,
    device: Device,
    sender: &SyncSender<Result<DeviceBatch, LearnerError>>,
    stop: &AtomicBool,
) {
    let idle = Duration::from_millis(20);
    while !stop.load(Ordering::Relaxed) {
        if source.len() < min_len {
            std::thread::sleep(idle);
            continue;
        }
        let item = match source.sample(batch_size) {
            Ok(None) => continue,
            Ok(Some(batch)) => DeviceBatch::from_host(&batch, device),
            Err(e) => Err(e),
        };
        let failed = item.is_err();
        let mut item = Some(item);
        // Bounded queue; poll so that a stop request is seen even when the queue stays full.
        let deadline = Instant::now();
        while let Some(pending) = item.take() {
            match sender.try_send(pending) {
                Ok(()) => {}
                Err(TrySendError::Full(back)) => {
                    if stop.load(Ordering::Relaxed) {
                        return;
                    }
                    item = Some(back);
                    let waited = deadline.elapsed();
                    std::thread::sleep(Duration::from_micros(if waited.as_millis() < 5 {
                        100
                    } else {
                        1000
                    }));
                }
                Err(TrySendError::Disconnected(_)) => return,
            }
        }
        if failed {
            std::thread::sleep(idle);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// An external `replay serve`.

/// First wait before reconnecting to a lost external replay; it doubles up to [`RECONNECT_MAX`]
/// and starts again from here once batches flow.
pub const RECONNECT_MIN: Duration = Duration::from_millis(200);
/// Longest wait between two reconnection attempts.
pub const RECONNECT_MAX: Duration = Duration::from_secs(5);
/// An outage of the external replay is logged when it starts, then at most once per this
/// interval until it ends (and once when it ends).
pub const OUTAGE_LOG_EVERY: Duration = Duration::from_secs(10);
/// How often the external replay's counts are fetched (for Status, Prometheus and `len`).
const STATS_EVERY: Duration = Duration::from_secs(1);
/// Longest [`RemoteReplay::sample`] waits for a batch before answering `None` (the prefetcher
/// asks again, and sees a stop request in between).
const SAMPLE_WAIT: Duration = Duration::from_millis(200);
/// Priority updates waiting to be sent; beyond this they are dropped (and counted) rather than
/// stall the update loop.
const PRIORITY_QUEUE: usize = 64;
/// Episode reports kept for the trainer; the oldest go first.
const EPISODE_QUEUE: usize = 4096;

/// `host:port`, `http://host:port` or `https://host:port` as a URI for tonic (a bare address
/// means https when `tls`, i.e. the replay's CA is configured); refuses what cannot reach a
/// `replay serve`.
pub fn replay_uri(endpoint: &str, tls: bool) -> Result<String, LearnerError> {
    let endpoint = endpoint.trim();
    let uri = pedreg_proto::client::url(endpoint, tls);
    let bad = |why: &str| {
        LearnerError::Config(format!(
            "replay_source.external = {endpoint:?} {why}; give the `replay serve` address as host:port, http://host:port or (with replay_source.external_ca) https://host:port"
        ))
    };
    let parsed: tonic::codegen::http::Uri = uri.parse().map_err(|_| bad("is not an address"))?;
    let scheme = match parsed.scheme_str() {
        Some("http") => "http",
        Some("https") if tls => "https",
        Some("https") => {
            return Err(bad(
                "asks for TLS but replay_source.external_ca is empty: set it to the CA certificate (PEM) that signed the replay's `--tls-cert`",
            ));
        }
        _ => return Err(bad("has a scheme other than http or https")),
    };
    if parsed.host().is_none_or(str::is_empty) || parsed.port_u16().is_none() {
        return Err(bad("needs a host and a port"));
    }
    if parsed.path_and_query().is_some_and(|p| p.as_str() != "/") {
        return Err(bad("has a path; only host and port are used"));
    }
    Ok(format!(
        "{scheme}://{}",
        parsed.authority().expect("a host was checked")
    ))
}

/// The channel settings every learner-side client of an external replay uses (those of every
/// pedreg client, [`pedreg_proto::client::endpoint`]: a connect timeout so an outage is seen
/// within seconds, `TCP_NODELAY`, HTTP/2 keep-alives that notice a peer that vanished), with TLS
/// when `ca_pem` is given.
fn replay_endpoint(uri: &str, ca_pem: Option<&[u8]>) -> Result<Endpoint, LearnerError> {
    pedreg_proto::client::endpoint(uri, ca_pem, Duration::from_secs(3))
        .map_err(|e| LearnerError::Config(format!("replay_source.external {uri}: {e}")))
}

/// A replay client with pedreg's message limits on a lazily connected channel (it reconnects by
/// itself after the peer went away).
pub(crate) fn replay_client(channel: Channel) -> ReplayClient<Channel> {
    ReplayClient::new(channel)
        .max_decoding_message_size(pedreg_proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(pedreg_proto::MAX_MESSAGE_BYTES)
}

/// A status in one line: code, message and the transport error under it (e.g. "connection
/// refused"), which tonic keeps as the source.
pub(crate) fn describe_status(status: &Status) -> String {
    let mut out = format!("{:?}: {}", status.code(), status.message());
    let mut source = std::error::Error::source(status);
    while let Some(e) = source {
        // hyper and tonic often repeat the text of the error they wrap.
        let text = e.to_string();
        if !out.ends_with(&text) {
            out.push_str(&format!(": {text}"));
        }
        source = e.source();
    }
    out
}

fn lock<T>(mutex: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A panicked holder cannot leave these plain values half-written.
    mutex.lock().unwrap_or_else(|e| e.into_inner())
}

/// What the background tasks and the sampling side share.
struct Shared {
    uri: String,
    token: Option<String>,
    stats: Mutex<Option<ReplayStats>>,
    prioritized: AtomicBool,
    /// Set when the replay refuses the learner for good (wrong token, bad request): sampling
    /// stops with this message instead of retrying forever.
    fatal: Mutex<Option<String>>,
    episodes: Mutex<VecDeque<EpisodeReport>>,
    priorities_applied: AtomicU64,
    priorities_dropped: AtomicU64,
    priorities_failed: AtomicU64,
}

impl Shared {
    fn request<T>(&self, message: T) -> Result<Request<T>, Status> {
        with_token(Request::new(message), self.token.as_deref())
    }
}

/// Samples from an external `replay serve` over its gRPC `Sample` stream.
///
/// A background runtime keeps one `Sample` stream open and puts batches into a bounded queue
/// (`queue` batches; the replay's stream and HTTP/2 flow control hold the rest back), so the
/// prefetcher takes a batch that is already here. Priority updates (when the replay samples by
/// priority, found out on every connect) go back through their own bounded queue and never block
/// the update. When the replay goes away the stream is reopened with exponential backoff
/// ([`RECONNECT_MIN`] doubling to [`RECONNECT_MAX`]) and the outage is logged when it starts and
/// then once per [`OUTAGE_LOG_EVERY`]; meanwhile `sample` answers `None` and the learner waits.
/// A refusal that retrying cannot fix (a wrong token, a batch size the replay refuses) and a batch
/// that does not fit the network end sampling with an error that says what to change.
pub struct RemoteReplay {
    shared: Arc<Shared>,
    batches: Mutex<async_mpsc::Receiver<SampleBatch>>,
    priorities: async_mpsc::Sender<UpdatePrioritiesRequest>,
    batch_size: usize,
    network: NetConfig,
    endpoint: Endpoint,
    cancel: CancellationToken,
    runtime: Option<tokio::runtime::Runtime>,
}

impl std::fmt::Debug for RemoteReplay {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RemoteReplay")
            .field("uri", &self.shared.uri)
            .field("batch_size", &self.batch_size)
            .finish_non_exhaustive()
    }
}

impl RemoteReplay {
    /// Starts sampling batches of `batch_size` with `returns` from `endpoint` (`host:port`,
    /// `http://host:port`, or over TLS verified against `ca_pem`) for a network of shape
    /// `network`, keeping up to `queue` batches. Does not wait for the replay: it may come up
    /// later.
    pub fn start(
        endpoint: &str,
        ca_pem: Option<&[u8]>,
        token: Option<String>,
        batch_size: usize,
        returns: Returns,
        queue: usize,
        network: NetConfig,
    ) -> Result<Self, LearnerError> {
        let uri = replay_uri(endpoint, ca_pem.is_some())?;
        let endpoint = replay_endpoint(&uri, ca_pem)?;
        if !(1..=pedreg_replay::MAX_BATCH).contains(&batch_size) {
            return Err(LearnerError::Config(format!(
                "batch size {batch_size} is outside 1 ..= {} (what a replay samples)",
                pedreg_replay::MAX_BATCH
            )));
        }
        // Checked once here so a token that cannot travel in a header fails at start.
        with_token(Request::new(()), token.as_deref()).map_err(|s| {
            LearnerError::Config(format!("replay_source.external_token: {}", s.message()))
        })?;
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("learner-replay-client")
            .enable_all()
            .build()
            .map_err(LearnerError::io(
                "starting the external replay's client runtime",
            ))?;
        let channel = {
            let _inside = runtime.enter();
            endpoint.connect_lazy()
        };
        let client = replay_client(channel);
        let shared = Arc::new(Shared {
            uri,
            token,
            stats: Mutex::new(None),
            prioritized: AtomicBool::new(false),
            fatal: Mutex::new(None),
            episodes: Mutex::new(VecDeque::new()),
            priorities_applied: AtomicU64::new(0),
            priorities_dropped: AtomicU64::new(0),
            priorities_failed: AtomicU64::new(0),
        });
        let (batch_tx, batch_rx) = async_mpsc::channel(queue.max(1));
        let (priority_tx, priority_rx) = async_mpsc::channel(PRIORITY_QUEUE);
        let cancel = CancellationToken::new();
        let request = SampleRequest {
            batch_size: batch_size as u32,
            max_batches: 0,
            return_steps: returns.steps,
            gamma: returns.gamma,
        };
        runtime.spawn(sample_loop(
            shared.clone(),
            client.clone(),
            request,
            batch_tx,
            cancel.clone(),
        ));
        runtime.spawn(priority_loop(
            shared.clone(),
            client.clone(),
            priority_rx,
            cancel.clone(),
        ));
        runtime.spawn(stats_loop(shared.clone(), client, cancel.clone()));
        tracing::info!(replay = %shared.uri, batch_size, queue, "sampling from an external replay");
        Ok(Self {
            shared,
            batches: Mutex::new(batch_rx),
            priorities: priority_tx,
            batch_size,
            network,
            endpoint,
            cancel,
            runtime: Some(runtime),
        })
    }

    /// The replay's address, as used.
    pub fn uri(&self) -> &str {
        &self.shared.uri
    }

    /// The configured endpoint, for another connection to the same replay.
    pub(crate) fn endpoint(&self) -> &Endpoint {
        &self.endpoint
    }

    /// Keeps an episode report for [`BatchSource::drain_episode_reports`] (the learner sees
    /// reports when it forwards actors' inserts to this replay).
    pub fn record_episode(&self, report: EpisodeReport) {
        let mut episodes = lock(&self.shared.episodes);
        if episodes.len() == EPISODE_QUEUE {
            episodes.pop_front();
        }
        episodes.push_back(report);
    }

    /// Priorities the replay applied (keys it still held), dropped because the queue was full,
    /// and lost because the replay could not be reached.
    pub fn priority_counts(&self) -> (u64, u64, u64) {
        (
            self.shared.priorities_applied.load(Ordering::Relaxed),
            self.shared.priorities_dropped.load(Ordering::Relaxed),
            self.shared.priorities_failed.load(Ordering::Relaxed),
        )
    }

    fn fatal(&self) -> Option<LearnerError> {
        lock(&self.shared.fatal).clone().map(LearnerError::Replay)
    }
}

impl Drop for RemoteReplay {
    fn drop(&mut self) {
        self.cancel.cancel();
        // Not a blocking shutdown: the last owner may be an async task.
        if let Some(runtime) = self.runtime.take() {
            runtime.shutdown_background();
        }
    }
}

impl BatchSource for RemoteReplay {
    /// Blocks at most a short while; must not be called on an async runtime's thread.
    fn sample(&self, batch_size: usize) -> Result<Option<Batch>, LearnerError> {
        if let Some(e) = self.fatal() {
            return Err(e);
        }
        if batch_size != self.batch_size {
            return Err(LearnerError::Batch(format!(
                "asked for {batch_size} transitions, but the stream from the external replay at {} samples batches of {}",
                self.shared.uri, self.batch_size
            )));
        }
        let runtime = self.runtime.as_ref().expect("the runtime lives until drop");
        let mut batches = lock(&self.batches);
        // The timer is made inside the runtime (`timeout` needs its time driver).
        let next =
            runtime.block_on(async { tokio::time::timeout(SAMPLE_WAIT, batches.recv()).await });
        match next {
            Err(_) => Ok(None),
            Ok(Some(batch)) => {
                decode_batch(batch, &self.network, self.batch_size, &self.shared.uri).map(Some)
            }
            // The sampling task ended: it says why in `fatal`, or the source is being dropped.
            Ok(None) => Err(self.fatal().unwrap_or_else(|| {
                LearnerError::Replay(format!(
                    "sampling from the external replay at {} stopped",
                    self.shared.uri
                ))
            })),
        }
    }

    fn update_priorities(&self, keys: &[u64], priorities: &[f32]) -> Result<(), LearnerError> {
        if keys.len() != priorities.len() {
            return Err(LearnerError::Batch(format!(
                "{} priorities for {} keys",
                priorities.len(),
                keys.len()
            )));
        }
        if !self.prioritized() || keys.is_empty() {
            return Ok(());
        }
        let request = UpdatePrioritiesRequest {
            keys: keys.to_vec(),
            priorities: priorities.to_vec(),
        };
        match self.priorities.try_send(request) {
            Ok(()) => {}
            // A slow replay costs stale priorities, never a stalled update.
            Err(async_mpsc::error::TrySendError::Full(r)) => {
                self.shared
                    .priorities_dropped
                    .fetch_add(r.keys.len() as u64, Ordering::Relaxed);
            }
            Err(async_mpsc::error::TrySendError::Closed(_)) => {}
        }
        Ok(())
    }

    fn prioritized(&self) -> bool {
        self.shared.prioritized.load(Ordering::Relaxed)
    }

    /// The replay's size at the last status poll (0 before the first).
    fn len(&self) -> u64 {
        lock(&self.shared.stats).as_ref().map_or(0, |s| s.size)
    }

    fn drain_episode_reports(&self) -> Vec<EpisodeReport> {
        lock(&self.shared.episodes).drain(..).collect()
    }

    /// The counts of the last status poll (the last known ones while the replay is away).
    fn stats(&self) -> Option<ReplayStats> {
        lock(&self.shared.stats).clone()
    }
}

/// A wire batch as a [`Batch`], refusing anything the network cannot take.
fn decode_batch(
    batch: SampleBatch,
    network: &NetConfig,
    batch_size: usize,
    uri: &str,
) -> Result<Batch, LearnerError> {
    let n = batch.transitions.len();
    if n != batch_size {
        return Err(LearnerError::Batch(format!(
            "the external replay at {uri} sent a batch of {n} transitions; {batch_size} were asked for"
        )));
    }
    let (c, s) = (network.input_channels, network.input_size);
    let mut out = empty_batch(
        n,
        FrameShape {
            channels: c,
            size: s,
        },
    );
    let bad = |i: usize, what: String| {
        LearnerError::Batch(format!(
            "the external replay at {uri} sent a transition (#{i} of a batch) the learner cannot use: {what}"
        ))
    };
    for (i, t) in batch.transitions.into_iter().enumerate() {
        for (name, frame) in [
            ("observation", &t.observation),
            ("next_observation", &t.next_observation),
        ] {
            let frame = frame
                .as_ref()
                .ok_or_else(|| bad(i, format!("`{name}` is missing")))?;
            frame.check_shape(c, s).map_err(|e| {
                bad(
                    i,
                    format!(
                        "`{name}`: {e}. The learner's network takes {c}x{s}x{s} (network.input_size = {s}); \
                         run `replay serve --frame-size {s}`, or set network.input_size and replay.frame.size to the replay's frame size"
                    ),
                )
            })?;
        }
        if t.action >= network.actions {
            return Err(bad(
                i,
                format!(
                    "action {} but the network has {} actions",
                    t.action, network.actions
                ),
            ));
        }
        if !t.reward.is_finite() {
            return Err(bad(i, format!("reward {}", t.reward)));
        }
        if !(t.weight.is_finite() && t.weight >= 0.0) {
            return Err(bad(i, format!("importance weight {}", t.weight)));
        }
        out.keys.push(t.key);
        out.observations
            .extend_from_slice(&t.observation.expect("checked").data);
        out.next_observations
            .extend_from_slice(&t.next_observation.expect("checked").data);
        out.actions.push(t.action);
        out.rewards.push(t.reward);
        out.dones.push(t.done);
        // 0: a replay older than n-step sampling, whose rewards are one step.
        out.steps.push(t.steps.max(1));
        out.weights.push(t.weight);
        out.weights_versions.push(t.weights_version);
    }
    Ok(out)
}

/// How one sampling session ended.
enum Ended {
    /// The receiving side was dropped: the learner is stopping.
    ConsumerGone,
    /// A refusal retrying cannot fix.
    Fatal(String),
    /// The replay went away (or was not there yet); `delivered` if batches came first.
    Lost { error: String, delivered: bool },
}

fn classify(uri: &str, rpc: &str, status: &Status, delivered: bool) -> Ended {
    match status.code() {
        Code::Unauthenticated | Code::PermissionDenied => Ended::Fatal(format!(
            "the external replay at {uri} refused {rpc}: {} (give the learner that replay's actor token: replay_source.external_token or PEDREG_REPLAY_TOKEN)",
            status.message()
        )),
        Code::InvalidArgument | Code::FailedPrecondition => Ended::Fatal(format!(
            "the external replay at {uri} refused {rpc}: {}",
            status.message()
        )),
        _ => Ended::Lost {
            error: format!("{rpc}: {}", describe_status(status)),
            delivered,
        },
    }
}

/// When the replay was lost and how often reconnecting failed since, for logs once per interval.
#[derive(Default)]
struct Outage {
    since: Option<Instant>,
    last_log: Option<Instant>,
    attempts: u64,
    connected_before: bool,
}

impl Outage {
    fn failed(&mut self, uri: &str, error: &str, retry_in: Duration) {
        self.attempts += 1;
        let now = Instant::now();
        let retry_in_s = retry_in.as_secs_f64();
        match self.since {
            None => {
                self.since = Some(now);
                self.last_log = Some(now);
                tracing::warn!(replay = %uri, error, retry_in_s, "external replay unreachable; the learner waits for batches and reconnects with backoff");
            }
            Some(since)
                if self
                    .last_log
                    .is_none_or(|t| t.elapsed() >= OUTAGE_LOG_EVERY) =>
            {
                self.last_log = Some(now);
                tracing::warn!(replay = %uri, error, down_s = since.elapsed().as_secs_f64(), attempts = self.attempts, retry_in_s, "external replay still unreachable");
            }
            Some(_) => {}
        }
    }

    fn connected(&mut self, uri: &str, prioritized: bool) {
        match self.since.take() {
            Some(since) if self.connected_before => {
                tracing::info!(replay = %uri, down_s = since.elapsed().as_secs_f64(), attempts = self.attempts, prioritized, "external replay reachable again; sampling resumes");
            }
            _ => tracing::info!(replay = %uri, prioritized, "connected to the external replay"),
        }
        self.connected_before = true;
        self.attempts = 0;
    }
}

async fn sample_loop(
    shared: Arc<Shared>,
    mut client: ReplayClient<Channel>,
    request: SampleRequest,
    batches: async_mpsc::Sender<SampleBatch>,
    cancel: CancellationToken,
) {
    let mut outage = Outage::default();
    let mut backoff = RECONNECT_MIN;
    loop {
        let ended = tokio::select! {
            ended = sample_session(&shared, &mut client, request, &batches, &mut outage) => ended,
            () = cancel.cancelled() => return,
        };
        match ended {
            Ended::ConsumerGone => return,
            Ended::Fatal(message) => {
                tracing::error!(replay = %shared.uri, error = %message, "the external replay refused the learner; sampling stops");
                *lock(&shared.fatal) = Some(message);
                return;
            }
            Ended::Lost { error, delivered } => {
                if delivered {
                    backoff = RECONNECT_MIN;
                }
                outage.failed(&shared.uri, &error, backoff);
            }
        }
        tokio::select! {
            () = tokio::time::sleep(backoff) => {}
            () = cancel.cancelled() => return,
        }
        backoff = (backoff * 2).min(RECONNECT_MAX);
    }
}

async fn sample_session(
    shared: &Shared,
    client: &mut ReplayClient<Channel>,
    request: SampleRequest,
    batches: &async_mpsc::Sender<SampleBatch>,
    outage: &mut Outage,
) -> Ended {
    let uri = &shared.uri;
    // Whether the replay samples by priority (it may have been restarted with another config):
    // a prioritized store accepts an empty priority update, a uniform one refuses it with
    // INVALID_ARGUMENT.
    let probe = match shared.request(UpdatePrioritiesRequest::default()) {
        Ok(r) => r,
        Err(s) => return Ended::Fatal(s.message().to_owned()),
    };
    let prioritized = match client.update_priorities(probe).await {
        Ok(_) => true,
        Err(s) if s.code() == Code::InvalidArgument => false,
        Err(s) => return classify(uri, "UpdatePriorities", &s, false),
    };
    shared.prioritized.store(prioritized, Ordering::Relaxed);
    let request = match shared.request(request) {
        Ok(r) => r,
        Err(s) => return Ended::Fatal(s.message().to_owned()),
    };
    let mut stream = match client.sample(request).await {
        Ok(response) => response.into_inner(),
        Err(s) => return classify(uri, "Sample", &s, false),
    };
    outage.connected(uri, prioritized);
    let mut delivered = false;
    loop {
        match stream.message().await {
            Ok(Some(batch)) => {
                if batches.send(batch).await.is_err() {
                    return Ended::ConsumerGone;
                }
                delivered = true;
            }
            Ok(None) => {
                return Ended::Lost {
                    error: "the replay ended the sample stream".into(),
                    delivered,
                };
            }
            Err(s) => return classify(uri, "Sample", &s, delivered),
        }
    }
}

async fn priority_loop(
    shared: Arc<Shared>,
    mut client: ReplayClient<Channel>,
    mut updates: async_mpsc::Receiver<UpdatePrioritiesRequest>,
    cancel: CancellationToken,
) {
    let mut last_log: Option<Instant> = None;
    loop {
        let update = tokio::select! {
            u = updates.recv() => match u { Some(u) => u, None => return },
            () = cancel.cancelled() => return,
        };
        let keys = update.keys.len() as u64;
        let result = match shared.request(update) {
            Ok(r) => client.update_priorities(r).await,
            Err(s) => Err(s),
        };
        match result {
            Ok(response) => {
                shared
                    .priorities_applied
                    .fetch_add(u64::from(response.into_inner().updated), Ordering::Relaxed);
            }
            Err(s) => {
                let lost = shared.priorities_failed.fetch_add(keys, Ordering::Relaxed) + keys;
                // The sampler logs outages; this says only what they cost, once per interval.
                if last_log.is_none_or(|t| t.elapsed() >= OUTAGE_LOG_EVERY) {
                    last_log = Some(Instant::now());
                    tracing::warn!(replay = %shared.uri, error = %describe_status(&s), priorities_lost = lost, "priority updates not delivered; those transitions keep their old priorities");
                }
            }
        }
    }
}

async fn stats_loop(
    shared: Arc<Shared>,
    mut client: ReplayClient<Channel>,
    cancel: CancellationToken,
) {
    let mut tick = tokio::time::interval(STATS_EVERY);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let (mut dropped_logged, mut last_log) = (0, None::<Instant>);
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            () = cancel.cancelled() => return,
        }
        if let Ok(request) = shared.request(StatusRequest {})
            && let Ok(Ok(response)) =
                tokio::time::timeout(2 * STATS_EVERY, client.replay_status(request)).await
        {
            *lock(&shared.stats) = Some(response.into_inner());
        }
        let dropped = shared.priorities_dropped.load(Ordering::Relaxed);
        if dropped > dropped_logged && last_log.is_none_or(|t| t.elapsed() >= OUTAGE_LOG_EVERY) {
            tracing::warn!(replay = %shared.uri, priorities_dropped = dropped, "priority updates dropped: the external replay takes them slower than the learner makes them");
            (dropped_logged, last_log) = (dropped, Some(Instant::now()));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dqn::check_batch;

    #[test]
    fn memory_source_samples_consistent_batches_and_the_prefetcher_delivers_them() {
        let source = Arc::new(MemorySource::random(10, 3, 36, 1));
        let batch = source.sample(8).unwrap().unwrap();
        check_batch(&batch).unwrap();
        assert_eq!(batch.len(), 8);
        let prefetch = Prefetcher::start(source, 4, 2, 1, Device::Cpu);
        for _ in 0..5 {
            let b = prefetch.next(Duration::from_secs(5)).unwrap().unwrap();
            assert_eq!(b.observations.size(), [4, 3, 36, 36]);
            assert_eq!(b.len, 4);
        }
    }

    #[test]
    fn the_prefetcher_waits_for_min_len_and_stops_when_dropped() {
        let source = Arc::new(MemorySource::random(3, 3, 36, 1));
        let prefetch = Prefetcher::start(source, 2, 2, 100, Device::Cpu);
        assert!(prefetch.next(Duration::from_millis(100)).unwrap().is_none());
        drop(prefetch);
    }

    // An external replay: a real `ReplayStore` behind the real gRPC service on 127.0.0.1, on a
    // runtime of its own that a test can drop at once (as if the process were killed).

    use pedreg_proto::auth::Tokens;
    use pedreg_proto::v1::{Frame, Transition};
    use pedreg_replay::{ReplayConfig, ReplayStore, Returns};

    const SIZE: u32 = 36;

    struct Served {
        store: Arc<ReplayStore>,
        addr: std::net::SocketAddr,
        stop: Option<tokio::sync::oneshot::Sender<()>>,
        thread: Option<JoinHandle<()>>,
    }

    impl Drop for Served {
        fn drop(&mut self) {
            drop(self.stop.take());
            if let Some(t) = self.thread.take() {
                let _ = t.join();
            }
        }
    }

    fn replay_config(frame: u32, prioritized: bool) -> ReplayConfig {
        let mut c = ReplayConfig::default();
        c.frame.size = frame;
        c.capacity = 200;
        c.min_size_to_sample = 8;
        c.prioritized = prioritized.then(pedreg_replay::Prioritized::default);
        c
    }

    fn serve_replay(config: ReplayConfig, addr: &str, tokens: Tokens) -> Served {
        let store = Arc::new(ReplayStore::new(config).unwrap());
        let (addr_tx, addr_rx) = std::sync::mpsc::channel();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let (served, addr) = (store.clone(), addr.to_owned());
        let thread = std::thread::spawn(move || {
            let runtime = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(1)
                .enable_all()
                .build()
                .unwrap();
            runtime.block_on(async move {
                let listener = tokio::net::TcpListener::bind(addr).await.unwrap();
                addr_tx.send(listener.local_addr().unwrap()).unwrap();
                tokio::spawn(pedreg_replay::grpc::serve(
                    listener,
                    served,
                    tokens,
                    None,
                    std::future::pending(),
                ));
                let _ = stopped.await;
            });
            // Connections drop without a goodbye.
            runtime.shutdown_timeout(Duration::ZERO);
        });
        Served {
            store,
            addr: addr_rx.recv_timeout(Duration::from_secs(10)).unwrap(),
            stop: Some(stop),
            thread: Some(thread),
        }
    }

    fn frame(size: u32, value: u8) -> Frame {
        Frame {
            channels: 3,
            height: size,
            width: size,
            data: vec![value; (3 * size * size) as usize],
        }
    }

    /// One episode whose frames are constant images `base + t`, action t % 4 and reward t, so a
    /// sampled transition shows whether its columns stayed together.
    fn fill(store: &ReplayStore, size: u32, episode: u64, steps: u32, base: u8) {
        for step in 0..steps {
            store
                .insert(Transition {
                    episode,
                    step,
                    observation: (step == 0).then(|| frame(size, base)),
                    next_observation: Some(frame(size, base + step as u8 + 1)),
                    action: step % 4,
                    reward: step as f32,
                    done: step + 1 == steps,
                    epsilon: 1.0,
                    ..Default::default()
                })
                .unwrap();
        }
    }

    fn next_batch(remote: &RemoteReplay, within: Duration) -> Batch {
        let deadline = Instant::now() + within;
        loop {
            if let Some(b) = remote.sample(8).unwrap() {
                return b;
            }
            assert!(Instant::now() < deadline, "no batch within {within:?}");
        }
    }

    fn check_columns(batch: &Batch, base: u8) {
        check_batch(&batch).unwrap();
        let image = (3 * SIZE * SIZE) as usize;
        for i in 0..batch.len() {
            let obs = &batch.observations[i * image..(i + 1) * image];
            let next = &batch.next_observations[i * image..(i + 1) * image];
            let t = obs[0] - base;
            assert!(obs.iter().all(|&v| v == obs[0]) && next.iter().all(|&v| v == obs[0] + 1));
            assert_eq!(
                (batch.actions[i], batch.rewards[i]),
                (u32::from(t) % 4, f32::from(t))
            );
        }
    }

    /// A plain-text client of the replay at `addr` for a SIZE px network, batches of 8.
    fn remote_at(addr: &str) -> RemoteReplay {
        remote_with(addr, Returns::ONE_STEP)
    }

    /// [`remote_at`] asking for `returns`.
    fn remote_with(addr: &str, returns: Returns) -> RemoteReplay {
        RemoteReplay::start(addr, None, None, 8, returns, 2, NetConfig::paper(SIZE)).unwrap()
    }

    /// The error that ends `remote`'s sampling, which must come before `deadline`; `accepted`
    /// says what a batch arriving instead would mean.
    fn first_error(remote: &RemoteReplay, deadline: Instant, accepted: &str) -> String {
        loop {
            match remote.sample(8) {
                Err(e) => return e.to_string(),
                Ok(_) => assert!(Instant::now() < deadline, "{accepted}"),
            }
        }
    }

    #[test]
    fn a_remote_replay_samples_the_n_step_returns_the_learner_asks_for() {
        let served = serve_replay(
            replay_config(SIZE, false),
            "127.0.0.1:0",
            Tokens::disabled(),
        );
        fill(&served.store, SIZE, 0, 20, 10);
        let returns = Returns {
            steps: 3,
            gamma: 0.5,
        };
        let addr = served.addr.to_string();
        let remote = remote_with(&addr, returns);
        let image = (3 * SIZE * SIZE) as usize;
        for _ in 0..4 {
            let batch = next_batch(&remote, Duration::from_secs(20));
            check_batch(&batch).unwrap();
            for i in 0..batch.len() {
                // Step t of 20 (rewards t) sums k = min(3, 20 − t) steps and ends at x_{t+k}.
                let t = u32::from(batch.observations[i * image] - 10);
                let k = 3.min(20 - t);
                let reward: f32 = (0..k).map(|j| 0.5f32.powi(j as i32) * (t + j) as f32).sum();
                assert_eq!(batch.steps[i], k, "step {t}");
                assert_eq!(batch.rewards[i], reward, "step {t}");
                assert_eq!(batch.dones[i], t + k == 20, "step {t}");
                assert_eq!(u32::from(batch.next_observations[i * image] - 10), t + k);
            }
        }

        // The replay refuses a return the learner should never ask for, and says why.
        let too_long = Returns {
            steps: 65,
            gamma: 0.5,
        };
        let remote = remote_with(&addr, too_long);
        let deadline = Instant::now() + Duration::from_secs(20);
        let err = first_error(&remote, deadline, "65-step returns were sampled");
        assert!(err.contains("return_steps 65"), "{err}");
    }

    #[test]
    fn a_remote_replay_samples_whole_batches_and_sends_priorities_back() {
        let served = serve_replay(replay_config(SIZE, true), "127.0.0.1:0", Tokens::disabled());
        fill(&served.store, SIZE, 0, 20, 10);
        let remote = remote_at(&served.addr.to_string());
        let batch = next_batch(&remote, Duration::from_secs(20));
        assert_eq!(batch.len(), 8);
        check_columns(&batch, 10);
        assert!(remote.prioritized(), "the replay is prioritized");
        remote.update_priorities(&batch.keys, &[2.0; 8]).unwrap();
        let deadline = Instant::now() + Duration::from_secs(10);
        // Distinct keys of the batch are what the store reports as updated.
        while remote.priority_counts().0 < 8 {
            assert!(Instant::now() < deadline, "{:?}", remote.priority_counts());
            std::thread::sleep(Duration::from_millis(20));
        }
        while remote.stats().is_none_or(|s| s.inserted_total != 20) {
            assert!(Instant::now() < deadline, "no replay counts");
            std::thread::sleep(Duration::from_millis(50));
        }
        assert_eq!(remote.len(), 20);
        assert!(
            remote.sample(4).is_err(),
            "the stream's batch size is fixed"
        );
        assert!(remote.update_priorities(&[1], &[]).is_err());
    }

    #[test]
    fn a_remote_replay_waits_through_a_restart_and_samples_the_new_one() {
        let first = serve_replay(
            replay_config(SIZE, false),
            "127.0.0.1:0",
            Tokens::disabled(),
        );
        let addr = first.addr;
        fill(&first.store, SIZE, 0, 20, 10);
        let remote = remote_at(&addr.to_string());
        check_columns(&next_batch(&remote, Duration::from_secs(20)), 10);
        assert!(!remote.prioritized());
        drop(first);
        // While it is away: no batch (after the few already queued), and no error.
        let away = Instant::now();
        let mut empty = 0;
        while away.elapsed() < Duration::from_secs(1) {
            if remote.sample(8).unwrap().is_none() {
                empty += 1;
            }
        }
        assert!(empty > 0, "batches kept coming from a stopped replay");
        let second = serve_replay(
            replay_config(SIZE, false),
            &addr.to_string(),
            Tokens::disabled(),
        );
        fill(&second.store, SIZE, 0, 20, 100);
        // The new store's frames (base 100) prove the stream was reopened, within the backoff.
        let deadline = Instant::now() + RECONNECT_MAX * 3;
        loop {
            let batch = next_batch(&remote, Duration::from_secs(20));
            if batch.observations[0] >= 100 {
                check_columns(&batch, 100);
                break;
            }
            assert!(Instant::now() < deadline, "still sampling the old replay");
        }
    }

    #[test]
    fn a_remote_replay_refuses_frames_the_network_cannot_take_and_wrong_tokens() {
        let served = serve_replay(replay_config(40, false), "127.0.0.1:0", Tokens::disabled());
        fill(&served.store, 40, 0, 20, 10);
        let remote = remote_at(&served.addr.to_string());
        let deadline = Instant::now() + Duration::from_secs(20);
        let err = first_error(&remote, deadline, "a 40 px batch was accepted");
        assert!(
            err.contains("3x40x40") && err.contains("--frame-size 36"),
            "{err}"
        );

        let guarded = serve_replay(
            replay_config(SIZE, false),
            "127.0.0.1:0",
            Tokens::new("actor-tok", "robot-tok").unwrap(),
        );
        let remote = RemoteReplay::start(
            &guarded.addr.to_string(),
            None,
            Some("robot-tok".into()),
            8,
            Returns::ONE_STEP,
            2,
            NetConfig::paper(SIZE),
        )
        .unwrap();
        let err = first_error(&remote, deadline, "a robot token sampled");
        assert!(err.contains("external_token"), "{err}");
    }
}
