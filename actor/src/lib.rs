//! `actor --count N`: a supervisor of N actor processes, each running the simulator with an
//! ε-greedy policy from the learner's newest main weights and streaming every transition to the
//! replay (iceoryx2 on the learner's host, gRPC from anywhere).
//!
//! - [`supervisor`]: starts, watches and restarts worker processes.
//! - [`worker`]: one actor process's loop.
//! - [`schedule`]: exploration schedules (the paper's, Ape-X's) and seed derivation.
//! - [`demonstrations`]: episodes the HRI map's pilot drives.
//! - [`starts`], [`switching`]: where training episodes start and whether their ratio switches.
//! - [`shaping`]: the reward shaping by the HRI maps.

pub mod demonstrations;
mod error;
pub mod schedule;
pub mod shaping;
pub mod starts;
pub mod supervisor;
pub mod switching;
pub mod worker;

pub use error::ActorError;
