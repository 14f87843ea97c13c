//! The replay store and the replay service (gRPC and iceoryx2 ingest).
//!
//! Actors produce 3 x 200 x 200 u8 frames; stored naively, 100 000 transitions would be 24 GB.
//! The [`ReplayStore`] keeps each frame once (a transition references x_t and x_{t+1}, and
//! consecutive transitions share a frame), lz4-compressed, under a hard cap in transitions and in
//! bytes with FIFO eviction. It samples uniformly (the paper) or in proportion to priority
//! (Ape-X), and a samples-per-insert rate limiter with finite timeouts keeps learner and actors
//! in step. Snapshots carry it across restarts.
//!
//! Transports: [`grpc_service`] / [`GrpcSink`] (any host) and [`ShmIngest`] / [`ShmSink`]
//! (iceoryx2 shared memory, same host; see the [`shm`] module for delivery guarantees and the
//! clean-up of resources left by killed processes). Both validate through
//! [`ReplayStore::insert`].
//!
//! ```
//! use pedreg_proto::v1::{Frame, Transition};
//! use pedreg_replay::{FrameShape, ReplayConfig, ReplayStore};
//!
//! let config = ReplayConfig {
//!     capacity: 100,
//!     min_size_to_sample: 2,
//!     frame: FrameShape { channels: 3, size: 8 },
//!     ..ReplayConfig::default()
//! };
//! let store = ReplayStore::new(config).unwrap();
//! let frame = |v: u8| Frame { channels: 3, height: 8, width: 8, data: vec![v; 192] };
//! for step in 0..3 {
//!     store.insert(Transition {
//!         step,
//!         observation: (step == 0).then(|| frame(0)),
//!         next_observation: Some(frame(step as u8 + 1)),
//!         reward: 1.0,
//!         ..Default::default()
//!     }).unwrap();
//! }
//! assert_eq!(store.frames_stored(), 4, "3 transitions share 4 frames");
//! let batch = store.sample(32).unwrap();
//! assert_eq!(batch.observations.len(), 32 * 192);
//! ```

pub mod codec;
mod config;
mod error;
pub mod grpc;
mod resends;
pub mod shm;
mod snapshot;
mod store;
mod sumtree;

pub use config::{FrameShape, Prioritized, ReplayConfig};
pub use error::ReplayError;
pub use grpc::{GrpcSink, ReplayService, grpc_service};
pub use pedreg_proto::v1::InsertSummary;
pub use resends::Resends;
pub use shm::{DEFAULT_SHM_SERVICE, ShmIngest, ShmSink};
pub use snapshot::{OnMismatch, SnapshotInfo};
pub use store::{
    Batch, FrameRef, Inserted, MAX_BATCH, MAX_RETURN_STEPS, NUM_ACTIONS, ReplayStore, Returns,
    TransitionMeta,
};

#[cfg(test)]
mod tests;
