//! The embedded replay store as a [`BatchSource`].

use std::path::Path;
use std::sync::Arc;

use pedreg_proto::v1::{EpisodeReport, ReplayStats};
use pedreg_replay::{ReplayError, ReplayStore};

use crate::{BatchSource, LearnerError, TrainBatch};

/// Samples from a [`ReplayStore`] in this process.
pub struct EmbeddedReplay(pub Arc<ReplayStore>);

fn replay_error(e: ReplayError) -> LearnerError {
    LearnerError::Replay(e.to_string())
}

impl BatchSource for EmbeddedReplay {
    fn sample(&self, batch_size: usize) -> Result<Option<TrainBatch>, LearnerError> {
        match self.0.sample(batch_size) {
            Ok(b) => Ok(Some(TrainBatch {
                keys: b.keys,
                observations: b.observations,
                next_observations: b.next_observations,
                actions: b.actions,
                rewards: b.rewards,
                dones: b.dones,
                weights: b.weights,
                weights_versions: b.weights_versions,
                channels: b.shape.channels,
                size: b.shape.size,
            })),
            // The rate limiter or a still-filling store: try again, nothing is wrong.
            Err(ReplayError::Timeout { .. }) => Ok(None),
            Err(e) => Err(replay_error(e)),
        }
    }

    fn update_priorities(&self, keys: &[u64], priorities: &[f32]) -> Result<(), LearnerError> {
        self.0
            .update_priorities(keys, priorities)
            .map(|_| ())
            .map_err(replay_error)
    }

    fn prioritized(&self) -> bool {
        self.0.config().prioritized.is_some()
    }

    fn len(&self) -> u64 {
        self.0.stats().size
    }

    fn drain_episode_reports(&self) -> Vec<EpisodeReport> {
        self.0.drain_episode_reports()
    }

    fn stats(&self) -> Option<ReplayStats> {
        Some(self.0.stats())
    }

    fn write_snapshot(&self, dir: &Path) -> Result<(), LearnerError> {
        self.0.write_snapshot(dir).map(|_| ()).map_err(replay_error)
    }
}
