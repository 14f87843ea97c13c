//! The paper's Q-network (SPEC §4) on `tch`: conv 8×8/4 → 16, ReLU, conv 4×4/2 → 32, ReLU,
//! flatten, linear 256, ReLU, linear 4, for any square input resolution; its weights as
//! safetensors bytes (`pedreg_proto`'s codec: PyTorch names, config in the metadata); greedy and ε-greedy selection on
//! batches of u8 CHW images.
//!
//! ```
//! use pedreg_qnet::{NetConfig, QNet};
//! let config = NetConfig::paper(200);
//! assert_eq!(config.flat_features(), 16_928);
//! let net = QNet::new(config, tch::Device::Cpu).unwrap();
//! let q = net.forward(&tch::Tensor::zeros([1, 3, 200, 200], (tch::Kind::Float, tch::Device::Cpu)));
//! assert_eq!(q.size(), [1, 4]);
//!
//! // Weights travel as safetensors; the receiver rebuilds the same network.
//! let blob = net.to_safetensors();
//! let copy = QNet::from_safetensors(&blob, tch::Device::Cpu).unwrap();
//! let image = vec![128u8; net.image_len()];
//! assert_eq!(net.q_values(&image, 1), copy.q_values(&image, 1));
//! assert_eq!(net.greedy(&image, 1).len(), 1);
//! ```

mod codec;
mod error;
mod network;
mod select;

pub use codec::{config_from_safetensors, tensors_from_safetensors, tensors_to_safetensors};
pub use error::QNetError;
pub use network::{QNet, u8_bytes_to_input, u8_images_to_input};
/// The network's shape and its plain weights live in `pedreg_proto`, which has no DL backend.
pub use pedreg_proto::{ConfigError, NETWORK_METADATA_KEY, NetConfig, TENSOR_NAMES, Weights};
pub use select::{argmax, epsilon_greedy_row, tensor_to_vec};

/// CUDA when libtorch sees a GPU, the CPU otherwise.
pub fn default_device() -> tch::Device {
    tch::Device::cuda_if_available()
}
