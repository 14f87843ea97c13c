//! The one error type of the actor library.

use pedreg_qnet::QNetError;
use pedreg_replay::ReplayError;
use pedreg_sim::SimError;

/// What stops a worker. Transient trouble (an unreachable learner or replay) is retried inside
/// the worker and never surfaces here.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// The worker's tokio runtime could not start.
    #[error("cannot start the actor's I/O runtime")]
    Runtime(#[source] std::io::Error),
    /// The simulator refused its config or a scenario.
    #[error("{what}")]
    Sim {
        /// What the worker was doing.
        what: &'static str,
        #[source]
        source: SimError,
    },
    /// Connecting to the learner failed.
    #[error("cannot connect to the learner")]
    Connect(#[from] tonic::transport::Error),
    /// The learner refused a weights request or its stream broke.
    #[error("the learner answered with an error")]
    Learner(#[from] tonic::Status),
    /// A weights blob that does not load into a network.
    #[error("the learner's weights do not load")]
    Weights(#[from] QNetError),
    /// The replay could not be reached or refused an item.
    #[error("replay")]
    Replay(#[from] ReplayError),
    /// Asked to stop before the replay could be reached.
    #[error("stopped before the replay was reachable")]
    Stopped,
}

impl ActorError {
    pub(crate) fn sim(what: &'static str) -> impl FnOnce(SimError) -> Self {
        move |source| Self::Sim { what, source }
    }
}
