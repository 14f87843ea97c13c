//! The shared-memory path for actors on the same host (iceoryx2 0.10).
//!
//! One publish-subscribe service (default [`DEFAULT_SHM_SERVICE`]) carries `[u8]` slices with a
//! fixed-layout `#[repr(C)]` [`ShmHeader`] as the user header: a transition's scalars in the
//! header, its frames (x_0 at step 0, then x_{t+1}) back to back in the payload; an episode
//! report as its protobuf encoding. An event service `<name>/wake` wakes the ingest thread, which
//! sleeps on its listener instead of polling.
//!
//! Delivery is lossless: safe overflow is off (iceoryx2's default would overwrite the oldest
//! queued sample) and publishers retry a full queue (backpressure) until
//! [`SHM_SEND_TIMEOUT`] passes, then fail the send with a timeout error instead of blocking
//! forever on a dead or stuck subscriber. The ingest thread validates and counts exactly like
//! the gRPC path (the same [`ReplayStore`] validation); a store that is rate-limited makes the
//! ingest thread wait, which fills the queue, which slows the publishers.
//!
//! Handshake and flush. iceoryx2 0.10 lets a publisher's `send` succeed (and report one
//! recipient) into the queue of a connection the subscriber has not opened yet; the subscriber
//! opens it on its next `receive`. A publisher that is dropped (its process exits, or is killed)
//! before that removes the connection and its data segment, and every item in that queue is lost
//! without an error on either side; the subscriber only logs "Unable to establish connection to
//! new sender" because the sender's data segment is already gone. A short-lived producer that
//! sends fewer items than the queue holds and exits hits this every time the ingest thread is
//! not scheduled in between (`short_lived_publishers_lose_nothing` reproduces it without the
//! handshake). So every [`ShmSink`] synchronises with the ingest: [`ShmSink::connect`] sends a
//! sync message and returns only once the ingest has acknowledged it (the subscriber is attached
//! from then on), and [`ShmSink::flush`] (also run, bounded, when a sink with unacknowledged
//! items is dropped) does the same later: an acknowledgement means every item sent before it
//! was received and validated, then stored or counted as rejected. Acknowledgements travel over
//! a per-publisher event service `<name>/ack/<publisher id>`: the sink owns its listener (the
//! receiving side of an iceoryx2 event exists before anyone notifies it, so no such window).
//!
//! Throughput. The ingest thread takes up to [`INGEST_BATCH`] queued samples at a time and
//! validates and compresses them on a small thread pool, borrowing the payloads straight out of
//! shared memory; it then releases the samples and commits the results in the order received,
//! so per-publisher order, counts and the store's episode linking are as with one thread. The
//! queue stays bounded: iceoryx2's per-publisher queue plus the borrowed batch.
//!
//! Stale resources: a process killed mid-write (SIGKILL) leaves its node's files under
//! `/dev/shm/iox2_*` and `/tmp/iceoryx2/`. Every node created here (the ingest at start and once
//! a second, each [`ShmSink`] on connect) calls `Node::try_cleanup_dead_nodes`, which removes
//! dead nodes' ports from the service and deletes their resources; no manual step is needed.
//! Items a killed producer had already sent into the attached queue are still received. If a
//! service is left unopenable (e.g. created by an incompatible build), stop all pedreg processes
//! and remove `/dev/shm/iox2_*` and `/tmp/iceoryx2` by hand.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::node::NodeBuilder;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::{BackpressureAction, BackpressureInfo, DegradationAction};
use iceoryx2::prelude::*;
use iceoryx2::signal_handling_mode::SignalHandlingMode;
use pedreg_proto::v1::insert_request::Item;
use pedreg_proto::v1::{EpisodeReport, Frame, InsertRequest, Transition};
use prost::Message;
use rayon::prelude::*;

use crate::store::Wait;
use crate::{FrameRef, ReplayError, ReplayStore};

/// The service actors publish into and the replay subscribes to.
pub const DEFAULT_SHM_SERVICE: &str = "pedreg/transitions";
/// How long a publisher retries a full subscriber queue before its send fails.
pub const SHM_SEND_TIMEOUT: Duration = Duration::from_secs(30);
/// Samples a subscriber queues per publisher.
const QUEUE: usize = 64;
/// Samples the ingest borrows at once (per publisher) and prepares in parallel.
pub const INGEST_BATCH: usize = 16;
/// How often a sink waiting for an acknowledgement sends its sync message again (in case the
/// replay's subscriber was replaced meanwhile).
const RESYNC: Duration = Duration::from_secs(1);
/// Retries of a full queue before a blocked publisher naps between retries, and the nap.
const BACKPRESSURE_SPINS: u64 = 16;
const BACKPRESSURE_NAP: Duration = Duration::from_micros(100);
/// Longest a dropped sink waits for the replay to confirm its last items.
const DROP_FLUSH: Duration = Duration::from_secs(5);
/// Publishers (actor processes) one service admits.
const MAX_PUBLISHERS: usize = 64;
/// Initial slice capacity: two 3 x 200 x 200 frames; larger frames grow the segment.
const INITIAL_SLICE: usize = 2 * 3 * 200 * 200;

type Svc = ipc_threadsafe::Service;

const KIND_TRANSITION: u32 = 1;
const KIND_EPISODE: u32 = 2;
/// A sync request: `episode` carries the token the ingest acknowledges (an event id 1..=255 on
/// the sender's ack service).
const KIND_SYNC: u32 = 3;

/// The fixed-layout header of every shared-memory message.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("pedreg_ShmHeader_v1")]
pub struct ShmHeader {
    pub kind: u32,
    pub actor_id: u32,
    pub env_id: u32,
    pub step: u32,
    pub episode: u64,
    pub weights_version: u64,
    pub action: u32,
    pub reward: f32,
    pub epsilon: f32,
    pub done: u32,
    /// Shape and length of x_t in the payload (length 0: absent).
    pub obs_channels: u32,
    pub obs_height: u32,
    pub obs_width: u32,
    pub obs_len: u32,
    /// Shape and length of x_{t+1} after it (length 0: absent).
    pub next_channels: u32,
    pub next_height: u32,
    pub next_width: u32,
    pub next_len: u32,
}

fn transport(what: &str, e: impl std::fmt::Debug) -> ReplayError {
    ReplayError::Transport(format!("iceoryx2 {what}: {e:?}"))
}

fn node(name: &str) -> Result<iceoryx2::node::Node<Svc>, ReplayError> {
    let node_name = NodeName::new(name).map_err(|e| transport("node name", e))?;
    let node = NodeBuilder::new()
        .name(&node_name)
        // The replay service and actors handle SIGINT/SIGTERM themselves.
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| transport("node", e))?;
    cleanup(&node);
    Ok(node)
}

fn cleanup(node: &iceoryx2::node::Node<Svc>) {
    let state = node.try_cleanup_dead_nodes();
    if state.cleanups > 0 || state.failed_cleanups > 0 {
        tracing::info!(
            cleaned = state.cleanups,
            failed = state.failed_cleanups,
            "removed stale iceoryx2 resources of dead processes"
        );
    }
}

type PubSub = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u8], ShmHeader>;
type Events = iceoryx2::service::port_factory::event::PortFactory<Svc>;

fn services(
    node: &iceoryx2::node::Node<Svc>,
    service_name: &str,
) -> Result<(PubSub, Events), ReplayError> {
    let name = ServiceName::new(service_name).map_err(|e| transport("service name", e))?;
    let pubsub = node
        .service_builder(&name)
        .publish_subscribe::<[u8]>()
        .user_header::<ShmHeader>()
        .enable_safe_overflow(false)
        .subscriber_max_buffer_size(QUEUE)
        .subscriber_max_borrowed_samples(INGEST_BATCH)
        .history_size(0)
        .max_publishers(MAX_PUBLISHERS)
        .max_subscribers(4)
        .max_nodes(MAX_PUBLISHERS + 8)
        .open_or_create()
        .map_err(|e| transport(&format!("service {service_name}"), e))?;
    let wake = ServiceName::new(&format!("{service_name}/wake"))
        .map_err(|e| transport("service name", e))?;
    let events = node
        .service_builder(&wake)
        .event()
        .max_notifiers(MAX_PUBLISHERS)
        .max_listeners(4)
        .max_nodes(MAX_PUBLISHERS + 8)
        .open_or_create()
        .map_err(|e| transport(&format!("event service {service_name}/wake"), e))?;
    Ok((pubsub, events))
}

fn ack_service_name(service_name: &str, publisher: u128) -> String {
    format!("{service_name}/ack/{publisher}")
}

/// Tells the sink that published `publisher`'s sync message `token` that it was handled. A sink
/// that is gone (its service no longer exists) is not an error.
fn acknowledge(node: &iceoryx2::node::Node<Svc>, service_name: &str, publisher: u128, token: u64) {
    let result = (|| {
        let name = ServiceName::new(&ack_service_name(service_name, publisher))
            .map_err(|e| transport("service name", e))?;
        let service = node
            .service_builder(&name)
            .event()
            .open()
            .map_err(|e| transport("ack service", e))?;
        let notifier = service
            .notifier_builder()
            .create()
            .map_err(|e| transport("ack notifier", e))?;
        notifier
            .notify_with_custom_event_id(EventId::new(token as usize))
            .map_err(|e| transport("ack", e))?;
        Ok::<_, ReplayError>(())
    })();
    if let Err(e) = result {
        tracing::debug!(error = %e, publisher, "sync not acknowledged (is the sink gone?)");
    }
}

/// Counts of one ingest.
#[derive(Debug, Default)]
pub struct ShmCounters {
    pub transitions: AtomicU64,
    pub episodes: AtomicU64,
    pub rejected: AtomicU64,
}

/// The replay's shared-memory subscriber: a background thread that wakes on events, validates
/// and inserts into the store.
#[derive(Debug)]
pub struct ShmIngest {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    counters: Arc<ShmCounters>,
}

impl ShmIngest {
    /// Opens (or creates) the service, cleans up stale resources of dead processes and starts the
    /// ingest thread with [`ShmIngest::default_threads`] preparing threads. Returns once the
    /// subscriber exists, so publishers that connect afterwards are delivered to.
    pub fn start(store: Arc<ReplayStore>, service_name: &str) -> Result<Self, ReplayError> {
        Self::start_with_threads(store, service_name, Self::default_threads())
    }

    /// Threads that validate and compress: the machine's cores, at most 4.
    pub fn default_threads() -> usize {
        std::thread::available_parallelism().map_or(1, |n| n.get().min(4))
    }

    /// [`ShmIngest::start`] with `threads` validating and compressing in parallel (1: all on the
    /// ingest thread).
    pub fn start_with_threads(
        store: Arc<ReplayStore>,
        service_name: &str,
        threads: usize,
    ) -> Result<Self, ReplayError> {
        if threads == 0 {
            return Err(ReplayError::Transport(
                "the shared-memory ingest needs at least one thread".into(),
            ));
        }
        let pool = if threads > 1 {
            Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .thread_name(|i| format!("replay-shm-prep-{i}"))
                    .build()
                    .map_err(|e| {
                        ReplayError::Transport(format!("cannot start the ingest pool: {e}"))
                    })?,
            )
        } else {
            None
        };
        let stop = Arc::new(AtomicBool::new(false));
        let counters = Arc::new(ShmCounters::default());
        let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel(1);
        let name = service_name.to_string();
        let (stop2, counters2) = (stop.clone(), counters.clone());
        let thread = std::thread::Builder::new()
            .name("replay-shm-ingest".into())
            .spawn(move || {
                let setup = (|| {
                    let node = node("pedreg-replay")?;
                    let (pubsub, events) = services(&node, &name)?;
                    let subscriber = pubsub
                        .subscriber_builder()
                        .buffer_size(QUEUE)
                        .set_degradation_handler(|_, _| DegradationAction::Warn)
                        .create()
                        .map_err(|e| transport("subscriber", e))?;
                    let listener = events
                        .listener_builder()
                        .create()
                        .map_err(|e| transport("listener", e))?;
                    Ok((node, subscriber, listener, pubsub))
                })();
                match setup {
                    Ok((node, subscriber, listener, pubsub)) => {
                        let _ = ready_tx.send(Ok(()));
                        drop(pubsub);
                        let ingest = Ingest {
                            node: &node,
                            service_name: &name,
                            store: &store,
                            stop: &stop2,
                            counters: &counters2,
                            pool: pool.as_ref(),
                        };
                        ingest.run(&subscriber, &listener);
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                    }
                }
            })
            .map_err(|e| ReplayError::Transport(format!("cannot start the ingest thread: {e}")))?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(Self {
                stop,
                thread: Some(thread),
                counters,
            }),
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(e)
            }
            Err(_) => Err(ReplayError::Transport(
                "the ingest thread died while starting".into(),
            )),
        }
    }

    /// Counts of what this ingest accepted and refused.
    pub fn counters(&self) -> &ShmCounters {
        &self.counters
    }

    /// Stops the thread after the message in hand; returns when it has ended.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for ShmIngest {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// What the ingest thread works with.
struct Ingest<'a> {
    node: &'a iceoryx2::node::Node<Svc>,
    service_name: &'a str,
    store: &'a ReplayStore,
    stop: &'a AtomicBool,
    counters: &'a ShmCounters,
    pool: Option<&'a rayon::ThreadPool>,
}

/// One received message, borrowed from shared memory for the length of a batch.
struct View<'s> {
    header: ShmHeader,
    payload: &'s [u8],
    publisher: u128,
}

impl Ingest<'_> {
    fn run(
        &self,
        subscriber: &iceoryx2::port::subscriber::Subscriber<Svc, [u8], ShmHeader>,
        listener: &iceoryx2::port::listener::Listener<Svc>,
    ) {
        let mut last_cleanup = Instant::now();
        let mut samples = Vec::with_capacity(INGEST_BATCH);
        while !self.stop.load(Ordering::Relaxed) {
            loop {
                while samples.len() < INGEST_BATCH {
                    match subscriber.receive() {
                        Ok(Some(sample)) => samples.push(sample),
                        Ok(None) => break,
                        // Every queue we read holds its share of the batch already.
                        Err(iceoryx2::port::ReceiveError::ExceedsMaxBorrows) => break,
                        Err(e) => {
                            tracing::warn!(error = ?e, "shared-memory receive failed");
                            break;
                        }
                    }
                }
                if samples.is_empty() {
                    break;
                }
                let views: Vec<View<'_>> = samples
                    .iter()
                    .map(|s| View {
                        header: *s.user_header(),
                        payload: s.payload(),
                        publisher: s.header().publisher_id().value(),
                    })
                    .collect();
                // Validated and compressed straight from shared memory, in parallel; results in
                // the order received.
                let prepared: Vec<Result<Prepared, Rejected>> = match self.pool {
                    Some(pool) if views.len() > 1 => {
                        pool.install(|| views.par_iter().map(|v| prepare(v, self.store)).collect())
                    }
                    _ => views.iter().map(|v| prepare(v, self.store)).collect(),
                };
                // The samples are released before the store may block, so their slots are free.
                drop(views);
                samples.clear();
                for p in prepared {
                    self.commit(p);
                    if self.stop.load(Ordering::Relaxed) {
                        return;
                    }
                }
            }
            if last_cleanup.elapsed() > Duration::from_secs(1) {
                cleanup(self.node);
                last_cleanup = Instant::now();
            }
            if let Err(e) = listener.timed_wait(|_| {}, Duration::from_millis(100)) {
                tracing::warn!(error = ?e, "shared-memory wake-up wait failed");
                std::thread::sleep(Duration::from_millis(10));
            }
        }
    }

    fn commit(&self, prepared: Result<Prepared, Rejected>) {
        let counters = self.counters;
        match prepared {
            Ok(Prepared::Transition(p)) => {
                // Backpressure: wait for the rate limiter as long as it takes (the queue fills
                // and the publishers wait), but stop when asked to.
                match self.store.commit(*p, Wait::UntilStopped(self.stop)) {
                    Ok(()) => {
                        counters.transitions.fetch_add(1, Ordering::Relaxed);
                    }
                    Err(ReplayError::Invalid { .. }) => {
                        counters.rejected.fetch_add(1, Ordering::Relaxed);
                    }
                    Err(e) => tracing::warn!(error = %e, "shared-memory transition not stored"),
                }
            }
            Ok(Prepared::Episode(e)) => match self.store.report_episode(e) {
                Ok(()) => {
                    counters.episodes.fetch_add(1, Ordering::Relaxed);
                }
                Err(_) => {
                    counters.rejected.fetch_add(1, Ordering::Relaxed);
                }
            },
            // Everything this publisher sent before it has been handled above.
            Ok(Prepared::Sync { publisher, token }) => {
                acknowledge(self.node, self.service_name, publisher, token);
            }
            Err(Rejected::Counted) => {
                counters.rejected.fetch_add(1, Ordering::Relaxed);
            }
            Err(Rejected::Layout(field, reason)) => {
                counters.rejected.fetch_add(1, Ordering::Relaxed);
                self.store.record_rejected(field, &reason);
            }
        }
    }
}

enum Prepared {
    Transition(Box<crate::store::Prepared>),
    Episode(EpisodeReport),
    Sync { publisher: u128, token: u64 },
}

enum Rejected {
    /// Refused by the store's validation (already counted there).
    Counted,
    /// The message layout itself is inconsistent.
    Layout(&'static str, String),
}

/// Validates a message and compresses its frames, borrowing them from shared memory.
fn prepare(v: &View<'_>, store: &ReplayStore) -> Result<Prepared, Rejected> {
    let (h, payload) = (&v.header, v.payload);
    match h.kind {
        KIND_TRANSITION => {
            let (o, n) = (h.obs_len as usize, h.next_len as usize);
            if o + n != payload.len() {
                return Err(Rejected::Layout(
                    "payload",
                    format!(
                        "holds {} bytes but the header announces {o} + {n}",
                        payload.len()
                    ),
                ));
            }
            let obs = (o > 0).then(|| FrameRef {
                channels: h.obs_channels,
                height: h.obs_height,
                width: h.obs_width,
                data: &payload[..o],
            });
            let next = (n > 0).then(|| FrameRef {
                channels: h.next_channels,
                height: h.next_height,
                width: h.next_width,
                data: &payload[o..],
            });
            let t = Transition {
                actor_id: h.actor_id,
                env_id: h.env_id,
                episode: h.episode,
                step: h.step,
                observation: None,
                action: h.action,
                reward: h.reward,
                next_observation: None,
                done: h.done != 0,
                weights_version: h.weights_version,
                epsilon: h.epsilon,
            };
            store
                .prepare(t, obs, next)
                .map(|p| Prepared::Transition(Box::new(p)))
                .map_err(|_| Rejected::Counted)
        }
        KIND_EPISODE => EpisodeReport::decode(payload)
            .map(Prepared::Episode)
            .map_err(|e| Rejected::Layout("episode", format!("does not decode: {e}"))),
        KIND_SYNC => Ok(Prepared::Sync {
            publisher: v.publisher,
            token: h.episode,
        }),
        k => Err(Rejected::Layout(
            "kind",
            format!("{k} is not a known message kind (1 transition, 2 episode report, 3 sync)"),
        )),
    }
}

/// An actor's publisher into the replay's shared-memory service.
pub struct ShmSink {
    _node: iceoryx2::node::Node<Svc>,
    service: PubSub,
    publisher: Publisher<Svc, [u8], ShmHeader>,
    notifier: Notifier<Svc>,
    _ack_service: Events,
    ack: Listener<Svc>,
    actor_id: u32,
    timeout: Duration,
    /// The last sync token sent (1..=255).
    token: u64,
    /// Items sent since the last acknowledged sync.
    unconfirmed: u64,
}

impl std::fmt::Debug for ShmSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShmSink")
            .field("actor_id", &self.actor_id)
            .field("unconfirmed", &self.unconfirmed)
            .finish_non_exhaustive()
    }
}

impl ShmSink {
    /// Opens (or creates) the service and a publisher on it, and waits until the replay's
    /// [`ShmIngest`] has attached to the publisher (a sync handshake, see the module docs).
    /// Fails when no replay subscribes, or after [`SHM_SEND_TIMEOUT`] without an answer.
    pub fn connect(service_name: &str, actor_id: u32) -> Result<Self, ReplayError> {
        Self::connect_with_timeout(service_name, actor_id, SHM_SEND_TIMEOUT)
    }

    /// [`ShmSink::connect`] with a chosen backpressure (and handshake) timeout.
    pub fn connect_with_timeout(
        service_name: &str,
        actor_id: u32,
        timeout: Duration,
    ) -> Result<Self, ReplayError> {
        let node = node(&format!("pedreg-actor-{actor_id}"))?;
        let (pubsub, events) = services(&node, service_name)?;
        let publisher = pubsub
            .publisher_builder()
            .initial_max_slice_len(INITIAL_SLICE)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(2)
            .set_degradation_handler(|_, _| DegradationAction::Warn)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(move |info: &BackpressureInfo| {
                if info.elapsed_time >= timeout {
                    BackpressureAction::DiscardDataAndFail
                } else {
                    // iceoryx2 calls sched_yield up to 10 000 times before it sleeps; on a small
                    // machine that spinning takes the CPU the ingest needs to drain the queue.
                    if info.retries >= BACKPRESSURE_SPINS {
                        std::thread::sleep(BACKPRESSURE_NAP);
                    }
                    BackpressureAction::Retry
                }
            })
            .create()
            .map_err(|e| transport("publisher", e))?;
        let notifier = events
            .notifier_builder()
            .create()
            .map_err(|e| transport("notifier", e))?;
        let ack_name = ack_service_name(service_name, publisher.id().value());
        let ack_service = node
            .service_builder(
                &ServiceName::new(&ack_name).map_err(|e| transport("service name", e))?,
            )
            .event()
            .max_listeners(1)
            .max_notifiers(4)
            .max_nodes(4)
            .event_id_max_value(255)
            .open_or_create()
            .map_err(|e| transport(&format!("event service {ack_name}"), e))?;
        let ack = ack_service
            .listener_builder()
            .create()
            .map_err(|e| transport("ack listener", e))?;
        let mut sink = Self {
            _node: node,
            service: pubsub,
            publisher,
            notifier,
            _ack_service: ack_service,
            ack,
            actor_id,
            timeout,
            token: 0,
            unconfirmed: 0,
        };
        sink.sync(timeout)?;
        Ok(sink)
    }

    /// Publishes one item. Waits (backpressure) while the replay's queue is full; fails with a
    /// timeout after the configured time, or when no replay subscribes. Validation happens on
    /// the replay side, exactly as for gRPC. Received for certain once a later
    /// [`ShmSink::flush`] returns.
    pub fn send(&mut self, item: InsertRequest) -> Result<(), ReplayError> {
        let empty = Frame::default();
        let encoded;
        let (header, parts): (ShmHeader, [&[u8]; 2]) = match &item.item {
            Some(Item::Transition(t)) => {
                let o = t.observation.as_ref().unwrap_or(&empty);
                let n = t.next_observation.as_ref().unwrap_or(&empty);
                (
                    ShmHeader {
                        kind: KIND_TRANSITION,
                        actor_id: t.actor_id,
                        env_id: t.env_id,
                        step: t.step,
                        episode: t.episode,
                        weights_version: t.weights_version,
                        action: t.action,
                        reward: t.reward,
                        epsilon: t.epsilon,
                        done: u32::from(t.done),
                        obs_channels: o.channels,
                        obs_height: o.height,
                        obs_width: o.width,
                        obs_len: len32(o.data.len())?,
                        next_channels: n.channels,
                        next_height: n.height,
                        next_width: n.width,
                        next_len: len32(n.data.len())?,
                    },
                    [&o.data, &n.data],
                )
            }
            Some(Item::Episode(e)) => {
                encoded = e.encode_to_vec();
                (
                    ShmHeader {
                        kind: KIND_EPISODE,
                        actor_id: e.actor_id,
                        ..Default::default()
                    },
                    [&encoded[..], &[][..]],
                )
            }
            // Sent as is, so the replay counts it as rejected, like gRPC does.
            None => (
                ShmHeader {
                    actor_id: self.actor_id,
                    ..Default::default()
                },
                [&[][..], &[][..]],
            ),
        };
        self.deliver(header, parts, self.timeout)?;
        self.unconfirmed += 1;
        Ok(())
    }

    /// Waits until the replay has received and handled (stored, or counted as rejected) every
    /// item sent so far. Fails like [`ShmSink::send`], or with a timeout when no acknowledgement
    /// comes within the configured timeout.
    pub fn flush(&mut self) -> Result<(), ReplayError> {
        self.sync(self.timeout)
    }

    /// Items sent since the last acknowledged sync (0 after a successful [`ShmSink::flush`]).
    pub fn unconfirmed(&self) -> u64 {
        self.unconfirmed
    }

    /// Sends a sync message and waits for its acknowledgement, sending it again every
    /// [`RESYNC`] (a replay that restarted never saw the first one).
    fn sync(&mut self, within: Duration) -> Result<(), ReplayError> {
        self.token = self.token % 255 + 1;
        let token = self.token;
        let header = ShmHeader {
            kind: KIND_SYNC,
            actor_id: self.actor_id,
            episode: token,
            ..Default::default()
        };
        let start = Instant::now();
        loop {
            let left = within.saturating_sub(start.elapsed());
            self.deliver(header, [&[][..], &[][..]], left)?;
            let sent = Instant::now();
            loop {
                let mut acked = false;
                let wait = within
                    .saturating_sub(start.elapsed())
                    .min(RESYNC.saturating_sub(sent.elapsed()));
                self.ack
                    .timed_wait(
                        |a| acked |= a.id.as_value() as u64 == token,
                        wait.max(Duration::from_millis(1)),
                    )
                    .map_err(|e| transport("ack wait", e))?;
                if acked {
                    self.unconfirmed = 0;
                    return Ok(());
                }
                if start.elapsed() >= within {
                    return Err(ReplayError::Timeout {
                        what: "shared-memory sync",
                        waited: start.elapsed(),
                        detail: format!(
                            "the replay did not confirm receipt ({} items unconfirmed; is it stuck, rate-limited or gone?)",
                            self.unconfirmed
                        ),
                    });
                }
                if sent.elapsed() >= RESYNC {
                    break;
                }
            }
        }
    }

    /// Sends one message, retrying while the replay's subscriber has not taken it, for up to
    /// `within`; wakes the ingest.
    fn deliver(
        &self,
        header: ShmHeader,
        parts: [&[u8]; 2],
        within: Duration,
    ) -> Result<(), ReplayError> {
        let start = Instant::now();
        let mut pause = Duration::from_micros(100);
        loop {
            match self.send_once(header, parts)? {
                0 => {
                    // No subscriber took it. Either none exists (an error, not a silent loss),
                    // or the replay's subscriber has not attached to this new publisher yet and
                    // the queue is full (iceoryx2 then refuses to block): send it again shortly.
                    use iceoryx2::service::port_factory::PortFactory;
                    if self.service.dynamic_config().number_of_subscribers() == 0 {
                        return Err(ReplayError::Transport(
                            "no replay service subscribes to shared memory (is `replay serve` or `learner serve` running with shared-memory ingest?)".into(),
                        ));
                    }
                    if start.elapsed() >= within {
                        return Err(ReplayError::Timeout {
                            what: "shared-memory send",
                            waited: start.elapsed(),
                            detail: "the replay's subscriber never took the item".into(),
                        });
                    }
                    std::thread::sleep(pause);
                    pause = (pause * 2).min(Duration::from_millis(10));
                }
                _ => {
                    if let Err(e) = self.notifier.notify() {
                        tracing::warn!(error = ?e, "could not wake the replay ingest");
                    }
                    return Ok(());
                }
            }
        }
    }

    /// One loan, copy and send; the number of subscribers that received it.
    fn send_once(&self, header: ShmHeader, parts: [&[u8]; 2]) -> Result<usize, ReplayError> {
        let len = parts[0].len() + parts[1].len();
        let mut sample = self
            .publisher
            .loan_slice_uninit(len)
            .map_err(|e| transport("loan", e))?;
        *sample.user_header_mut() = header;
        let payload = sample.payload_mut();
        // The copies below rely on it (iceoryx2 loans exactly `len`); one compare per send.
        assert_eq!(
            payload.len(),
            len,
            "iceoryx2 loaned a payload of another length"
        );
        // Two memcpys: a per-element `MaybeUninit::write` loop is not turned into one, and was a
        // third of the producer's time in the transport bench.
        let dst = payload.as_mut_ptr().cast::<u8>();
        // SAFETY: the payload holds exactly `len` bytes, `parts[0]` goes to its start and
        // `parts[1]` right after, so both copies stay inside it; a loaned sample cannot overlap
        // the caller's slices. After the copies every byte is written, so `assume_init` holds.
        let sample = unsafe {
            std::ptr::copy_nonoverlapping(parts[0].as_ptr(), dst, parts[0].len());
            std::ptr::copy_nonoverlapping(
                parts[1].as_ptr(),
                dst.add(parts[0].len()),
                parts[1].len(),
            );
            sample.assume_init()
        };
        match sample.send() {
            Ok(n) => Ok(n),
            Err(iceoryx2::port::SendError::UnableToDeliver) => Err(ReplayError::Timeout {
                what: "shared-memory send",
                waited: self.timeout,
                detail: "the replay's queue stayed full (is the replay stuck or dead?)".into(),
            }),
            Err(e) => Err(transport("send", e)),
        }
    }
}

impl Drop for ShmSink {
    /// Waits (bounded) for the replay to confirm what it has not yet confirmed, so that a
    /// producer that exits right after its last send loses nothing.
    fn drop(&mut self) {
        if self.unconfirmed > 0 {
            let n = self.unconfirmed;
            if let Err(e) = self.sync(self.timeout.min(DROP_FLUSH)) {
                tracing::warn!(error = %e, unconfirmed = n, "shared-memory sink closed without the replay confirming its last items");
            }
        }
    }
}

fn len32(n: usize) -> Result<u32, ReplayError> {
    u32::try_from(n)
        .map_err(|_| ReplayError::invalid("observation", format!("{n} bytes is too large")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{FrameShape, ReplayConfig};

    fn frame(v: u8) -> Frame {
        Frame {
            channels: 3,
            height: 16,
            width: 16,
            data: vec![v; 3 * 16 * 16],
        }
    }

    #[test]
    fn in_process_round_trip_is_lossless_and_validates() {
        let store = Arc::new(
            ReplayStore::new(ReplayConfig {
                capacity: 1000,
                min_size_to_sample: 1,
                frame: FrameShape {
                    channels: 3,
                    size: 16,
                },
                ..ReplayConfig::default()
            })
            .unwrap(),
        );
        let name = format!("pedreg-test/{}/unit", std::process::id());
        let ingest = ShmIngest::start(store.clone(), &name).unwrap();
        let mut sink = ShmSink::connect(&name, 0).unwrap();
        for step in 0..300u32 {
            let t = Transition {
                step,
                observation: (step == 0).then(|| frame(0)),
                next_observation: Some(frame(step as u8)),
                ..Default::default()
            };
            sink.send(InsertRequest {
                item: Some(Item::Transition(t)),
            })
            .unwrap();
        }
        let bad = Transition {
            action: 9,
            observation: Some(frame(0)),
            next_observation: Some(frame(1)),
            env_id: 1,
            ..Default::default()
        };
        sink.send(InsertRequest {
            item: Some(Item::Transition(bad)),
        })
        .unwrap();
        let start = Instant::now();
        while store.stats().inserted_total < 300 || store.stats().rejected_total < 1 {
            assert!(
                start.elapsed() < Duration::from_secs(10),
                "{:?}",
                store.stats()
            );
            std::thread::sleep(Duration::from_millis(10));
        }
        assert_eq!(store.stats().inserted_total, 300);
        assert_eq!(ingest.counters().rejected.load(Ordering::Relaxed), 1);
        store.check_consistency().unwrap();
        ingest.stop();
    }

    fn transition(actor: u32, step: u32) -> InsertRequest {
        InsertRequest {
            item: Some(Item::Transition(Transition {
                actor_id: actor,
                step,
                observation: (step == 0).then(|| frame(0)),
                next_observation: Some(frame((step % 200) as u8 + 1)),
                ..Default::default()
            })),
        }
    }

    /// Producers that send fewer items than the queue holds and go away at once: without the
    /// handshake and flush, iceoryx2 dropped the items of those the ingest had not attached to
    /// yet (e.g. 140 of 150 arrived here).
    #[test]
    fn short_lived_publishers_lose_nothing() {
        let store = Arc::new(
            ReplayStore::new(ReplayConfig {
                capacity: 10_000,
                min_size_to_sample: 1,
                frame: FrameShape {
                    channels: 3,
                    size: 16,
                },
                max_actors: 64,
                ..ReplayConfig::default()
            })
            .unwrap(),
        );
        let name = format!("pedreg-test/{}/short", std::process::id());
        let ingest = ShmIngest::start(store.clone(), &name).unwrap();
        let mut sent = 0u64;
        for actor in 0..30u32 {
            let mut sink = ShmSink::connect(&name, actor).unwrap();
            for step in 0..5u32 {
                sink.send(transition(actor, step)).unwrap();
                sent += 1;
            }
            if actor % 2 == 0 {
                sink.flush().unwrap();
                assert_eq!(sink.unconfirmed(), 0);
                // Confirmed means stored: no waiting needed.
                assert_eq!(store.stats().inserted_total, sent);
            }
            // Odd actors rely on the flush when the sink is dropped.
        }
        assert_eq!(store.stats().inserted_total, sent);
        assert_eq!(ingest.counters().transitions.load(Ordering::Relaxed), sent);
        store.check_consistency().unwrap();
        ingest.stop();
    }

    /// Many items through the parallel preparation: order per publisher (the store refuses a
    /// step whose predecessor it has not linked) and exact counts, with one and with four threads.
    #[test]
    fn parallel_preparation_keeps_order_and_counts() {
        for threads in [1, 4] {
            let store = Arc::new(
                ReplayStore::new(ReplayConfig {
                    capacity: 10_000,
                    min_size_to_sample: 1,
                    frame: FrameShape {
                        channels: 3,
                        size: 16,
                    },
                    ..ReplayConfig::default()
                })
                .unwrap(),
            );
            let name = format!("pedreg-test/{}/par{threads}", std::process::id());
            let ingest = ShmIngest::start_with_threads(store.clone(), &name, threads).unwrap();
            let senders: Vec<_> = (0..2u32)
                .map(|actor| {
                    let name = name.clone();
                    std::thread::spawn(move || {
                        let mut sink = ShmSink::connect(&name, actor).unwrap();
                        for step in 0..1000u32 {
                            sink.send(transition(actor, step)).unwrap();
                        }
                        sink.flush().unwrap();
                    })
                })
                .collect();
            for s in senders {
                s.join().unwrap();
            }
            let st = store.stats();
            assert_eq!(
                (st.inserted_total, st.rejected_total),
                (2000, 0),
                "{threads} threads"
            );
            store.check_consistency().unwrap();
            ingest.stop();
        }
        assert!(
            ShmIngest::start_with_threads(
                Arc::new(ReplayStore::new(ReplayConfig::default()).unwrap()),
                "pedreg-test/zero",
                0
            )
            .is_err()
        );
    }
}
