//! The double-DQN learner (paper Algorithm 1) and `learner serve`.
//!
//! The update loop samples through [`BatchSource`] (the embedded replay store, an external
//! `replay serve` as [`RemoteReplay`], or [`MemorySource`]) behind a [`Prefetcher`] thread, and
//! updates a [`DoubleDqn`].
//!
//! ```
//! use std::sync::Arc;
//! use pedreg_learner::{DoubleDqn, MemorySource, PrefetchConfig, Prefetcher, TrainConfig};
//! use pedreg_qnet::{NetConfig, QNet};
//! let train = TrainConfig { batch_size: 4, ..TrainConfig::default() };
//! let net = QNet::new(NetConfig::paper(36), tch::Device::Cpu).unwrap();
//! let mut dqn = DoubleDqn::new(net, &train).unwrap();
//! let source = Arc::new(MemorySource::random(16, 3, 36, 0));
//! let prefetch = PrefetchConfig { batch_size: 4, depth: 2, min_len: 4, device: tch::Device::Cpu };
//! let prefetch = Prefetcher::start(source, prefetch);
//! let batch = prefetch.next(std::time::Duration::from_secs(10)).unwrap().unwrap();
//! let stats = dqn.update(&batch).unwrap();
//! assert_eq!(stats.updates, 1);
//! assert!(stats.loss.is_finite());
//! ```

mod adam;
mod average;
mod board;
mod checkpoint;
mod config;
mod curve;
mod dqn;
mod embedded;
mod error;
mod evaluation;
mod forward;
mod metrics;
mod prefetch;
mod remote;
mod serve;
mod service;
mod source;
mod trainer;
mod watch;

pub use board::{Board, LiveMetrics, Published};
pub use checkpoint::{CheckpointState, latest_checkpoint, load_checkpoint, write_checkpoint};
pub use config::{
    DeviceChoice, LearnerConfig, Loss, OutputConfig, PRESETS, ReplaySourceConfig, ServerConfig,
    TrainConfig, ValidConfig,
};
pub use curve::{EpisodePoint, draw_training_curve, read_history};
pub use dqn::{DeviceBatch, DoubleDqn, DqnCounters, Policy, UpdateStats};
pub use embedded::EmbeddedReplay;
pub use error::LearnerError;
pub use evaluation::{EvalResult, EvaluationConfig, Evaluator};
pub use metrics::{JsonLines, prometheus_text};
pub use prefetch::{PrefetchConfig, Prefetcher};
pub use remote::{RECONNECT_MAX, RemoteReplay, RemoteReplayConfig, replay_uri};
pub use serve::{ServeOptions, ServeOutcome, checkpoint_dir, has_checkpoint, serve};
pub use service::LearnerService;
pub use source::{BatchSource, MemorySource, MemoryTransition};
pub use trainer::{LoopOptions, LoopOutcome, Progress, Trainer};
pub use watch::{Baselines, Figures, Watch};
