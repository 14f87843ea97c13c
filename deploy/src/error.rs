//! The one error type of the library.

use std::path::PathBuf;

/// Everything that can go wrong on the robot side. Each message names the value and what was
/// expected, so a person can act on it.
#[derive(Debug, thiserror::Error)]
pub enum DeployError {
    /// A network shape that cannot be built, or one that disagrees with its weights.
    #[error("network config: {0}")]
    Config(String),
    /// A network shape that cannot be built.
    #[error("network config: {0}")]
    NetConfig(#[from] pedreg_proto::ConfigError),
    /// A weights blob that is not the safetensors layout of the wire contract, or does not fit
    /// its config.
    #[error("weights: {0}")]
    Weights(#[from] pedreg_proto::NetError),
    /// Weights that hold a NaN or an infinity, which the planner refuses.
    #[error("weights: tensor `{tensor}` holds a non-finite value ({value}) at index {index}")]
    NonFinite {
        tensor: &'static str,
        index: usize,
        value: f32,
    },
    /// An image of the wrong size for the network.
    #[error(
        "image holds {got} bytes but the network takes {channels}x{size}x{size} (CxHxW) = {expected} bytes"
    )]
    ImageSize {
        got: usize,
        expected: usize,
        channels: u32,
        size: u32,
    },
    /// A malformed or mis-shaped PNG frame.
    #[error("frame {name}: {message}")]
    Frame { name: String, message: String },
    /// A frame directory or file that cannot be read.
    #[error("{path}: {error}")]
    Io {
        path: PathBuf,
        #[source]
        error: std::io::Error,
    },
    /// The learner refused or could not be reached.
    #[error("learner {addr}: {message}")]
    Learner { addr: String, message: String },
    /// No weights arrived from the learner in time; `feed` is what the feed was doing then.
    #[error("no weights from {addr} within {seconds} s: {feed}")]
    NoWeights {
        addr: String,
        seconds: u64,
        feed: String,
    },
    /// The libtorch backend failed.
    #[cfg(feature = "tch")]
    #[error("tch backend: {0}")]
    Tch(#[from] pedreg_qnet::QNetError),
    /// The simulator refused a scenario or failed.
    #[error("simulator: {0}")]
    Sim(#[from] pedreg_sim::SimError),
    /// A bad evaluation setting or an unreadable HRI map.
    #[error("evaluation: {0}")]
    Eval(String),
    /// The async runtime could not start.
    #[error("cannot start the async runtime: {0}")]
    Runtime(#[source] std::io::Error),
    /// Writing decisions or notices failed.
    #[error("writing output: {0}")]
    Output(#[source] std::io::Error),
    /// Writing a plot failed.
    #[error("plot {path}: {message}")]
    Plot { path: PathBuf, message: String },
}

impl DeployError {
    pub(crate) fn io(path: impl Into<PathBuf>, error: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            error,
        }
    }
}
