//! Weights in and out of a [`QNet`]: the codec itself (safetensors, PyTorch names, the config in
//! the metadata) is `pedreg_proto`'s [`Weights`]; this file only moves tensors between it and
//! libtorch.

use std::collections::HashMap;

use pedreg_proto::{NamedTensor, TENSOR_NAMES, TensorRef, Weights};
use tch::{Device, Kind, Tensor};

use crate::{NetConfig, QNet, QNetError};

/// A tensor's values as f32 on the CPU, row-major.
fn values(tensor: &Tensor) -> Result<Vec<f32>, QNetError> {
    let flat = tensor
        .to_device(Device::Cpu)
        .to_kind(Kind::Float)
        .contiguous()
        .flatten(0, -1);
    Ok(Vec::<f32>::try_from(flat)?)
}

fn dims(tensor: &Tensor) -> Vec<usize> {
    tensor.size().iter().map(|&d| d as usize).collect()
}

/// Serialises named f32 tensors (any device) to safetensors bytes with optional metadata: the
/// optimizer state of a checkpoint, which is not a network.
pub fn tensors_to_safetensors(
    tensors: &[(String, Tensor)],
    metadata: Option<HashMap<String, String>>,
) -> Result<Vec<u8>, QNetError> {
    let owned = tensors
        .iter()
        .map(|(name, tensor)| Ok((name.as_str(), dims(tensor), values(tensor)?)))
        .collect::<Result<Vec<_>, QNetError>>()?;
    let refs: Vec<TensorRef<'_>> = owned
        .iter()
        .map(|(name, dims, values)| TensorRef { name, dims, values })
        .collect();
    Ok(pedreg_proto::tensors_to_safetensors(&refs, metadata)?)
}

/// Reads every tensor of a safetensors blob (f32 only) onto `device`.
pub fn tensors_from_safetensors(
    bytes: &[u8],
    device: Device,
) -> Result<Vec<(String, Tensor)>, QNetError> {
    pedreg_proto::tensors_from_safetensors(bytes)?
        .into_iter()
        .map(|NamedTensor { name, dims, values }| {
            let shape: Vec<i64> = dims.iter().map(|&d| d as i64).collect();
            let tensor = Tensor::f_from_slice(&values)?.f_view(shape.as_slice())?;
            Ok((name, tensor.to_device(device)))
        })
        .collect()
}

/// The network config stored in a blob's metadata.
pub fn config_from_safetensors(bytes: &[u8]) -> Result<NetConfig, QNetError> {
    Ok(*Weights::from_safetensors(bytes, None)?.config())
}

impl QNet {
    /// The weights as plain f32 tensors (copied to the CPU).
    pub fn to_weights(&self) -> Weights {
        let vars = self.vars().variables();
        let tensors = TENSOR_NAMES
            .map(|name| values(&vars[name]).expect("a float variable converts to f32 values"));
        Weights::new(*self.config(), tensors).expect("the variables have the config's shapes")
    }

    /// The weights as safetensors bytes, the network config in the metadata.
    pub fn to_safetensors(&self) -> Vec<u8> {
        self.to_weights().to_safetensors()
    }

    /// Builds a network holding `weights`.
    pub fn from_weights(weights: &Weights, device: Device) -> Result<QNet, QNetError> {
        let mut net = QNet::new(*weights.config(), device)?;
        net.load_weights(weights)?;
        Ok(net)
    }

    /// Rebuilds a network from [`QNet::to_safetensors`] bytes (config from the metadata).
    pub fn from_safetensors(bytes: &[u8], device: Device) -> Result<QNet, QNetError> {
        QNet::from_weights(&Weights::from_safetensors(bytes, None)?, device)
    }

    /// Loads weights of this network's shape: a blob with another config in its metadata, or
    /// without one but with tensors of other shapes, is refused.
    pub fn load_safetensors(&mut self, bytes: &[u8]) -> Result<(), QNetError> {
        let weights = Weights::from_safetensors(bytes, Some(self.config()))?;
        self.load_weights(&weights)
    }

    /// Copies `weights` (of this network's shape) into the variables.
    pub fn load_weights(&mut self, weights: &Weights) -> Result<(), QNetError> {
        if weights.config() != self.config() {
            return Err(QNetError::ShapeMismatch {
                ours: *self.config(),
                theirs: *weights.config(),
            });
        }
        let mut vars = self.vars().variables();
        for (name, values) in TENSOR_NAMES.iter().zip(weights.tensors()) {
            let var = vars.get_mut(*name).expect("the network owns every name");
            let source = Tensor::f_from_slice(values)?.f_view(var.size().as_slice())?;
            tch::no_grad(|| var.f_copy_(&source.to_device(var.device())))?;
        }
        Ok(())
    }

    /// Copies named tensors into the variables (names as in [`TENSOR_NAMES`]); every tensor
    /// must be present with its exact shape, and no other tensor may be.
    pub fn load_named(&mut self, tensors: &HashMap<String, Tensor>) -> Result<(), QNetError> {
        if let Some(extra) = tensors
            .keys()
            .find(|name| !TENSOR_NAMES.contains(&name.as_str()))
        {
            return Err(QNetError::UnexpectedTensor(extra.clone()));
        }
        let mut vars = self.vars().variables();
        for name in TENSOR_NAMES {
            let source = tensors
                .get(name)
                .ok_or_else(|| QNetError::MissingTensor(name.to_owned()))?;
            let var = vars.get_mut(name).expect("the network owns every name");
            if source.size() != var.size() {
                return Err(QNetError::TensorShape {
                    name: name.to_owned(),
                    expected: var.size(),
                    got: source.size(),
                });
            }
            tch::no_grad(|| var.f_copy_(&source.to_device(var.device())))?;
        }
        Ok(())
    }

    /// The variables by name (shallow clones sharing storage).
    pub fn named_tensors(&self) -> Vec<(String, Tensor)> {
        let vars = self.vars().variables();
        TENSOR_NAMES
            .iter()
            .map(|&name| (name.to_owned(), vars[name].shallow_clone()))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pedreg_proto::NetError;

    #[test]
    fn weights_round_trip_bit_exactly_with_their_config() {
        let net = QNet::new(NetConfig::paper(36), Device::Cpu).unwrap();
        let blob = net.to_safetensors();
        assert_eq!(blob, net.to_safetensors(), "the blob is deterministic");
        assert_eq!(
            config_from_safetensors(&blob).unwrap(),
            NetConfig::paper(36)
        );
        let back = QNet::from_safetensors(&blob, Device::Cpu).unwrap();
        assert_eq!(back.to_safetensors(), blob);
        let other = QNet::new(NetConfig::paper(36), Device::Cpu).unwrap();
        assert_ne!(other.to_safetensors(), blob, "fresh networks differ");
        let names: Vec<String> = tensors_from_safetensors(&blob, Device::Cpu)
            .unwrap()
            .into_iter()
            .map(|(name, _)| name)
            .collect();
        for name in TENSOR_NAMES {
            assert!(names.contains(&name.to_owned()), "{name}");
        }
    }

    #[test]
    fn a_committed_model_loads_and_writes_back_to_the_same_bytes() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../models/pedreg-cpu-84px.safetensors"
        );
        let file = std::fs::read(path).unwrap();
        let net = QNet::from_safetensors(&file, Device::Cpu).unwrap();
        // The paper's network at 84 px, with or without a dueling head.
        let plain = NetConfig {
            dueling: false,
            ..*net.config()
        };
        assert_eq!(plain, NetConfig::paper(84));
        assert!(net.to_safetensors() == file, "the format is unchanged");
    }

    #[test]
    fn wrong_blobs_are_refused_with_a_reason() {
        assert!(QNet::from_safetensors(b"not safetensors", Device::Cpu).is_err());
        let small = QNet::new(NetConfig::paper(36), Device::Cpu).unwrap();
        let mut big = QNet::new(NetConfig::paper(44), Device::Cpu).unwrap();
        let err = big.load_safetensors(&small.to_safetensors()).unwrap_err();
        assert!(
            matches!(err, QNetError::Net(NetError::Disagree { .. })),
            "{err}"
        );
        let no_meta = tensors_to_safetensors(&small.named_tensors(), None).unwrap();
        assert!(matches!(
            QNet::from_safetensors(&no_meta, Device::Cpu),
            Err(QNetError::Net(NetError::NoConfig))
        ));
        let err = big.load_safetensors(&no_meta).unwrap_err();
        assert!(
            matches!(err, QNetError::Net(NetError::TensorShape { ref name, .. }) if name == "fc1.weight"),
            "{err}"
        );
        let mut partial = small.named_tensors();
        partial.pop();
        let partial: HashMap<String, Tensor> = partial.into_iter().collect();
        let mut net = QNet::new(NetConfig::paper(36), Device::Cpu).unwrap();
        assert!(matches!(
            net.load_named(&partial),
            Err(QNetError::MissingTensor(ref n)) if n == "fc2.bias"
        ));
    }
}
