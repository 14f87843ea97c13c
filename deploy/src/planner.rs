//! The online planner of the paper's Algorithm 2: an image in, Q-values for the four moves, the
//! argmax out.

use crate::DeployError;
use crate::backend::{BackendKind, QFunction, argmax, load_network};
use pedreg_proto::NetConfig;
use pedreg_proto::v1::{Action, NetworkConfig};

/// Lower-case names of the moves in `Action` order, as the planner prints them.
pub const ACTION_NAMES: [&str; 4] = ["up", "down", "left", "right"];

/// One decision.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// The move, an index into `Action` (0 up, 1 down, 2 left, 3 right).
    pub action: usize,
    /// One Q-value per move, in `Action` order.
    pub q_values: Vec<f32>,
    /// Version of the weights that decided (0 for weights read from a file).
    pub weights_version: u64,
}

impl Decision {
    pub fn action_name(&self) -> &'static str {
        ACTION_NAMES.get(self.action).copied().unwrap_or("?")
    }

    /// The wire's `Action`.
    pub fn wire_action(&self) -> Action {
        Action::try_from(self.action as i32).unwrap_or(Action::Up)
    }
}

/// A network and the version of its weights.
pub struct Planner {
    kind: BackendKind,
    net: Box<dyn QFunction>,
    version: u64,
}

impl std::fmt::Debug for Planner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Planner")
            .field("backend", &self.kind)
            .field("version", &self.version)
            .field("config", self.net.config())
            .finish()
    }
}

impl Planner {
    /// Builds the network from a safetensors blob.
    pub fn from_safetensors(
        kind: BackendKind,
        blob: &[u8],
        announced: Option<&NetworkConfig>,
        version: u64,
    ) -> Result<Self, DeployError> {
        Ok(Self {
            kind,
            net: load_network(kind, blob, announced)?,
            version,
        })
    }

    /// Reads a safetensors checkpoint file.
    pub fn from_file(kind: BackendKind, path: &std::path::Path) -> Result<Self, DeployError> {
        let blob = std::fs::read(path).map_err(|e| DeployError::io(path, e))?;
        Self::from_safetensors(kind, &blob, None, 0)
    }

    /// Q-values and the argmax for one CHW u8 image.
    pub fn decide(&mut self, image: &[u8]) -> Result<Decision, DeployError> {
        let q_values = self.net.q_values(image)?;
        Ok(Decision {
            action: argmax(&q_values),
            q_values,
            weights_version: self.version,
        })
    }

    /// Swaps in newer weights. On any error the planner keeps the weights it has (the last good
    /// ones) and the error says why the new ones were refused.
    pub fn replace(
        &mut self,
        blob: &[u8],
        announced: Option<&NetworkConfig>,
        version: u64,
    ) -> Result<(), DeployError> {
        let net = load_network(self.kind, blob, announced)?;
        self.net = net;
        self.version = version;
        Ok(())
    }

    pub fn version(&self) -> u64 {
        self.version
    }

    pub fn config(&self) -> &NetConfig {
        self.net.config()
    }

    pub fn backend(&self) -> BackendKind {
        self.kind
    }
}
