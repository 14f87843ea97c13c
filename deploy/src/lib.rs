//! The robot side of pedreg: the online planner of the paper's Algorithm 2, fed with weights over
//! gRPC, and the evaluation of policies against the baselines.
//!
//! Two backends compute Q-values from the same safetensors weights: [`PureNet`] (pure Rust, no
//! libtorch: what a robot builds with `--no-default-features`) and, with the `tch` feature,
//! `TchNet` (libtorch through `pedreg-qnet`). The weights codec itself is `pedreg_proto`'s
//! [`Weights`], the one the learner writes.
//!
//! The `deploy` binary only turns flags into a [`RunConfig`] (for [`run`]) or an [`EvalConfig`]
//! (for [`EvalConfig::plan`], [`EvalPlan::run`] and [`EvalConfig::write_results`]).
//!
//! ```
//! use pedreg_deploy::{NetConfig, PureNet, random_weights, read_weights};
//! use std::sync::Arc;
//! let weights = random_weights(NetConfig::paper(36), 1).unwrap();
//! let blob = weights.to_safetensors();          // what the learner sends
//! let weights = read_weights(&blob, None).unwrap();
//! let mut net = PureNet::new(Arc::new(weights));
//! let q = net.q_values(&vec![0u8; 3 * 36 * 36]).unwrap();
//! assert_eq!(q.len(), 4);
//! ```

mod backend;
pub mod compare;
mod decisions;
mod error;
mod eval;
mod evaluate;
mod feed;
mod frames;
mod hri;
mod planner;
mod plots;
mod pool;
mod pure;
mod remote;
mod report;
mod run;
pub mod seeds;
pub mod stats;
#[cfg(feature = "tch")]
mod tch_backend;
mod weights;

pub use backend::{BackendKind, QFunction, argmax, load_network};
pub use error::DeployError;
pub use eval::{
    Case, Episode, EvalPlan, Job, Policy, Start, boundary_starts, episode_seed, paper_starts,
    sim_action,
};
pub use evaluate::{Baseline, EvalConfig, HriMapSource, PolicySource, check_map_calibration};
pub use feed::{FeedConfig, FeedStatus, Received, WeightsFeed};
pub use frames::{
    CameraFrame, FRAME_CHANNELS, FrameSource, MAX_PNG_BYTES, PngDir, PngStream, decode_png,
    encode_png,
};
pub use hri::{HriPoint, MapScope, oracle_position, phase_scores, read_hri_map};
/// The network's shape and weights codec, shared with the learner (`pedreg_proto`).
pub use pedreg_proto::{MAX_INPUT_SIZE, NETWORK_METADATA_KEY, NetConfig, TENSOR_NAMES, Weights};
pub use planner::{ACTION_NAMES, Decision, Planner};
pub use pool::pool;
pub use pure::PureNet;
pub use remote::RemotePlanner;
pub use report::{
    OracleShare, ResultLine, Row, episodes_csv, oracle_shares, oracle_shares_against, pilot_route,
    read_results_csv, summarize, table_csv, table_markdown,
};
pub use run::{Brain, ImageSource, RunConfig, SimSource, run};
#[cfg(feature = "tch")]
pub use tch_backend::TchNet;
pub use weights::{random_weights, read_weights};
