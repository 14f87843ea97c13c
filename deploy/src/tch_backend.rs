//! The libtorch backend: `pedreg-qnet`'s network, as the learner runs it.

use crate::DeployError;
use crate::backend::QFunction;
use crate::weights::{check_image, decode_weights};
use pedreg_proto::NetConfig;
use pedreg_proto::v1::NetworkConfig;
use pedreg_qnet::QNet;

/// `pedreg-qnet`'s `QNet` on the CPU behind [`QFunction`].
pub struct TchNet {
    net: QNet,
}

impl TchNet {
    /// Rebuilds the network from a safetensors blob (config from its metadata, else `announced`;
    /// the two must agree when both are there).
    pub fn from_safetensors(
        blob: &[u8],
        announced: Option<&NetworkConfig>,
    ) -> Result<Self, DeployError> {
        let weights = decode_weights(blob, announced)?;
        let mut net = QNet::from_weights(&weights, tch::Device::Cpu)?;
        net.freeze();
        Ok(Self { net })
    }

    pub fn qnet(&self) -> &QNet {
        &self.net
    }
}

impl QFunction for TchNet {
    fn config(&self) -> &NetConfig {
        self.net.config()
    }
    fn q_values(&mut self, image: &[u8]) -> Result<Vec<f32>, DeployError> {
        check_image(self.net.config(), image)?;
        Ok(self.net.try_q_values(image, 1)?)
    }
}
