use crate::{ConfigError, NetConfig};

/// Everything that can go wrong building, feeding or loading a [`crate::QNet`].
#[derive(Debug, thiserror::Error)]
pub enum QNetError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A weights blob that cannot be read or does not fit the network.
    #[error(transparent)]
    Net(#[from] pedreg_proto::NetError),
    #[error(
        "{got} image bytes for a batch of {batch}; the network needs {expected} (batch × C × H × W u8)"
    )]
    ImageBytes {
        got: usize,
        batch: usize,
        expected: usize,
    },
    #[error("networks differ in shape ({ours:?} vs {theirs:?}); weights cannot be copied")]
    ShapeMismatch { ours: NetConfig, theirs: NetConfig },
    #[error("weights lack tensor `{0}`")]
    MissingTensor(String),
    #[error("weights hold tensor `{0}`, which the network does not have")]
    UnexpectedTensor(String),
    #[error("tensor `{name}` has shape {got:?} but the network needs {expected:?}")]
    TensorShape {
        name: String,
        expected: Vec<i64>,
        got: Vec<i64>,
    },
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
}
