//! An external `replay serve` as a [`BatchSource`]: a background runtime keeps the `Sample`
//! stream open, sends priorities back and polls the replay's counts, reconnecting with backoff.

use std::collections::VecDeque;
use std::sync::Mutex;
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, atomic::AtomicBool, atomic::Ordering};
use std::time::{Duration, Instant};

use pedreg_proto::auth::with_token;
use pedreg_proto::client::{Backoff, describe_status, replay_client};
use pedreg_proto::v1::replay_client::ReplayClient;
use pedreg_proto::v1::{
    EpisodeReport, Frame, ReplayStats, SampleBatch, SampleRequest, SampledTransition,
    StatusRequest, UpdatePrioritiesRequest,
};
use pedreg_qnet::NetConfig;
use pedreg_replay::{Batch, FrameShape, Resends, Returns};
use tokio::sync::mpsc as async_mpsc;
use tokio_util::sync::CancellationToken;
use tonic::transport::{Channel, Endpoint};
use tonic::{Code, Request, Status};

use crate::{BatchSource, LearnerError};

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
    pedreg_proto::client::endpoint(uri, ca_pem, Duration::from_secs(3)).map_err(|error| {
        LearnerError::ReplayEndpoint {
            uri: uri.to_owned(),
            error,
        }
    })
}

fn lock<T>(mutex: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A panicked holder cannot leave these plain values half-written.
    mutex.lock().unwrap_or_else(|e| e.into_inner())
}

/// Episode reports seen in forwarded inserts, waiting for the trainer.
#[derive(Default)]
struct Episodes {
    queue: VecDeque<EpisodeReport>,
    /// The replay store's rule for telling a resent report from a new one.
    resends: Resends,
}

impl Episodes {
    fn record(&mut self, report: EpisodeReport, session: Option<u64>) {
        if let Some(session) = session {
            if self.resends.environments() >= EPISODE_QUEUE {
                self.resends.clear(); // far more environments than any run has: start over
            }
            let env = (report.actor_id, report.env_id);
            if !self.resends.new_report(session, env, report.episode) {
                return;
            }
        }
        if self.queue.len() == EPISODE_QUEUE {
            self.queue.pop_front();
        }
        self.queue.push_back(report);
    }
}

/// What the background tasks and the sampling side share.
struct Shared {
    uri: String,
    token: Option<String>,
    stats: Mutex<Option<ReplayStats>>,
    prioritized: AtomicBool,
    /// Set when the replay refuses the learner for good (wrong token, bad request): sampling
    /// stops with this message instead of retrying forever.
    fatal: Mutex<Option<Refusal>>,
    episodes: Mutex<Episodes>,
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

/// Where a [`RemoteReplay`] samples from and what it asks for.
#[derive(Clone)]
pub struct RemoteReplayConfig {
    /// `host:port`, `http://host:port`, or with `ca_pem` also `https://host:port`.
    pub endpoint: String,
    /// The CA certificate (PEM) that signed the replay's; TLS when given.
    pub ca_pem: Option<Vec<u8>>,
    /// The replay's write token (its actor token).
    pub token: Option<String>,
    /// Transitions per batch; the replay's stream samples only this size.
    pub batch_size: usize,
    pub returns: Returns,
    /// Batches kept ready.
    pub queue: usize,
    /// The network the batches must fit.
    pub network: NetConfig,
}

impl RemoteReplay {
    /// Starts sampling as `config` says. Does not wait for the replay: it may come up later.
    pub fn start(config: RemoteReplayConfig) -> Result<Self, LearnerError> {
        let RemoteReplayConfig {
            endpoint,
            ca_pem,
            token,
            batch_size,
            returns,
            queue,
            network,
        } = config;
        let uri = replay_uri(&endpoint, ca_pem.is_some())?;
        let endpoint = replay_endpoint(&uri, ca_pem.as_deref())?;
        if !(1..=pedreg_replay::MAX_BATCH).contains(&batch_size) {
            return Err(LearnerError::Config(format!(
                "batch size {batch_size} is outside 1 ..= {} (what a replay samples)",
                pedreg_replay::MAX_BATCH
            )));
        }
        // Checked once here so a token that cannot travel in a header fails at start.
        with_token(Request::new(()), token.as_deref()).map_err(LearnerError::ReplayToken)?;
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
            episodes: Mutex::new(Episodes::default()),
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
    /// reports when it forwards actors' inserts to this replay), once: a report an actor resends
    /// in the same insert `session` after a broken stream is dropped, as the replay drops it.
    pub fn record_episode(&self, report: EpisodeReport, session: Option<u64>) {
        lock(&self.shared.episodes).record(report, session);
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
        lock(&self.shared.fatal)
            .clone()
            .map(|refusal| refusal.error(&self.shared.uri))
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
            Ok(None) => Err(self.fatal().unwrap_or_else(|| LearnerError::ReplayStopped {
                uri: self.shared.uri.clone(),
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
        lock(&self.shared.episodes).queue.drain(..).collect()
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
    let bad = |i: usize, what: String| {
        LearnerError::Batch(format!(
            "the external replay at {uri} sent a transition (#{i} of a batch) the learner cannot use: {what}"
        ))
    };
    for (i, t) in batch.transitions.iter().enumerate() {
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
    }
    let ts = batch.transitions;
    let images = |image: fn(&SampledTransition) -> &Option<Frame>| {
        ts.iter()
            .map(|t| image(t).as_ref().expect("checked").data.as_slice())
            .collect::<Vec<_>>()
            .concat()
    };
    Ok(Batch {
        keys: ts.iter().map(|t| t.key).collect(),
        observations: images(|t| &t.observation),
        next_observations: images(|t| &t.next_observation),
        actions: ts.iter().map(|t| t.action).collect(),
        rewards: ts.iter().map(|t| t.reward).collect(),
        dones: ts.iter().map(|t| t.done).collect(),
        // 0: a replay older than n-step sampling, whose rewards are one step.
        steps: ts.iter().map(|t| t.steps.max(1)).collect(),
        weights: ts.iter().map(|t| t.weight).collect(),
        weights_versions: ts.iter().map(|t| t.weights_version).collect(),
        demonstrations: ts.iter().map(|t| t.demonstration).collect(),
        shape: FrameShape {
            channels: c,
            size: s,
        },
    })
}

/// How one sampling session ended.
enum Ended {
    /// The receiving side was dropped: the learner is stopping.
    ConsumerGone,
    /// A refusal retrying cannot fix.
    Fatal(Refusal),
    /// The replay went away (or was not there yet); `delivered` if batches came first.
    Lost { error: String, delivered: bool },
}

/// The external replay's refusal of a call, for good: kept for every later `sample`.
#[derive(Clone)]
struct Refusal {
    rpc: &'static str,
    status: Status,
    hint: &'static str,
}

impl Refusal {
    fn error(self, uri: &str) -> LearnerError {
        LearnerError::ReplayRefused {
            uri: uri.to_owned(),
            rpc: self.rpc,
            status: self.status,
            hint: self.hint,
        }
    }
}

fn classify(rpc: &'static str, status: Status, delivered: bool) -> Ended {
    let hint = match status.code() {
        Code::Unauthenticated | Code::PermissionDenied => {
            " (give the learner that replay's actor token: replay_source.external_token or PEDREG_REPLAY_TOKEN)"
        }
        Code::InvalidArgument | Code::FailedPrecondition => "",
        _ => {
            return Ended::Lost {
                error: format!("{rpc}: {}", describe_status(&status)),
                delivered,
            };
        }
    };
    Ended::Fatal(Refusal { rpc, status, hint })
}

/// Says something at most once per interval (outage logs: once when it starts, then now and
/// then).
#[derive(Default)]
struct Throttle {
    last: Option<Instant>,
}

impl Throttle {
    /// Counts now as said (an outage's first log, which is always said).
    fn said(&mut self) {
        self.last = Some(Instant::now());
    }

    /// Whether [`OUTAGE_LOG_EVERY`] has passed since the last time this answered yes.
    fn ready(&mut self) -> bool {
        let ready = self.last.is_none_or(|t| t.elapsed() >= OUTAGE_LOG_EVERY);
        if ready {
            self.said();
        }
        ready
    }
}

/// The sample stream's reconnects: the backoff, and the logs of an outage (when it starts, then
/// at most once per [`OUTAGE_LOG_EVERY`], and when it ends).
struct Reconnect {
    backoff: Backoff,
    logs: Throttle,
    connected_before: bool,
}

impl Reconnect {
    fn new() -> Self {
        Self {
            backoff: Backoff::new(RECONNECT_MIN, RECONNECT_MAX),
            logs: Throttle::default(),
            connected_before: false,
        }
    }

    /// Logs a lost or refused connection and returns the wait before the next attempt; a
    /// session that `delivered` batches starts the backoff over.
    fn failed(&mut self, uri: &str, error: &str, delivered: bool) -> Duration {
        if delivered {
            self.backoff.succeeded();
        }
        let retry_in = self.backoff.failed();
        let retry_in_s = format!("{:.1}", retry_in.as_secs_f64());
        let outage = self.backoff.outage().expect("a failure was counted");
        if outage.failures == 1 {
            self.logs.said();
            tracing::warn!(replay = %uri, error, %retry_in_s, "external replay unreachable; the learner waits for batches and reconnects with backoff");
        } else if self.logs.ready() {
            tracing::warn!(replay = %uri, error, down_s = format!("{:.1}", outage.since.elapsed().as_secs_f64()), attempts = outage.failures, %retry_in_s, "external replay still unreachable");
        }
        retry_in
    }

    fn connected(&mut self, uri: &str, prioritized: bool) {
        match self.backoff.reconnected() {
            Some(outage) if self.connected_before => {
                tracing::info!(replay = %uri, down_s = format!("{:.1}", outage.since.elapsed().as_secs_f64()), attempts = outage.failures, prioritized, "external replay reachable again; sampling resumes");
            }
            _ => tracing::info!(replay = %uri, prioritized, "connected to the external replay"),
        }
        self.connected_before = true;
    }
}

async fn sample_loop(
    shared: Arc<Shared>,
    mut client: ReplayClient<Channel>,
    request: SampleRequest,
    batches: async_mpsc::Sender<SampleBatch>,
    cancel: CancellationToken,
) {
    let mut reconnect = Reconnect::new();
    loop {
        let ended = tokio::select! {
            ended = sample_session(&shared, &mut client, request, &batches, &mut reconnect) => ended,
            () = cancel.cancelled() => return,
        };
        match ended {
            Ended::ConsumerGone => return,
            Ended::Fatal(refusal) => {
                let error = refusal.clone().error(&shared.uri);
                tracing::error!(replay = %shared.uri, %error, "the external replay refused the learner; sampling stops");
                *lock(&shared.fatal) = Some(refusal);
                return;
            }
            Ended::Lost { error, delivered } => {
                let retry_in = reconnect.failed(&shared.uri, &error, delivered);
                tokio::select! {
                    () = tokio::time::sleep(retry_in) => {}
                    () = cancel.cancelled() => return,
                }
            }
        }
    }
}

async fn sample_session(
    shared: &Shared,
    client: &mut ReplayClient<Channel>,
    request: SampleRequest,
    batches: &async_mpsc::Sender<SampleBatch>,
    reconnect: &mut Reconnect,
) -> Ended {
    let uri = &shared.uri;
    // Whether the replay samples by priority (it may have been restarted with another config):
    // a prioritized store accepts an empty priority update, a uniform one refuses it with
    // INVALID_ARGUMENT.
    let probe = match shared.request(UpdatePrioritiesRequest::default()) {
        Ok(r) => r,
        Err(status) => return classify("UpdatePriorities", status, false),
    };
    let prioritized = match client.update_priorities(probe).await {
        Ok(_) => true,
        Err(s) if s.code() == Code::InvalidArgument => false,
        Err(s) => return classify("UpdatePriorities", s, false),
    };
    shared.prioritized.store(prioritized, Ordering::Relaxed);
    let request = match shared.request(request) {
        Ok(r) => r,
        Err(status) => return classify("Sample", status, false),
    };
    let mut stream = match client.sample(request).await {
        Ok(response) => response.into_inner(),
        Err(s) => return classify("Sample", s, false),
    };
    reconnect.connected(uri, prioritized);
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
            Err(s) => return classify("Sample", s, delivered),
        }
    }
}

async fn priority_loop(
    shared: Arc<Shared>,
    mut client: ReplayClient<Channel>,
    mut updates: async_mpsc::Receiver<UpdatePrioritiesRequest>,
    cancel: CancellationToken,
) {
    let mut logs = Throttle::default();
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
                if logs.ready() {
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
    let (mut dropped_logged, mut logs) = (0, Throttle::default());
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
        if dropped > dropped_logged && logs.ready() {
            tracing::warn!(replay = %shared.uri, priorities_dropped = dropped, "priority updates dropped: the external replay takes them slower than the learner makes them");
            dropped_logged = dropped;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(actor_id: u32, env_id: u32, episode: u64) -> EpisodeReport {
        EpisodeReport {
            actor_id,
            env_id,
            episode,
            ..Default::default()
        }
    }

    #[test]
    fn a_report_resent_in_its_session_is_kept_once() {
        let mut episodes = Episodes::default();
        let mut keep = |actor, env, episode, session| {
            episodes.record(report(actor, env, episode), session);
        };
        keep(1, 0, 0, Some(7));
        keep(1, 0, 1, Some(7));
        keep(1, 0, 1, Some(7)); // resent after a broken stream
        keep(1, 0, 0, Some(7)); // older than the newest: resent too
        keep(1, 1, 1, Some(7)); // another environment of the same actor
        keep(1, 0, 0, Some(8)); // a restarted actor: a new session counts from 0 again
        keep(1, 0, 0, None); // a stream without a session is not deduplicated
        keep(1, 0, 0, None);
        let kept: Vec<_> = episodes
            .queue
            .iter()
            .map(|r| (r.actor_id, r.env_id, r.episode))
            .collect();
        assert_eq!(
            kept,
            [
                (1, 0, 0),
                (1, 0, 1),
                (1, 1, 1),
                (1, 0, 0),
                (1, 0, 0),
                (1, 0, 0)
            ]
        );
    }
}
