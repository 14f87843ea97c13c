//! The paper's Q-network (SPEC §4) on `tch`: conv 8×8/4 → 16, ReLU, conv 4×4/2 → 32, ReLU,
//! flatten, linear 256, ReLU, linear 4, for any square input resolution.
//!
//! ```
//! use pedreg_qnet::{NetConfig, QNet};
//! let config = NetConfig::paper(200);
//! assert_eq!(config.flat_features(), 16_928);
//! let net = QNet::new(config, tch::Device::Cpu).unwrap();
//! let q = net.forward(&tch::Tensor::zeros([1, 3, 200, 200], (tch::Kind::Float, tch::Device::Cpu)));
//! assert_eq!(q.size(), [1, 4]);
//! ```

mod network;

pub use network::{ConfigError, NetConfig, QNet};
