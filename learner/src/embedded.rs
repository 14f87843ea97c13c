//! The embedded replay store as a [`BatchSource`].

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use pedreg_proto::v1::{EpisodeReport, ReplayStats};
use pedreg_replay::{Batch, ReplayError, ReplayStore, Returns};

use crate::{BatchSource, LearnerError};

/// Samples from a [`ReplayStore`] in this process, with the returns the learner trains on.
pub struct EmbeddedReplay {
    store: Arc<ReplayStore>,
    returns: Returns,
}

impl EmbeddedReplay {
    pub fn new(store: Arc<ReplayStore>, returns: Returns) -> Self {
        Self { store, returns }
    }
}

impl BatchSource for EmbeddedReplay {
    fn sample(&self, batch_size: usize) -> Result<Option<Batch>, LearnerError> {
        // A short wait, so that the prefetch thread sees a stop request while the rate limiter
        // holds it back (the actors stop first at shutdown; none insert any more).
        match self
            .store
            .sample_returns_within(batch_size, self.returns, Duration::from_millis(250))
        {
            Ok(batch) => Ok(Some(batch)),
            // The rate limiter or a still-filling store: try again, nothing is wrong.
            Err(ReplayError::Timeout { .. }) => Ok(None),
            Err(e) => Err(e.into()),
        }
    }

    fn update_priorities(&self, keys: &[u64], priorities: &[f32]) -> Result<(), LearnerError> {
        self.store
            .update_priorities(keys, priorities)
            .map(|_| ())
            .map_err(LearnerError::from)
    }

    fn prioritized(&self) -> bool {
        self.store.config().prioritized.is_some()
    }

    fn len(&self) -> u64 {
        self.store.stats().size
    }

    fn drain_episode_reports(&self) -> Vec<EpisodeReport> {
        self.store.drain_episode_reports()
    }

    fn stats(&self) -> Option<ReplayStats> {
        Some(self.store.stats())
    }

    fn write_snapshot(&self, dir: &Path) -> Result<(), LearnerError> {
        self.store
            .write_snapshot(dir)
            .map(|_| ())
            .map_err(LearnerError::from)
    }
}
