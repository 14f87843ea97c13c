//! The Q-network's shape and weights, without a DL backend: the one definition of the shape
//! ([`NetConfig`]), its checks, and the one safetensors codec every side uses (the learner and
//! actors through `pedreg-qnet`, robots directly).
//!
//! A weights blob holds the eight tensors of [`TENSOR_NAMES`], f32 little-endian in PyTorch's
//! layout, with the config as JSON under [`NETWORK_METADATA_KEY`] in its metadata so that a
//! receiver can rebuild the network. The config also travels in the proto `WeightsInfo` beside
//! the blob; a reader takes either, and refuses the blob when both are present and disagree.

use std::borrow::Cow;
use std::collections::HashMap;

use safetensors::{Dtype, SafeTensors, tensor::TensorView};

use crate::v1;

/// Names of the Q-network's tensors in a weights blob, in layer order (PyTorch's `state_dict`
/// names, so `safetensors.torch.load` gives a loadable state dict).
pub const TENSOR_NAMES: [&str; 8] = [
    "conv1.weight",
    "conv1.bias",
    "conv2.weight",
    "conv2.bias",
    "fc1.weight",
    "fc1.bias",
    "fc2.weight",
    "fc2.bias",
];

/// Safetensors metadata key holding the network config as JSON.
pub const NETWORK_METADATA_KEY: &str = "pedreg_network";

/// Largest input side a weights blob may describe (the paper uses 200 px): guards memory
/// against a bogus config arriving with weights.
pub const MAX_INPUT_SIZE: u32 = 1024;

/// The network's shape: what a receiver of weights needs to rebuild it. `Default` is the
/// paper's network at 200 px, which also fills the fields a TOML `[network]` table leaves out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetConfig {
    pub input_channels: u32,
    pub input_size: u32,
    pub conv1_filters: u32,
    pub conv1_kernel: u32,
    pub conv1_stride: u32,
    pub conv2_filters: u32,
    pub conv2_kernel: u32,
    pub conv2_stride: u32,
    pub hidden: u32,
    pub actions: u32,
    /// A dueling head (Wang et al. 2016): the output layer gives `actions` advantages and one
    /// state value, combined by [`dueling_q`]. Absent from the metadata of a plain network, so
    /// its blobs are the same as before the option existed.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub dueling: bool,
}

/// Q-values from a dueling head's outputs `[A_1 .. A_n, V]`: Q_a = V + A_a − mean(A), which
/// keeps V and A identifiable (Wang et al. 2016, eq. 9).
pub fn dueling_q(head: &[f32], q: &mut [f32]) {
    let (advantages, value) = head.split_at(q.len());
    let mean = advantages.iter().sum::<f32>() / advantages.len() as f32;
    for (q, a) in q.iter_mut().zip(advantages) {
        *q = value[0] + a - mean;
    }
}

/// A network shape that cannot be built.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum ConfigError {
    #[error("network field `{field}` is 0; it must be at least 1")]
    Zero { field: &'static str },
    #[error(
        "input of {input_size} px is too small for the convolutions (kernel {kernel}, stride {stride} at layer {layer}); use at least 36 px"
    )]
    InputTooSmall {
        input_size: u32,
        layer: u8,
        kernel: u32,
        stride: u32,
    },
    #[error("input_size {input_size} px is larger than the {MAX_INPUT_SIZE} px pedreg accepts")]
    InputTooLarge { input_size: u32 },
}

/// A weights blob that cannot be read, or weights that do not fit their config.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("not a safetensors blob ({len} bytes): {source}")]
    NotSafetensors {
        len: usize,
        #[source]
        source: safetensors::SafeTensorError,
    },
    #[error(
        "the weights carry no network config in their metadata (`{NETWORK_METADATA_KEY}`) and none was passed alongside; pass the proto NetworkConfig that came with them"
    )]
    NoConfig,
    #[error("metadata `{NETWORK_METADATA_KEY}` {why}: {json:?}")]
    BadMetadata { why: String, json: String },
    #[error("the weights' metadata describes {own:?} but {announced:?} was announced with them")]
    Disagree {
        own: NetConfig,
        announced: NetConfig,
    },
    #[error("tensor `{name}` is {dtype}; only F32 weights are supported")]
    Dtype { name: String, dtype: String },
    #[error("tensor `{name}` is missing; the blob holds {present:?}")]
    MissingTensor { name: String, present: Vec<String> },
    #[error("weights hold tensor `{0}`, which the network does not have")]
    UnexpectedTensor(String),
    #[error("tensor `{name}` has shape {got:?} but the network config needs {expected:?}")]
    TensorShape {
        name: String,
        expected: Vec<usize>,
        got: Vec<usize>,
    },
    #[error("tensor `{name}` has {got} values but its shape {dims:?} needs {expected}")]
    TensorLength {
        name: String,
        dims: Vec<usize>,
        expected: usize,
        got: usize,
    },
}

/// The paper's network at the paper's 200 px.
impl Default for NetConfig {
    fn default() -> Self {
        Self::paper(200)
    }
}

impl NetConfig {
    /// The paper's network (SPEC 4) for a square input of `input_size` pixels (200 in the paper).
    pub fn paper(input_size: u32) -> Self {
        Self {
            input_channels: 3,
            input_size,
            conv1_filters: 16,
            conv1_kernel: 8,
            conv1_stride: 4,
            conv2_filters: 32,
            conv2_kernel: 4,
            conv2_stride: 2,
            hidden: 256,
            actions: 4,
            dueling: false,
        }
    }

    /// Outputs of the last layer: one per action, and the state value of a dueling head.
    pub fn outputs(&self) -> u32 {
        self.actions + u32::from(self.dueling)
    }

    /// Names and values of every field, in proto order.
    pub fn fields(&self) -> [(&'static str, u32); 10] {
        [
            ("input_channels", self.input_channels),
            ("input_size", self.input_size),
            ("conv1_filters", self.conv1_filters),
            ("conv1_kernel", self.conv1_kernel),
            ("conv1_stride", self.conv1_stride),
            ("conv2_filters", self.conv2_filters),
            ("conv2_kernel", self.conv2_kernel),
            ("conv2_stride", self.conv2_stride),
            ("hidden", self.hidden),
            ("actions", self.actions),
        ]
    }

    /// Side of the feature maps after conv 1 and conv 2 (49 and 23 at 200 px), if no field is
    /// zero and the input is large enough for both convolutions.
    pub fn map_sizes(&self) -> Result<(u32, u32), ConfigError> {
        if let Some((field, _)) = self.fields().into_iter().find(|(_, v)| *v == 0) {
            return Err(ConfigError::Zero { field });
        }
        let out = |input: u32, kernel: u32, stride: u32, layer: u8| {
            if input < kernel {
                Err(ConfigError::InputTooSmall {
                    input_size: self.input_size,
                    layer,
                    kernel,
                    stride,
                })
            } else {
                Ok((input - kernel) / stride + 1)
            }
        };
        let first = out(self.input_size, self.conv1_kernel, self.conv1_stride, 1)?;
        let second = out(first, self.conv2_kernel, self.conv2_stride, 2)?;
        Ok((first, second))
    }

    /// [`Self::map_sizes`]' checks plus the [`MAX_INPUT_SIZE`] bound: what a config that came
    /// with weights must pass before anything is allocated for it.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.map_sizes()?;
        if self.input_size > MAX_INPUT_SIZE {
            return Err(ConfigError::InputTooLarge {
                input_size: self.input_size,
            });
        }
        Ok(())
    }

    /// Length of the flattened conv 2 output (16 928 at 200 px); 0 if the shape is invalid.
    pub fn flat_features(&self) -> u32 {
        self.map_sizes()
            .map_or(0, |(_, side)| self.conv2_filters * side * side)
    }

    /// Bytes of one input image: channels × size × size.
    pub fn image_len(&self) -> usize {
        self.input_channels as usize * self.input_size as usize * self.input_size as usize
    }

    /// The dims of every tensor, in [`TENSOR_NAMES`] order (PyTorch's layout).
    pub fn tensor_dims(&self) -> [Vec<usize>; 8] {
        let u = |v: u32| v as usize;
        let (filters1, filters2) = (u(self.conv1_filters), u(self.conv2_filters));
        let (hidden, outputs) = (u(self.hidden), u(self.outputs()));
        let (k1, k2) = (u(self.conv1_kernel), u(self.conv2_kernel));
        [
            vec![filters1, u(self.input_channels), k1, k1],
            vec![filters1],
            vec![filters2, filters1, k2, k2],
            vec![filters2],
            vec![hidden, u(self.flat_features())],
            vec![hidden],
            vec![outputs, hidden],
            vec![outputs],
        ]
    }

    /// The config in a blob's metadata: `Ok(None)` without [`NETWORK_METADATA_KEY`]; an error
    /// names what is wrong with one that is there (every field must be present and known).
    pub fn from_metadata(metadata: &HashMap<String, String>) -> Result<Option<Self>, NetError> {
        let Some(json) = metadata.get(NETWORK_METADATA_KEY) else {
            return Ok(None);
        };
        let bad = |why: String| NetError::BadMetadata {
            why,
            json: json.clone(),
        };
        let value: serde_json::Value =
            serde_json::from_str(json).map_err(|e| bad(format!("is not JSON ({e})")))?;
        let object = value
            .as_object()
            .ok_or_else(|| bad("is not a JSON object".into()))?;
        let missing: Vec<&str> = Self::default()
            .fields()
            .into_iter()
            .map(|(name, _)| name)
            .filter(|name| !object.contains_key(*name))
            .collect();
        if !missing.is_empty() {
            return Err(bad(format!("lacks {}", missing.join(", "))));
        }
        serde_json::from_value(value)
            .map(Some)
            .map_err(|e| bad(e.to_string()))
    }

    /// The metadata a weights blob carries: this config as JSON under [`NETWORK_METADATA_KEY`].
    pub fn to_metadata(&self) -> HashMap<String, String> {
        let json = serde_json::to_string(self).expect("a struct of integers and a flag serialises");
        HashMap::from([(NETWORK_METADATA_KEY.to_owned(), json)])
    }
}

impl From<NetConfig> for v1::NetworkConfig {
    fn from(c: NetConfig) -> Self {
        Self {
            input_channels: c.input_channels,
            input_size: c.input_size,
            conv1_filters: c.conv1_filters,
            conv1_kernel: c.conv1_kernel,
            conv1_stride: c.conv1_stride,
            conv2_filters: c.conv2_filters,
            conv2_kernel: c.conv2_kernel,
            conv2_stride: c.conv2_stride,
            hidden: c.hidden,
            actions: c.actions,
            dueling: c.dueling,
        }
    }
}

/// Refuses a shape that cannot be built (see [`NetConfig::validate`]).
impl TryFrom<v1::NetworkConfig> for NetConfig {
    type Error = ConfigError;

    fn try_from(wire: v1::NetworkConfig) -> Result<Self, Self::Error> {
        let config = NetConfig {
            input_channels: wire.input_channels,
            input_size: wire.input_size,
            conv1_filters: wire.conv1_filters,
            conv1_kernel: wire.conv1_kernel,
            conv1_stride: wire.conv1_stride,
            conv2_filters: wire.conv2_filters,
            conv2_kernel: wire.conv2_kernel,
            conv2_stride: wire.conv2_stride,
            hidden: wire.hidden,
            actions: wire.actions,
            dueling: wire.dueling,
        };
        config.validate()?;
        Ok(config)
    }
}

/// One f32 tensor to write: its name, dims and values (row-major).
#[derive(Debug, Clone, Copy)]
pub struct TensorRef<'a> {
    pub name: &'a str,
    pub dims: &'a [usize],
    pub values: &'a [f32],
}

/// One f32 tensor read from a blob.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedTensor {
    pub name: String,
    pub dims: Vec<usize>,
    pub values: Vec<f32>,
}

/// Writes f32 tensors as a safetensors blob (deterministic: the same tensors give the same
/// bytes). Weights use [`Weights::to_safetensors`]; this is for other tensors (optimizer state).
pub fn tensors_to_safetensors(
    tensors: &[TensorRef<'_>],
    metadata: Option<HashMap<String, String>>,
) -> Result<Vec<u8>, NetError> {
    let bytes: Vec<Cow<'_, [u8]>> = tensors.iter().map(|t| le_bytes(t.values)).collect();
    let mut views = Vec::with_capacity(tensors.len());
    for (t, data) in tensors.iter().zip(&bytes) {
        let view = TensorView::new(Dtype::F32, t.dims.to_vec(), data).map_err(|_| {
            NetError::TensorLength {
                name: t.name.to_owned(),
                dims: t.dims.to_vec(),
                expected: t.dims.iter().product(),
                got: t.values.len(),
            }
        })?;
        views.push((t.name, view));
    }
    Ok(safetensors::serialize(views, metadata).expect("f32 tensors of checked shapes serialise"))
}

/// Reads every tensor of a safetensors blob (f32 only), in the blob's order.
pub fn tensors_from_safetensors(bytes: &[u8]) -> Result<Vec<NamedTensor>, NetError> {
    let blob = parse(bytes)?;
    blob.iter()
        .map(|(name, view)| {
            Ok(NamedTensor {
                name: name.to_owned(),
                dims: view.shape().to_vec(),
                values: read_f32(name, &view)?,
            })
        })
        .collect()
}

/// f32 values as little-endian bytes: borrowed on little-endian machines (a weights blob is
/// 17 MB at 200 px, published again and again), converted elsewhere.
fn le_bytes(values: &[f32]) -> Cow<'_, [u8]> {
    if cfg!(target_endian = "little") {
        // SAFETY: any f32 is four initialised bytes without padding, u8 needs no alignment, and
        // the slice borrows `values` for its whole lifetime.
        Cow::Borrowed(unsafe {
            std::slice::from_raw_parts(values.as_ptr().cast::<u8>(), std::mem::size_of_val(values))
        })
    } else {
        Cow::Owned(values.iter().flat_map(|v| v.to_le_bytes()).collect())
    }
}

fn parse(bytes: &[u8]) -> Result<SafeTensors<'_>, NetError> {
    SafeTensors::deserialize(bytes).map_err(|source| NetError::NotSafetensors {
        len: bytes.len(),
        source,
    })
}

fn read_f32(name: &str, view: &TensorView<'_>) -> Result<Vec<f32>, NetError> {
    if view.dtype() != Dtype::F32 {
        return Err(NetError::Dtype {
            name: name.to_owned(),
            dtype: format!("{:?}", view.dtype()),
        });
    }
    let data = view.data();
    let mut values = vec![0f32; data.len() / 4];
    let whole = values.len() * 4;
    if cfg!(target_endian = "little") {
        // SAFETY: `values` owns exactly `whole` initialised bytes, any bit pattern is a valid
        // f32, and u8 needs no alignment.
        unsafe { std::slice::from_raw_parts_mut(values.as_mut_ptr().cast::<u8>(), whole) }
            .copy_from_slice(&data[..whole]);
    } else {
        for (v, b) in values.iter_mut().zip(data.chunks_exact(4)) {
            *v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        }
    }
    Ok(values)
}

/// Plain f32 weights of one network: a validated config and its eight tensors, row-major in
/// PyTorch's layout, each of the length its dims need.
#[derive(Clone, PartialEq)]
pub struct Weights {
    config: NetConfig,
    /// In [`TENSOR_NAMES`] order.
    tensors: [Vec<f32>; 8],
}

impl std::fmt::Debug for Weights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Weights")
            .field("config", &self.config)
            .field("parameters", &self.parameter_count())
            .finish()
    }
}

impl Weights {
    /// Weights from tensors in [`TENSOR_NAMES`] order; refuses an invalid config and tensors
    /// whose lengths do not fit it.
    pub fn new(config: NetConfig, tensors: [Vec<f32>; 8]) -> Result<Self, NetError> {
        config.validate()?;
        for ((name, dims), values) in TENSOR_NAMES.iter().zip(config.tensor_dims()).zip(&tensors) {
            let expected: usize = dims.iter().product();
            if values.len() != expected {
                return Err(NetError::TensorLength {
                    name: (*name).to_owned(),
                    dims,
                    expected,
                    got: values.len(),
                });
            }
        }
        Ok(Self { config, tensors })
    }

    /// Parses a weights blob. `announced` is the config that came with it (the proto
    /// `WeightsInfo.network`, or the network a caller loads into); the blob's own metadata is
    /// used when present, and the two must agree. Every tensor must be there with its exact
    /// dims, and no other.
    pub fn from_safetensors(bytes: &[u8], announced: Option<&NetConfig>) -> Result<Self, NetError> {
        let blob = parse(bytes)?;
        let (_, header) =
            SafeTensors::read_metadata(bytes).map_err(|source| NetError::NotSafetensors {
                len: bytes.len(),
                source,
            })?;
        let own = match header.metadata() {
            Some(metadata) => NetConfig::from_metadata(metadata)?,
            None => None,
        };
        let config = match (own, announced) {
            (Some(own), Some(&announced)) if own != announced => {
                return Err(NetError::Disagree { own, announced });
            }
            (Some(config), _) | (None, Some(&config)) => config,
            (None, None) => return Err(NetError::NoConfig),
        };
        config.validate()?;
        if let Some(extra) = blob
            .names()
            .into_iter()
            .find(|name| !TENSOR_NAMES.contains(name))
        {
            return Err(NetError::UnexpectedTensor(extra.to_owned()));
        }
        let mut tensors: [Vec<f32>; 8] = Default::default();
        for ((slot, name), dims) in tensors
            .iter_mut()
            .zip(TENSOR_NAMES)
            .zip(config.tensor_dims())
        {
            let view = blob.tensor(name).map_err(|_| NetError::MissingTensor {
                name: name.to_owned(),
                present: blob.names().into_iter().map(str::to_owned).collect(),
            })?;
            if view.shape() != dims {
                return Err(NetError::TensorShape {
                    name: name.to_owned(),
                    expected: dims,
                    got: view.shape().to_vec(),
                });
            }
            *slot = read_f32(name, &view)?;
        }
        Ok(Self { config, tensors })
    }

    /// The safetensors blob, with the config in its metadata.
    pub fn to_safetensors(&self) -> Vec<u8> {
        let dims = self.config.tensor_dims();
        let tensors: Vec<TensorRef<'_>> = TENSOR_NAMES
            .iter()
            .zip(&dims)
            .zip(&self.tensors)
            .map(|((name, dims), values)| TensorRef { name, dims, values })
            .collect();
        tensors_to_safetensors(&tensors, Some(self.config.to_metadata()))
            .expect("lengths were checked when the weights were made")
    }

    pub fn config(&self) -> &NetConfig {
        &self.config
    }

    /// Side of the conv 1 and conv 2 feature maps (49 and 23 at 200 px).
    pub fn map_sizes(&self) -> (usize, usize) {
        let (first, second) = self
            .config
            .map_sizes()
            .expect("weights hold a validated config");
        (first as usize, second as usize)
    }

    /// One tensor by its index in [`TENSOR_NAMES`].
    pub fn tensor(&self, index: usize) -> &[f32] {
        &self.tensors[index]
    }

    /// The tensors in [`TENSOR_NAMES`] order.
    pub fn tensors(&self) -> &[Vec<f32>; 8] {
        &self.tensors
    }

    pub fn parameter_count(&self) -> usize {
        self.tensors.iter().map(Vec::len).sum()
    }

    /// The first non-finite value, as (tensor name, index, value): a planner refuses such
    /// weights, while a learner may still want to load them to see what went wrong.
    pub fn first_non_finite(&self) -> Option<(&'static str, usize, f32)> {
        TENSOR_NAMES
            .iter()
            .zip(&self.tensors)
            .find_map(|(name, values)| {
                let index = values.iter().position(|v| !v.is_finite())?;
                Some((*name, index, values[index]))
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn counting(config: NetConfig) -> Weights {
        let tensors = config.tensor_dims().map(|dims| {
            (0..dims.iter().product::<usize>())
                .map(|i| i as f32 * 1e-3)
                .collect()
        });
        Weights::new(config, tensors).unwrap()
    }

    #[test]
    fn paper_shapes_and_refusals() {
        let paper = NetConfig::paper(200);
        assert_eq!(paper.map_sizes(), Ok((49, 23)));
        assert_eq!(paper.flat_features(), 16_928);
        assert_eq!(NetConfig::paper(84).map_sizes(), Ok((20, 9)));
        assert!(matches!(
            NetConfig::paper(8).map_sizes(),
            Err(ConfigError::InputTooSmall { layer: 2, .. })
        ));
        let mut zero = NetConfig::paper(84);
        zero.hidden = 0;
        assert_eq!(zero.map_sizes(), Err(ConfigError::Zero { field: "hidden" }));
        assert_eq!(
            NetConfig::paper(2000).validate(),
            Err(ConfigError::InputTooLarge { input_size: 2000 })
        );
    }

    #[test]
    fn a_dueling_head_adds_the_value_and_centres_the_advantages() {
        let mut q = [0.0; 4];
        dueling_q(&[1.0, 2.0, 3.0, 6.0, 10.0], &mut q);
        assert_eq!(q, [8.0, 9.0, 10.0, 13.0]); // 10 + A − 3
        let mut dueling = NetConfig::paper(36);
        dueling.dueling = true;
        assert_eq!(dueling.outputs(), 5);
        assert_eq!(dueling.tensor_dims()[6], [5, 256]);
        assert_eq!(dueling.tensor_dims()[7], [5]);
        // A plain network's metadata is what it was before the flag; a dueling one says so.
        let plain = NetConfig::paper(36).to_metadata()[NETWORK_METADATA_KEY].clone();
        assert!(!plain.contains("dueling"), "{plain}");
        let blob = counting(dueling).to_safetensors();
        let back = Weights::from_safetensors(&blob, None).unwrap();
        assert_eq!(*back.config(), dueling);
        let wire = v1::NetworkConfig::from(dueling);
        assert!(wire.dueling);
        assert_eq!(NetConfig::try_from(wire).unwrap(), dueling);
        // Announcing the other head with the blob is a disagreement, not a silent reshape.
        let announced = NetConfig::paper(36);
        assert!(Weights::from_safetensors(&blob, Some(&announced)).is_err());
    }

    #[test]
    fn configs_convert_both_ways_and_bad_ones_are_refused() {
        let wire = v1::NetworkConfig::from(NetConfig::paper(84));
        assert_eq!(wire.input_size, 84);
        assert_eq!(NetConfig::try_from(wire).unwrap(), NetConfig::paper(84));
        assert!(NetConfig::try_from(v1::NetworkConfig::default()).is_err());
    }

    #[test]
    fn weights_round_trip_and_config_sources() {
        let config = NetConfig::paper(36);
        let weights = counting(config);
        let blob = weights.to_safetensors();
        assert_eq!(blob, weights.to_safetensors(), "the blob is deterministic");
        assert_eq!(Weights::from_safetensors(&blob, None).unwrap(), weights);
        assert_eq!(
            Weights::from_safetensors(&blob, Some(&config)).unwrap(),
            weights
        );
        let err = Weights::from_safetensors(&blob, Some(&NetConfig::paper(40))).unwrap_err();
        assert!(err.to_string().contains("was announced"), "{err}");
        let mut bad = config.to_metadata();
        bad.insert(NETWORK_METADATA_KEY.into(), r#"{"input_size": 36}"#.into());
        let err = NetConfig::from_metadata(&bad).unwrap_err().to_string();
        assert!(err.contains("lacks input_channels"), "{err}");
        bad.insert(
            NETWORK_METADATA_KEY.into(),
            config.to_metadata()[NETWORK_METADATA_KEY].replace("\"actions\"", "\"act\""),
        );
        assert!(NetConfig::from_metadata(&bad).is_err());
    }

    #[test]
    fn malformed_blobs_are_refused_with_a_reason() {
        let err = Weights::from_safetensors(b"garbage", None).unwrap_err();
        assert!(err.to_string().contains("not a safetensors blob"), "{err}");
        // A blob without metadata needs the announced config, and its dims must match it.
        let config = NetConfig::paper(36);
        let weights = counting(config);
        let dims = config.tensor_dims();
        let mut refs: Vec<TensorRef<'_>> = (0..8)
            .map(|i| TensorRef {
                name: TENSOR_NAMES[i],
                dims: &dims[i],
                values: weights.tensor(i),
            })
            .collect();
        let bare = tensors_to_safetensors(&refs, None).unwrap();
        assert!(matches!(
            Weights::from_safetensors(&bare, None),
            Err(NetError::NoConfig)
        ));
        assert_eq!(
            Weights::from_safetensors(&bare, Some(&config)).unwrap(),
            weights
        );
        let err = Weights::from_safetensors(&bare, Some(&NetConfig::paper(44))).unwrap_err();
        assert!(
            matches!(err, NetError::TensorShape { ref name, .. } if name == "fc1.weight"),
            "{err}"
        );
        let decoded = tensors_from_safetensors(&bare).unwrap();
        assert_eq!(decoded.len(), 8);
        assert!(
            decoded
                .iter()
                .any(|t| t.name == "fc2.bias" && t.dims == [4])
        );
        refs.pop();
        let partial = tensors_to_safetensors(&refs, Some(config.to_metadata())).unwrap();
        assert!(matches!(
            Weights::from_safetensors(&partial, None),
            Err(NetError::MissingTensor { ref name, .. }) if name == "fc2.bias"
        ));
        let extra_values = [1.0];
        refs.push(TensorRef {
            name: "extra",
            dims: &[1],
            values: &extra_values,
        });
        let extra = tensors_to_safetensors(&refs, Some(config.to_metadata())).unwrap();
        assert!(matches!(
            Weights::from_safetensors(&extra, None),
            Err(NetError::UnexpectedTensor(ref n)) if n == "extra"
        ));
    }

    #[test]
    fn non_finite_values_are_found() {
        let config = NetConfig::paper(36);
        let mut tensors = counting(config).tensors().clone();
        assert_eq!(
            Weights::new(config, tensors.clone())
                .unwrap()
                .first_non_finite(),
            None
        );
        tensors[5][3] = f32::NAN;
        let weights = Weights::new(config, tensors).unwrap();
        assert!(matches!(weights.first_non_finite(), Some(("fc1.bias", 3, v)) if v.is_nan()));
    }
}
