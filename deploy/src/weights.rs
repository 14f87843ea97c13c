//! The network's weights, read from (and written to) the safetensors layout of the wire contract:
//! `conv1.weight [F1, C, K1, K1]`, `conv1.bias`, `conv2.weight [F2, F1, K2, K2]`, `conv2.bias`,
//! `fc1.weight [H, flat]`, `fc1.bias`, `fc2.weight [A, H]`, `fc2.bias`, f32, PyTorch layout.
//!
//! The network config travels in the safetensors metadata (a JSON object under
//! [`NETWORK_METADATA_KEY`], as `pedreg-qnet` writes it) and in the proto `WeightsInfo` beside the blob; a reader takes
//! either, and refuses the blob when both are present and disagree.

use crate::DeployError;
use crate::config::{Shape, fields, set_field};
use pedreg_proto::v1::NetworkConfig;
use rand::{Rng, SeedableRng};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use std::collections::HashMap;

pub use pedreg_proto::{NETWORK_METADATA_KEY, TENSOR_NAMES};

/// Plain f32 weights of one network, row-major in PyTorch's layout.
#[derive(Clone, PartialEq)]
pub struct Weights {
    shape: Shape,
    /// In [`TENSOR_NAMES`] order.
    tensors: [Vec<f32>; 8],
}

impl std::fmt::Debug for Weights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Weights")
            .field("config", &self.shape.config)
            .field("parameters", &self.parameter_count())
            .finish()
    }
}

/// Reads the network config from safetensors metadata. `Ok(None)` when the metadata has no
/// [`NETWORK_METADATA_KEY`]; an error names what is wrong with one that is there.
pub fn config_from_metadata(
    metadata: &HashMap<String, String>,
) -> Result<Option<NetworkConfig>, DeployError> {
    let Some(json) = metadata.get(NETWORK_METADATA_KEY) else {
        return Ok(None);
    };
    let bad = |why: String| {
        DeployError::Weights(format!("metadata `{NETWORK_METADATA_KEY}` {why}: {json:?}"))
    };
    let value: serde_json::Value =
        serde_json::from_str(json).map_err(|e| bad(format!("is not JSON ({e})")))?;
    let object = value
        .as_object()
        .ok_or_else(|| bad("is not a JSON object".into()))?;
    let mut config = NetworkConfig::default();
    for (name, value) in object {
        let number = value
            .as_u64()
            .and_then(|v| u32::try_from(v).ok())
            .ok_or_else(|| bad(format!("field `{name}` is not a whole number")))?;
        if !set_field(&mut config, name, number) {
            return Err(bad(format!("has an unknown field `{name}`")));
        }
    }
    let missing: Vec<_> = fields(&config)
        .iter()
        .filter(|(name, _)| !object.contains_key(*name))
        .map(|(name, _)| *name)
        .collect();
    if !missing.is_empty() {
        return Err(bad(format!("lacks {}", missing.join(", "))));
    }
    Ok(Some(config))
}

/// The metadata this crate writes: the config as JSON under [`NETWORK_METADATA_KEY`].
pub fn metadata_for(config: &NetworkConfig) -> HashMap<String, String> {
    let object: serde_json::Map<String, serde_json::Value> = fields(config)
        .iter()
        .map(|(name, value)| (name.to_string(), (*value).into()))
        .collect();
    HashMap::from([(
        NETWORK_METADATA_KEY.to_owned(),
        serde_json::Value::Object(object).to_string(),
    )])
}

impl Weights {
    /// Parses a safetensors blob. `announced` is the config that came with it (the proto
    /// `WeightsInfo.network`); the blob's own metadata is used when present.
    pub fn from_safetensors(
        bytes: &[u8],
        announced: Option<&NetworkConfig>,
    ) -> Result<Self, DeployError> {
        let tensors = SafeTensors::deserialize(bytes).map_err(|e| {
            DeployError::Weights(format!(
                "not a safetensors blob ({} bytes): {e}",
                bytes.len()
            ))
        })?;
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| DeployError::Weights(format!("unreadable safetensors header: {e}")))?;
        let from_metadata = match header.metadata() {
            Some(metadata) => config_from_metadata(metadata)?,
            None => None,
        };
        let config = match (from_metadata, announced) {
            (Some(own), Some(announced)) if own != *announced => {
                return Err(DeployError::Config(format!(
                    "the weights' metadata describes {own:?} but {announced:?} was announced with them"
                )));
            }
            (Some(own), _) => own,
            (None, Some(announced)) => *announced,
            (None, None) => {
                return Err(DeployError::Config(
                    "the weights carry no network config in their metadata and none was passed \
                     alongside; pass the proto NetworkConfig that came with them"
                        .into(),
                ));
            }
        };
        let shape = Shape::new(config)?;
        let expected = expected_shapes(&shape);
        let mut out: [Vec<f32>; 8] = Default::default();
        for (slot, (name, dims)) in out.iter_mut().zip(TENSOR_NAMES.iter().zip(&expected)) {
            let view = tensors.tensor(name).map_err(|_| {
                DeployError::Weights(format!(
                    "tensor `{name}` is missing; the blob holds {:?}",
                    tensors.names()
                ))
            })?;
            *slot = read_f32(name, &view, dims)?;
        }
        Ok(Self {
            shape,
            tensors: out,
        })
    }

    /// Freshly initialised weights, as PyTorch initialises `Conv2d` and `Linear`
    /// (U(−1/√fan_in, 1/√fan_in) for weights and biases), reproducible from `seed`.
    pub fn random(config: NetworkConfig, seed: u64) -> Result<Self, DeployError> {
        let shape = Shape::new(config)?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let dims = expected_shapes(&shape);
        let mut tensors: [Vec<f32>; 8] = Default::default();
        for layer in 0..4 {
            let weight = &dims[2 * layer];
            let fan_in: usize = weight[1..].iter().product();
            let bound = 1.0 / (fan_in as f32).sqrt();
            for t in [2 * layer, 2 * layer + 1] {
                let n: usize = dims[t].iter().product();
                tensors[t] = (0..n).map(|_| rng.random_range(-bound..bound)).collect();
            }
        }
        Ok(Self { shape, tensors })
    }

    /// The safetensors blob, with the config in its metadata.
    pub fn to_safetensors(&self) -> Vec<u8> {
        let dims = expected_shapes(&self.shape);
        let bytes: Vec<Vec<u8>> = self
            .tensors
            .iter()
            .map(|t| t.iter().flat_map(|v| v.to_le_bytes()).collect())
            .collect();
        let views: Vec<(&str, TensorView<'_>)> = TENSOR_NAMES
            .iter()
            .zip(dims.iter().zip(&bytes))
            .map(|(name, (dims, data))| {
                let view = TensorView::new(Dtype::F32, dims.clone(), data)
                    .expect("shape and length agree by construction");
                (*name, view)
            })
            .collect();
        safetensors::serialize(views, Some(metadata_for(&self.shape.config)))
            .expect("f32 tensors of known shapes serialise")
    }

    pub fn config(&self) -> &NetworkConfig {
        &self.shape.config
    }

    pub fn shape(&self) -> &Shape {
        &self.shape
    }

    /// One tensor by its index in [`TENSOR_NAMES`].
    pub fn tensor(&self, index: usize) -> &[f32] {
        &self.tensors[index]
    }

    pub fn parameter_count(&self) -> usize {
        self.tensors.iter().map(Vec::len).sum()
    }
}

/// The dims every tensor must have for `shape`, in [`TENSOR_NAMES`] order.
fn expected_shapes(shape: &Shape) -> [Vec<usize>; 8] {
    let c = &shape.config;
    let u = |v: u32| v as usize;
    [
        vec![
            u(c.conv1_filters),
            u(c.input_channels),
            u(c.conv1_kernel),
            u(c.conv1_kernel),
        ],
        vec![u(c.conv1_filters)],
        vec![
            u(c.conv2_filters),
            u(c.conv1_filters),
            u(c.conv2_kernel),
            u(c.conv2_kernel),
        ],
        vec![u(c.conv2_filters)],
        vec![u(c.hidden), shape.flat_features()],
        vec![u(c.hidden)],
        vec![u(c.actions), u(c.hidden)],
        vec![u(c.actions)],
    ]
}

fn read_f32(name: &str, view: &TensorView<'_>, dims: &[usize]) -> Result<Vec<f32>, DeployError> {
    if view.dtype() != Dtype::F32 {
        return Err(DeployError::Weights(format!(
            "tensor `{name}` is {:?}; the planner reads F32 only",
            view.dtype()
        )));
    }
    if view.shape() != dims {
        return Err(DeployError::Weights(format!(
            "tensor `{name}` has shape {:?} but the network config needs {dims:?}",
            view.shape()
        )));
    }
    let values: Vec<f32> = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    if let Some(bad) = values.iter().position(|v| !v.is_finite()) {
        return Err(DeployError::Weights(format!(
            "tensor `{name}` holds a non-finite value ({}) at index {bad}",
            values[bad]
        )));
    }
    Ok(values)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_config_sources() {
        let config = NetworkConfig::paper(36);
        let weights = Weights::random(config, 7).unwrap();
        let blob = weights.to_safetensors();
        assert_eq!(Weights::from_safetensors(&blob, None).unwrap(), weights);
        assert_eq!(
            Weights::from_safetensors(&blob, Some(&config)).unwrap(),
            weights
        );
        let other = NetworkConfig::paper(40);
        let err = Weights::from_safetensors(&blob, Some(&other))
            .unwrap_err()
            .to_string();
        assert!(err.contains("was announced"), "{err}");
        let mut bad = metadata_for(&config);
        bad.insert(NETWORK_METADATA_KEY.into(), r#"{"input_size": 36}"#.into());
        let err = config_from_metadata(&bad).unwrap_err().to_string();
        assert!(err.contains("lacks input_channels"), "{err}");
    }

    #[test]
    fn malformed_blobs_are_refused_with_a_reason() {
        let err = Weights::from_safetensors(b"garbage", None)
            .unwrap_err()
            .to_string();
        assert!(err.contains("not a safetensors blob"), "{err}");
        // A blob without metadata needs the announced config, and its shapes must match it.
        let config = NetworkConfig::paper(36);
        let weights = Weights::random(config, 1).unwrap();
        let bytes: Vec<Vec<u8>> = (0..8)
            .map(|i| {
                weights
                    .tensor(i)
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect()
            })
            .collect();
        let dims = expected_shapes(weights.shape());
        let views: Vec<_> = (0..8)
            .map(|i| {
                (
                    TENSOR_NAMES[i],
                    TensorView::new(Dtype::F32, dims[i].clone(), &bytes[i]).unwrap(),
                )
            })
            .collect();
        let bare = safetensors::serialize(views, None).unwrap();
        let err = Weights::from_safetensors(&bare, None)
            .unwrap_err()
            .to_string();
        assert!(err.contains("no network config"), "{err}");
        assert_eq!(
            Weights::from_safetensors(&bare, Some(&config)).unwrap(),
            weights
        );
        let err = Weights::from_safetensors(&bare, Some(&NetworkConfig::paper(44)))
            .unwrap_err()
            .to_string();
        assert!(err.contains("fc1.weight") && err.contains("shape"), "{err}");
    }
}
