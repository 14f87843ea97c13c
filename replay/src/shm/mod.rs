//! The shared-memory path for actors on the same host (iceoryx2 0.10): a publish-subscribe
//! service of `[u8]` slices with a fixed-layout `#[repr(C)]` [`ShmHeader`] as the user header (a
//! transition's scalars in the header, its frames back to back in the payload; an episode report
//! as its protobuf encoding), and an event service `<name>/wake` that wakes the ingest.
//!
//! Delivery is lossless and bounded: safe overflow is off, publishers retry a full queue until
//! [`SHM_SEND_TIMEOUT`], and a sync handshake ([`ShmSink::connect`], [`ShmSink::flush`]) makes
//! sure items are received before a producer may exit (ARCHITECTURE.md tells why). The ingest
//! validates exactly like gRPC, through the same [`ReplayStore`](crate::ReplayStore). Every node
//! cleans up the resources of dead processes. The replay's side is `ingest`, the actor's `sink`.

mod ingest;
mod sink;

use std::time::Duration;

use iceoryx2::node::NodeBuilder;
use iceoryx2::prelude::*;
use iceoryx2::signal_handling_mode::SignalHandlingMode;

pub use ingest::{ShmCounters, ShmIngest};
pub use sink::ShmSink;

use crate::{FrameRef, ReplayError, TransitionMeta};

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

/// [`ShmHeader::flags`]: the episode ended at x_{t+1}.
const FLAG_DONE: u32 = 1;
/// [`ShmHeader::flags`]: the pilot chose the action.
const FLAG_DEMONSTRATION: u32 = 2;

/// The fixed-layout header of every shared-memory message.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("pedreg_ShmHeader_v2")]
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
    /// `FLAG_DONE` | `FLAG_DEMONSTRATION`.
    pub flags: u32,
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

impl ShmHeader {
    /// The header of a transition whose frames follow it in the payload, x_t (if any) first;
    /// an absent frame has shape and length 0.
    fn transition(
        t: &TransitionMeta,
        obs: Option<FrameRef<'_>>,
        next: Option<FrameRef<'_>>,
    ) -> Result<Self, ReplayError> {
        let absent = FrameRef {
            channels: 0,
            height: 0,
            width: 0,
            data: &[],
        };
        let (o, n) = (obs.unwrap_or(absent), next.unwrap_or(absent));
        Ok(Self {
            kind: KIND_TRANSITION,
            actor_id: t.actor_id,
            env_id: t.env_id,
            step: t.step,
            episode: t.episode,
            weights_version: t.weights_version,
            action: t.action,
            reward: t.reward,
            epsilon: t.epsilon,
            flags: (u32::from(t.done) * FLAG_DONE)
                | (u32::from(t.demonstration) * FLAG_DEMONSTRATION),
            obs_channels: o.channels,
            obs_height: o.height,
            obs_width: o.width,
            obs_len: len32(o.data.len())?,
            next_channels: n.channels,
            next_height: n.height,
            next_width: n.width,
            next_len: len32(n.data.len())?,
        })
    }

    /// A transition header's scalars.
    fn meta(&self) -> TransitionMeta {
        TransitionMeta {
            actor_id: self.actor_id,
            env_id: self.env_id,
            episode: self.episode,
            step: self.step,
            action: self.action,
            reward: self.reward,
            done: self.flags & FLAG_DONE != 0,
            weights_version: self.weights_version,
            epsilon: self.epsilon,
            demonstration: self.flags & FLAG_DEMONSTRATION != 0,
        }
    }
}

fn len32(n: usize) -> Result<u32, ReplayError> {
    u32::try_from(n)
        .map_err(|_| ReplayError::invalid("observation", format!("{n} bytes is too large")))
}

fn transport(what: &str, e: impl std::fmt::Debug) -> ReplayError {
    ReplayError::Transport(format!("iceoryx2 {what}: {e:?}"))
}

fn node(name: &str) -> Result<iceoryx2::node::Node<Svc>, ReplayError> {
    // iceoryx2 writes its own warnings to stderr in its own format (among them, once per
    // process, that it found no config file and uses the defaults, which pedreg wants): only its
    // errors get through; what pedreg needs to say about shared memory it logs itself.
    static QUIET: std::sync::Once = std::sync::Once::new();
    QUIET.call_once(|| {
        iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    });
    let node_name = NodeName::new(name).map_err(|e| transport("node name", e))?;
    let node = NodeBuilder::new()
        .name(&node_name)
        // iceoryx2's defaults, given explicitly: without a config iceoryx2 looks for a file and
        // warns at every start that it used these defaults.
        .config(&iceoryx2::config::Config::default())
        // The replay service and actors handle SIGINT/SIGTERM themselves.
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| transport("node", e))?;
    cleanup(&node);
    Ok(node)
}

fn cleanup(node: &iceoryx2::node::Node<Svc>) {
    // A dead node whose resources cannot be removed (another user's, say) stays: say so once
    // per process, not at every cleanup.
    static FAILURE_SAID: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
    let state = node.try_cleanup_dead_nodes();
    if state.cleanups > 0 {
        tracing::info!(
            cleaned = state.cleanups,
            "removed stale iceoryx2 resources of dead processes"
        );
    }
    if state.failed_cleanups > 0 && !FAILURE_SAID.swap(true, std::sync::atomic::Ordering::Relaxed) {
        tracing::warn!(
            failed = state.failed_cleanups,
            "stale iceoryx2 resources of a dead process could not be removed; if shared memory misbehaves, stop every pedreg process and remove /dev/shm/iox2_* and /tmp/iceoryx2"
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

#[cfg(test)]
mod tests;
