//! Where batches come from: a small trait the update loop samples through, implemented by the
//! embedded replay store ([`crate::EmbeddedReplay`]), an external `replay serve` over gRPC
//! ([`crate::RemoteReplay`]) and an in-memory source for tests and benchmarks ([`MemorySource`]).

use pedreg_replay::{Batch, FrameShape};

use crate::LearnerError;

mod memory;

pub use memory::{MemorySource, MemoryTransition};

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

/// Every column of `batch` has one entry per transition, the images their full size, and each
/// reward covers 1 ..= [`pedreg_replay::MAX_RETURN_STEPS`] steps: a batch from any source is
/// checked here before it becomes tensors.
pub(crate) fn check_batch(batch: &Batch) -> Result<(), LearnerError> {
    let n = batch.len();
    let image = batch.shape.bytes();
    let ok = batch.actions.len() == n
        && batch.rewards.len() == n
        && batch.dones.len() == n
        && batch.steps.len() == n
        && batch.weights.len() == n
        && batch.weights_versions.len() == n
        && batch.demonstrations.len() == n
        && batch.observations.len() == n * image
        && batch.next_observations.len() == n * image;
    if !ok {
        let FrameShape { channels, size } = batch.shape;
        return Err(LearnerError::Batch(format!(
            "batch columns disagree: {} actions, {n} keys, {} rewards, {} observation bytes for {channels}x{size}x{size} images",
            batch.actions.len(),
            batch.rewards.len(),
            batch.observations.len(),
        )));
    }
    let most = pedreg_replay::MAX_RETURN_STEPS;
    if let Some(k) = batch.steps.iter().find(|k| !(1..=most).contains(*k)) {
        return Err(LearnerError::Batch(format!(
            "a transition's reward covers {k} steps; 1 ..= {most} are possible"
        )));
    }
    Ok(())
}
