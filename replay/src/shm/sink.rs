//! The actor's side: a publisher that loans, writes and sends, retries a full queue until its
//! timeout, and synchronises with the ingest on connect, flush and drop.

use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::{BackpressureAction, BackpressureInfo, DegradationAction};
use iceoryx2::prelude::*;
use pedreg_proto::v1::InsertRequest;
use pedreg_proto::v1::insert_request::Item;
use prost::Message;

use super::{
    BACKPRESSURE_NAP, BACKPRESSURE_SPINS, DROP_FLUSH, Events, INITIAL_SLICE, KIND_EPISODE,
    KIND_SYNC, PubSub, RESYNC, SHM_SEND_TIMEOUT, ShmHeader, Svc, ack_service_name, node, services,
    transport,
};
use crate::{FrameRef, ReplayError, TransitionMeta};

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
    /// [`ShmIngest`](super::ShmIngest) has attached to the publisher: a sync handshake, because
    /// iceoryx2 0.10 silently drops what an exiting publisher sent into a queue the subscriber
    /// had not opened yet.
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
        match &item.item {
            Some(Item::Transition(t)) => self.send_transition(
                &TransitionMeta::from(t),
                t.observation.as_ref().map(FrameRef::from),
                t.next_observation.as_ref().map(FrameRef::from),
            ),
            Some(Item::Episode(e)) => {
                let header = ShmHeader {
                    kind: KIND_EPISODE,
                    actor_id: e.actor_id,
                    ..Default::default()
                };
                self.publish(header, [&e.encode_to_vec(), &[]])
            }
            // Shared memory never resends, so it needs no session.
            Some(Item::Session(_)) => Ok(()),
            // Sent as is, so the replay counts it as rejected, like gRPC does.
            None => {
                let header = ShmHeader {
                    actor_id: self.actor_id,
                    ..Default::default()
                };
                self.publish(header, [&[], &[]])
            }
        }
    }

    /// [`ShmSink::send`] of a transition straight from the caller's frame buffers: its frames
    /// are copied once, into shared memory, and no protobuf message is built.
    pub fn send_transition(
        &mut self,
        t: &TransitionMeta,
        obs: Option<FrameRef<'_>>,
        next: Option<FrameRef<'_>>,
    ) -> Result<(), ReplayError> {
        let header = ShmHeader::transition(t, obs, next)?;
        let no_frame: &[u8] = &[];
        self.publish(
            header,
            [
                obs.map_or(no_frame, |o| o.data),
                next.map_or(no_frame, |n| n.data),
            ],
        )
    }

    fn publish(&mut self, header: ShmHeader, parts: [&[u8]; 2]) -> Result<(), ReplayError> {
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
