//! Weights as in-memory safetensors: the PyTorch layout names (`conv1.weight`, …, `fc2.bias`),
//! f32 little-endian, with the network config in the metadata so a receiver can rebuild the
//! network before loading. The blob is deterministic: the same weights give the same bytes.

use std::collections::HashMap;

use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use tch::{Device, Kind, Tensor};

use crate::{NetConfig, QNet, QNetError};

pub use pedreg_proto::{NETWORK_METADATA_KEY, TENSOR_NAMES};

/// Serialises named f32 tensors (any device) to safetensors bytes with optional metadata.
pub fn tensors_to_safetensors(
    tensors: &[(String, Tensor)],
    metadata: Option<HashMap<String, String>>,
) -> Result<Vec<u8>, QNetError> {
    let mut raw = Vec::with_capacity(tensors.len());
    for (name, tensor) in tensors {
        let tensor = tensor
            .to_device(Device::Cpu)
            .to_kind(Kind::Float)
            .contiguous();
        let numel = tensor.numel();
        let mut bytes = vec![0u8; numel * 4];
        tensor.copy_data_u8(&mut bytes, numel);
        let shape: Vec<usize> = tensor.size().iter().map(|&d| d as usize).collect();
        raw.push((name.clone(), shape, bytes));
    }
    let views = raw
        .iter()
        .map(|(name, shape, bytes)| {
            TensorView::new(Dtype::F32, shape.clone(), bytes).map(|view| (name.as_str(), view))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(safetensors::serialize(views, metadata)?)
}

/// Reads every tensor of a safetensors blob (f32 only) onto `device`.
pub fn tensors_from_safetensors(
    bytes: &[u8],
    device: Device,
) -> Result<Vec<(String, Tensor)>, QNetError> {
    let file = SafeTensors::deserialize(bytes)?;
    let mut out = Vec::new();
    for (name, view) in file.iter() {
        if view.dtype() != Dtype::F32 {
            return Err(QNetError::Dtype {
                name: name.to_owned(),
                dtype: format!("{:?}", view.dtype()),
            });
        }
        let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
        let tensor = Tensor::from_data_size(view.data(), &shape, Kind::Float).to_device(device);
        out.push((name.to_owned(), tensor));
    }
    Ok(out)
}

/// The network config stored in a blob's metadata.
pub fn config_from_safetensors(bytes: &[u8]) -> Result<NetConfig, QNetError> {
    let (_, metadata) = SafeTensors::read_metadata(bytes)?;
    let json = metadata
        .metadata()
        .as_ref()
        .and_then(|m| m.get(NETWORK_METADATA_KEY))
        .ok_or(QNetError::NoConfig)?;
    serde_json::from_str(json).map_err(|e| QNetError::BadConfig(e.to_string()))
}

impl QNet {
    /// The weights as safetensors bytes, the network config in the metadata.
    pub fn to_safetensors(&self) -> Vec<u8> {
        self.try_to_safetensors()
            .expect("serialising f32 tensors of known shapes cannot fail")
    }

    fn try_to_safetensors(&self) -> Result<Vec<u8>, QNetError> {
        let vars = self.vars().variables();
        let named: Vec<(String, Tensor)> = TENSOR_NAMES
            .iter()
            .map(|&name| (name.to_owned(), vars[name].shallow_clone()))
            .collect();
        let json = serde_json::to_string(self.config())
            .map_err(|e| QNetError::BadConfig(e.to_string()))?;
        let metadata = HashMap::from([(NETWORK_METADATA_KEY.to_owned(), json)]);
        tensors_to_safetensors(&named, Some(metadata))
    }

    /// Rebuilds a network from [`QNet::to_safetensors`] bytes (config from the metadata).
    pub fn from_safetensors(bytes: &[u8], device: Device) -> Result<QNet, QNetError> {
        let config = config_from_safetensors(bytes)?;
        let mut net = QNet::new(config, device)?;
        net.load_safetensors(bytes)?;
        Ok(net)
    }

    /// Loads weights of the same shape into this network; every tensor must be present with
    /// its exact shape, and no other tensor may be.
    pub fn load_safetensors(&mut self, bytes: &[u8]) -> Result<(), QNetError> {
        let loaded = tensors_from_safetensors(bytes, self.device())?;
        let loaded: HashMap<String, Tensor> = loaded.into_iter().collect();
        self.load_named(&loaded)
    }

    /// Copies named tensors into the variables (names as in [`TENSOR_NAMES`]).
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
        let names: Vec<String> = SafeTensors::deserialize(&blob)
            .unwrap()
            .names()
            .iter()
            .map(|s| s.to_string())
            .collect();
        for name in TENSOR_NAMES {
            assert!(names.contains(&name.to_owned()), "{name}");
        }
    }

    #[test]
    fn wrong_blobs_are_refused_with_a_reason() {
        assert!(QNet::from_safetensors(b"not safetensors", Device::Cpu).is_err());
        let small = QNet::new(NetConfig::paper(36), Device::Cpu).unwrap();
        let mut big = QNet::new(NetConfig::paper(44), Device::Cpu).unwrap();
        let err = big.load_safetensors(&small.to_safetensors()).unwrap_err();
        assert!(
            matches!(err, QNetError::TensorShape { ref name, .. } if name == "fc1.weight"),
            "{err}"
        );
        let no_meta = tensors_to_safetensors(&small.named_tensors(), None).unwrap();
        assert!(matches!(
            QNet::from_safetensors(&no_meta, Device::Cpu),
            Err(QNetError::NoConfig)
        ));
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
