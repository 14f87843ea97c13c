//! The libtorch backend: `pedreg-qnet`'s network, as the learner runs it.

use crate::DeployError;
use crate::backend::QFunction;
use crate::config::Shape;
use pedreg_proto::v1::NetworkConfig;
use pedreg_qnet::{NetConfig, QNet, config_from_safetensors};

/// `pedreg-qnet`'s `QNet` on the CPU behind [`QFunction`].
pub struct TchNet {
    net: QNet,
    shape: Shape,
}

impl TchNet {
    /// Rebuilds the network from a safetensors blob (config from its metadata, else `announced`).
    pub fn from_safetensors(
        blob: &[u8],
        announced: Option<&NetworkConfig>,
    ) -> Result<Self, DeployError> {
        let tch_err = |e: pedreg_qnet::QNetError| DeployError::Tch(e.to_string());
        let config: NetworkConfig = match (config_from_safetensors(blob), announced) {
            (Ok(own), Some(announced)) if NetworkConfig::from(own) != *announced => {
                return Err(DeployError::Config(format!(
                    "the weights' metadata describes {:?} but {announced:?} was announced with them",
                    NetworkConfig::from(own)
                )));
            }
            (Ok(own), _) => own.into(),
            (Err(_), Some(announced)) => *announced,
            (Err(e), None) => return Err(tch_err(e)),
        };
        let shape = Shape::new(config)?;
        let mut net = QNet::new(
            NetConfig::try_from(config).map_err(tch_err)?,
            tch::Device::Cpu,
        )
        .map_err(|e| DeployError::Tch(e.to_string()))?;
        net.load_safetensors(blob).map_err(tch_err)?;
        net.freeze();
        Ok(Self { net, shape })
    }

    pub fn qnet(&self) -> &QNet {
        &self.net
    }
}

impl QFunction for TchNet {
    fn shape(&self) -> &Shape {
        &self.shape
    }
    fn q_values(&mut self, image: &[u8]) -> Result<Vec<f32>, DeployError> {
        self.shape.check_image(image)?;
        self.net
            .try_q_values(image, 1)
            .map_err(|e| DeployError::Tch(e.to_string()))
    }
}
