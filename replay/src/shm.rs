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
//! the gRPC path (it calls the same [`ReplayStore::insert`]); a store that is rate-limited makes
//! the ingest thread wait, which fills the queue, which slows the publishers.
//!
//! Stale resources: a process killed mid-write (SIGKILL) leaves its node's files under
//! `/dev/shm/iox2_*` and `/tmp/iceoryx2/`. Every node created here (the ingest at start and once
//! a second, each [`ShmSink`] on connect) calls `Node::try_cleanup_dead_nodes`, which removes
//! dead nodes' ports from the service and deletes their resources; no manual step is needed.
//! If a service is left unopenable (e.g. created by an incompatible build), stop all pedreg
//! processes and remove `/dev/shm/iox2_*` and `/tmp/iceoryx2` by hand.
//!
//! Known issue (open): in a topology with many short-lived publishers on one service (the replay
//! crate's end-to-end test starts a dozen producer processes), SIGKILLing one of them sometimes
//! leaves the ingest's subscriber unable to connect to publishers created afterwards: iceoryx2
//! logs "Unable to establish connection to new sender" and those publishers' sends report a
//! recipient although the ingest never receives them, so their items are lost. With actors
//! (`tests/tests/actors.rs` kills one streaming over shm) the replacement's transitions arrive.
//! Until this is understood, fleets that must not lose a transition after a crash use gRPC.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::node::NodeBuilder;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::{BackpressureAction, BackpressureInfo, DegradationAction};
use iceoryx2::prelude::*;
use iceoryx2::signal_handling_mode::SignalHandlingMode;
use pedreg_proto::v1::insert_request::Item;
use pedreg_proto::v1::{EpisodeReport, Frame, InsertRequest, Transition};
use prost::Message;

use crate::store::Wait;
use crate::{FrameRef, ReplayError, ReplayStore};

/// The service actors publish into and the replay subscribes to.
pub const DEFAULT_SHM_SERVICE: &str = "pedreg/transitions";
/// How long a publisher retries a full subscriber queue before its send fails.
pub const SHM_SEND_TIMEOUT: Duration = Duration::from_secs(30);
/// Samples a subscriber queues per publisher.
const QUEUE: usize = 64;
/// Publishers (actor processes) one service admits.
const MAX_PUBLISHERS: usize = 64;
/// Initial slice capacity: two 3 x 200 x 200 frames; larger frames grow the segment.
const INITIAL_SLICE: usize = 2 * 3 * 200 * 200;

type Svc = ipc_threadsafe::Service;

const KIND_TRANSITION: u32 = 1;
const KIND_EPISODE: u32 = 2;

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
        .subscriber_max_borrowed_samples(4)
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
    /// ingest thread. Returns once the subscriber exists, so publishers that connect afterwards
    /// are delivered to.
    pub fn start(store: Arc<ReplayStore>, service_name: &str) -> Result<Self, ReplayError> {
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
                        ingest_loop(&node, &subscriber, &listener, &store, &stop2, &counters2);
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

fn ingest_loop(
    node: &iceoryx2::node::Node<Svc>,
    subscriber: &iceoryx2::port::subscriber::Subscriber<Svc, [u8], ShmHeader>,
    listener: &iceoryx2::port::listener::Listener<Svc>,
    store: &ReplayStore,
    stop: &AtomicBool,
    counters: &ShmCounters,
) {
    let mut last_cleanup = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        loop {
            let prepared = match subscriber.receive() {
                // Validated and compressed straight from shared memory; the sample is released
                // before the store may block, so its slot is free again.
                Ok(Some(sample)) => prepare(sample.user_header(), sample.payload(), store),
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = ?e, "shared-memory receive failed");
                    break;
                }
            };
            match prepared {
                Ok(Prepared::Transition(p)) => {
                    // Backpressure: wait for the rate limiter as long as it takes (the queue
                    // fills and the publishers wait), but stop when asked to.
                    match store.commit(*p, Wait::UntilStopped(stop)) {
                        Ok(()) => {
                            counters.transitions.fetch_add(1, Ordering::Relaxed);
                        }
                        Err(ReplayError::Invalid { .. }) => {
                            counters.rejected.fetch_add(1, Ordering::Relaxed);
                        }
                        Err(e) => tracing::warn!(error = %e, "shared-memory transition not stored"),
                    }
                }
                Ok(Prepared::Episode(e)) => match store.report_episode(e) {
                    Ok(()) => {
                        counters.episodes.fetch_add(1, Ordering::Relaxed);
                    }
                    Err(_) => {
                        counters.rejected.fetch_add(1, Ordering::Relaxed);
                    }
                },
                Err(Rejected::Counted) => {
                    counters.rejected.fetch_add(1, Ordering::Relaxed);
                }
                Err(Rejected::Layout(field, reason)) => {
                    counters.rejected.fetch_add(1, Ordering::Relaxed);
                    store.record_rejected(field, &reason);
                }
            }
            if stop.load(Ordering::Relaxed) {
                return;
            }
        }
        if last_cleanup.elapsed() > Duration::from_secs(1) {
            cleanup(node);
            last_cleanup = Instant::now();
        }
        if let Err(e) = listener.timed_wait(|_| {}, Duration::from_millis(100)) {
            tracing::warn!(error = ?e, "shared-memory wake-up wait failed");
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

enum Prepared {
    Transition(Box<crate::store::Prepared>),
    Episode(EpisodeReport),
}

enum Rejected {
    /// Refused by the store's validation (already counted there).
    Counted,
    /// The message layout itself is inconsistent.
    Layout(&'static str, String),
}

/// Validates a message and compresses its frames, borrowing them from shared memory.
fn prepare(h: &ShmHeader, payload: &[u8], store: &ReplayStore) -> Result<Prepared, Rejected> {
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
        k => Err(Rejected::Layout(
            "kind",
            format!("{k} is not a known message kind (1 transition, 2 episode report)"),
        )),
    }
}

/// An actor's publisher into the replay's shared-memory service.
pub struct ShmSink {
    _node: iceoryx2::node::Node<Svc>,
    service: PubSub,
    publisher: Publisher<Svc, [u8], ShmHeader>,
    notifier: Notifier<Svc>,
    actor_id: u32,
    timeout: Duration,
}

impl std::fmt::Debug for ShmSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShmSink")
            .field("actor_id", &self.actor_id)
            .finish_non_exhaustive()
    }
}

impl ShmSink {
    /// Opens (or creates) the service and a publisher on it. The replay's [`ShmIngest`] must be
    /// running for `send` to succeed: with no subscriber a send fails instead of vanishing.
    pub fn connect(service_name: &str, actor_id: u32) -> Result<Self, ReplayError> {
        Self::connect_with_timeout(service_name, actor_id, SHM_SEND_TIMEOUT)
    }

    /// [`ShmSink::connect`] with a chosen backpressure timeout.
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
                    BackpressureAction::Retry
                }
            })
            .create()
            .map_err(|e| transport("publisher", e))?;
        let notifier = events
            .notifier_builder()
            .create()
            .map_err(|e| transport("notifier", e))?;
        Ok(Self {
            _node: node,
            service: pubsub,
            publisher,
            notifier,
            actor_id,
            timeout,
        })
    }

    /// Publishes one item. Waits (backpressure) while the replay's queue is full; fails with a
    /// timeout after the configured time, or when no replay subscribes. Validation happens on
    /// the replay side, exactly as for gRPC.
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
                    if start.elapsed() >= self.timeout {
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
        let (a, b) = payload.split_at_mut(parts[0].len());
        for (d, s) in a.iter_mut().zip(parts[0]) {
            d.write(*s);
        }
        for (d, s) in b.iter_mut().zip(parts[1]) {
            d.write(*s);
        }
        // SAFETY: every element of the payload was written just above (`a` and `b` cover it).
        let sample = unsafe { sample.assume_init() };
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
}
