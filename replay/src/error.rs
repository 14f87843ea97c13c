//! The one error type of the replay crate.

use std::time::Duration;

/// Everything that can go wrong in the replay store and its transports.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// A malformed item, refused at the boundary and never stored.
    #[error("invalid `{field}`: {reason}")]
    Invalid { field: &'static str, reason: String },
    /// A configuration value out of its valid range.
    #[error("invalid replay config `{field}`: {reason}")]
    Config { field: &'static str, reason: String },
    /// A blocked insert or sample gave up after its configured timeout.
    #[error("{what} timed out after {waited:?} waiting on the rate limiter ({detail})")]
    Timeout {
        what: &'static str,
        waited: Duration,
        detail: String,
    },
    /// A snapshot was written with a different configuration and `OnMismatch::Refuse` was chosen
    /// (or the difference cannot be adapted, such as a different frame shape).
    #[error("snapshot config differs from the requested config: {differences}")]
    ConfigMismatch { differences: String },
    /// File-system trouble while writing or loading a snapshot.
    #[error("snapshot I/O at {path}: {source}")]
    Io {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A snapshot that fails its checksum or has no completion marker.
    #[error("corrupt or incomplete snapshot: {0}")]
    Corrupt(String),
    /// No snapshot with a completion marker in the directory.
    #[error("no complete snapshot in {0}")]
    NoSnapshot(std::path::PathBuf),
    /// A sampling request that can never be satisfied (e.g. a batch larger than the store's capacity).
    #[error("bad sample request: {0}")]
    BadRequest(String),
    /// A transport (gRPC or shared memory) failed.
    #[error("transport: {0}")]
    Transport(String),
    /// The remote side refused the request with a gRPC status.
    #[error("replay service answered {code:?}: {message}")]
    Remote { code: tonic::Code, message: String },
}

impl ReplayError {
    pub(crate) fn invalid(field: &'static str, reason: impl Into<String>) -> Self {
        Self::Invalid {
            field,
            reason: reason.into(),
        }
    }

    pub(crate) fn config(field: &'static str, reason: impl Into<String>) -> Self {
        Self::Config {
            field,
            reason: reason.into(),
        }
    }

    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

impl From<ReplayError> for tonic::Status {
    fn from(e: ReplayError) -> Self {
        use tonic::Status;
        let message = e.to_string();
        match e {
            ReplayError::Invalid { .. } | ReplayError::BadRequest(_) => {
                Status::invalid_argument(message)
            }
            ReplayError::Config { .. } | ReplayError::ConfigMismatch { .. } => {
                Status::failed_precondition(message)
            }
            ReplayError::Timeout { .. } => Status::deadline_exceeded(message),
            ReplayError::Io { .. } | ReplayError::Corrupt(_) | ReplayError::NoSnapshot(_) => {
                Status::internal(message)
            }
            ReplayError::Transport(_) => Status::unavailable(message),
            ReplayError::Remote { code, message } => Status::new(code, message),
        }
    }
}

impl From<tonic::Status> for ReplayError {
    fn from(s: tonic::Status) -> Self {
        ReplayError::Remote {
            code: s.code(),
            message: s.message().to_string(),
        }
    }
}
