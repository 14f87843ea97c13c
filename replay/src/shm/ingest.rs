//! The replay's side: a thread that wakes on events, borrows batches of samples out of shared
//! memory, validates and compresses them in parallel and commits them one publisher's item at a
//! time in turn, each publisher's in the order received.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::port::DegradationAction;
use pedreg_proto::v1::EpisodeReport;
use prost::Message;
use rayon::prelude::*;

use super::{
    INGEST_BATCH, KIND_EPISODE, KIND_SYNC, KIND_TRANSITION, QUEUE, ShmHeader, Svc, acknowledge,
    cleanup, node, services, transport,
};
use crate::store::Wait;
use crate::{FrameRef, ReplayError, ReplayStore};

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
                // What every publisher has queued, up to its borrow limit. A batch capped in total
                // would be filled from the first-connected publisher alone (iceoryx2 scans its
                // connections in order), and while the rate limiter holds the inserts back the
                // others would wait behind it: one of two actors made a fifth of the other's
                // episodes (docs/replay.md, "Fairness").
                loop {
                    match subscriber.receive() {
                        Ok(Some(sample)) => samples.push(sample),
                        Ok(None) => break,
                        // Every queue with data has lent its share already.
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
                // the order received, committed in `fair_order`.
                let prepared: Vec<Result<Prepared, Rejected>> = match self.pool {
                    Some(pool) if views.len() > 1 => {
                        pool.install(|| views.par_iter().map(|v| prepare(v, self.store)).collect())
                    }
                    _ => views.iter().map(|v| prepare(v, self.store)).collect(),
                };
                let order = fair_order(&views.iter().map(|v| v.publisher).collect::<Vec<_>>());
                // The samples are released before the store may block, so their slots are free.
                drop(views);
                samples.clear();
                let mut prepared: Vec<Option<_>> = prepared.into_iter().map(Some).collect();
                for i in order {
                    if let Some(p) = prepared[i].take() {
                        self.commit(p);
                    }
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
                match self.store.commit(p, Wait::UntilStopped(self.stop)) {
                    Ok(_) => {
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

/// The order to commit a round's items in (indices into `publishers`, which names each item's
/// publisher): every publisher's first item, then every publisher's second, and so on, the
/// publishers in the order they first appear. Each publisher's own items keep their order,
/// which the store needs (a step follows its predecessor; a sync follows what came before it).
pub(super) fn fair_order(publishers: &[u128]) -> Vec<usize> {
    let mut seen: Vec<(u128, usize)> = Vec::new();
    let mut keyed: Vec<(usize, usize, usize)> = publishers
        .iter()
        .enumerate()
        .map(|(i, &p)| {
            let position = match seen.iter().position(|&(q, _)| q == p) {
                Some(position) => position,
                None => {
                    seen.push((p, 0));
                    seen.len() - 1
                }
            };
            let rank = seen[position].1;
            seen[position].1 += 1;
            (rank, position, i)
        })
        .collect();
    keyed.sort_unstable();
    keyed.into_iter().map(|(_, _, i)| i).collect()
}

enum Prepared {
    Transition(crate::store::Prepared),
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
            store
                .prepare(h.meta(), obs, next)
                .map(Prepared::Transition)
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
