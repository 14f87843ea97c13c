//! The seam between the planner and the network that computes Q-values: the pure-Rust
//! [`PureNet`] everywhere, libtorch's `TchNet` with the `tch` feature.

use crate::DeployError;
use crate::pure::PureNet;
use crate::weights::read_weights;
use pedreg_proto::NetConfig;
use pedreg_proto::v1::NetworkConfig;
use std::sync::Arc;

/// Something that turns one CHW u8 image into one Q-value per action.
pub trait QFunction: Send {
    fn config(&self) -> &NetConfig;
    /// Q-values in `Action` order; an image of the wrong size is an error.
    fn q_values(&mut self, image: &[u8]) -> Result<Vec<f32>, DeployError>;
}

impl QFunction for PureNet {
    fn config(&self) -> &NetConfig {
        PureNet::config(self)
    }
    fn q_values(&mut self, image: &[u8]) -> Result<Vec<f32>, DeployError> {
        PureNet::q_values(self, image)
    }
}

/// Which implementation runs the network (`--backend`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BackendKind {
    /// Pure Rust (im2col + sgemm); needs no libtorch.
    Pure,
    /// libtorch through `pedreg-qnet`; only in builds with the `tch` feature.
    Tch,
}

impl BackendKind {
    /// The backends this build has.
    pub fn available() -> &'static [BackendKind] {
        if cfg!(feature = "tch") {
            &[BackendKind::Pure, BackendKind::Tch]
        } else {
            &[BackendKind::Pure]
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            BackendKind::Pure => "pure",
            BackendKind::Tch => "tch",
        }
    }
}

impl std::fmt::Display for BackendKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Builds a network of `kind` from a safetensors blob; `announced` is the config that came with
/// it (the blob's metadata wins when both agree, and they must agree when both are present).
pub fn load_network(
    kind: BackendKind,
    blob: &[u8],
    announced: Option<&NetworkConfig>,
) -> Result<Box<dyn QFunction>, DeployError> {
    match kind {
        BackendKind::Pure => {
            let weights = read_weights(blob, announced)?;
            Ok(Box::new(PureNet::new(Arc::new(weights))))
        }
        #[cfg(feature = "tch")]
        BackendKind::Tch => Ok(Box::new(crate::tch_backend::TchNet::from_safetensors(
            blob, announced,
        )?)),
        #[cfg(not(feature = "tch"))]
        BackendKind::Tch => Err(DeployError::Config(
            "this build has no tch backend (built without the `tch` feature); use --backend pure"
                .into(),
        )),
    }
}

/// Index of the largest Q-value; the first on ties, and NaN never wins (as `pedreg-qnet`).
pub fn argmax(q: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in q.iter().enumerate() {
        if v > q[best] || q[best].is_nan() {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn argmax_takes_the_first_maximum_and_skips_nan() {
        assert_eq!(argmax(&[1.0, 3.0, 3.0, 2.0]), 1);
        assert_eq!(argmax(&[f32::NAN, 0.5, 0.7, 0.1]), 2);
    }
}
