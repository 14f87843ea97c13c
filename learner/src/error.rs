//! The learner library's one error type.

use std::path::PathBuf;

use pedreg_replay::ReplayError;

/// Everything the learner library can fail with. Where a dependency failed, its typed error is
/// kept (and its message shown in this one's).
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    #[error("invalid configuration: {0}")]
    Config(String),
    /// The config file, an override or the merged configuration is not valid TOML for it.
    #[error("invalid configuration: {context}: {error}")]
    ConfigToml {
        context: &'static str,
        error: toml::de::Error,
    },
    #[error("invalid configuration: {0}")]
    ConfigSerialize(toml::ser::Error),
    #[error("invalid configuration: network: {0}")]
    Network(pedreg_qnet::ConfigError),
    #[error("invalid configuration: calibration: {0}")]
    Calibration(pedreg_sim::SimError),
    #[error("invalid configuration: {0}")]
    ReplayConfig(ReplayError),
    #[error(
        "invalid configuration: train.init_weights = {path:?} is not a pedreg weights file ({error}); give a checkpoint's main.safetensors or a model from models/"
    )]
    InitWeights {
        path: String,
        error: pedreg_qnet::QNetError,
    },
    #[error("invalid configuration: TLS: {0}")]
    Tls(tonic::transport::Error),
    #[error("invalid configuration: replay_source.external {uri}: {error}")]
    ReplayEndpoint {
        uri: String,
        error: tonic::transport::Error,
    },
    #[error("invalid configuration: replay_source.external_token: {}", .0.message())]
    ReplayToken(tonic::Status),
    #[error("bad batch: {0}")]
    Batch(String),
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("checkpoint: {}/state.json: {error}", .dir.display())]
    CheckpointState {
        dir: PathBuf,
        error: serde_json::Error,
    },
    #[error("checkpoint: joining the trainer: {0}")]
    TrainerJoin(#[from] tokio::task::JoinError),
    #[error("checkpoint: the training thread panicked")]
    TrainerPanicked,
    #[error(transparent)]
    Replay(#[from] ReplayError),
    /// The external replay refused the learner in a way retrying cannot fix; `hint` says what
    /// to change.
    #[error("replay: the external replay at {uri} refused {rpc}: {}{hint}", .status.message())]
    ReplayRefused {
        uri: String,
        rpc: &'static str,
        status: tonic::Status,
        hint: &'static str,
    },
    #[error("replay: sampling from the external replay at {uri} stopped")]
    ReplayStopped { uri: String },
    #[error(transparent)]
    QNet(#[from] pedreg_qnet::QNetError),
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("{context}: {source}")]
    Io {
        context: String,
        #[source]
        source: std::io::Error,
    },
}

impl LearnerError {
    pub fn io(context: impl Into<String>) -> impl FnOnce(std::io::Error) -> Self {
        let context = context.into();
        move |source| Self::Io { context, source }
    }
}
