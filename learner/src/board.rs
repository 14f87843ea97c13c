//! The published weights and the live metrics, shared by the training thread (writer) and the
//! gRPC service (readers). Publishing is a `watch` replace: readers never block the trainer.

use std::sync::{Arc, Mutex};

use pedreg_proto::chunk_weights;
use pedreg_proto::v1::{NetworkConfig, WeightsChunk, WeightsInfo, WeightsKind};
use pedreg_qnet::NetConfig;
use tokio::sync::watch;

/// One published weights blob, pre-chunked for the wire.
#[derive(Debug)]
pub struct Published {
    pub info: WeightsInfo,
    pub blob: Vec<u8>,
    pub chunks: Vec<WeightsChunk>,
}

/// Live figures of the learner (what Status, Prometheus and the JSON lines report).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct LiveMetrics {
    pub updates: u64,
    pub main_version: u64,
    pub target_version: u64,
    pub last_loss: f64,
    pub mean_q: f64,
    pub learning_rate: f64,
    /// Share of the last batch whose action the pilot chose.
    pub demonstration_share: f64,
    pub updates_per_second: f64,
    /// Share of the loop's time spent waiting for a batch, once data flows.
    pub data_wait_fraction: f64,
    pub data_wait_seconds: f64,
    pub policy_lag_mean: f64,
    pub episodes: u64,
    pub recent_accumulated_outflow: f64,
    /// The latest evaluation: (case, start, % of the oracle's gain).
    pub evaluation: Vec<(u32, String, f64)>,
}

/// What the trainer publishes and the service reads.
pub struct Board {
    network: NetConfig,
    main: watch::Sender<Option<Arc<Published>>>,
    target: watch::Sender<Option<Arc<Published>>>,
    metrics: Mutex<LiveMetrics>,
}

impl Board {
    pub fn new(network: NetConfig) -> Arc<Self> {
        Arc::new(Self {
            network,
            main: watch::channel(None).0,
            target: watch::channel(None).0,
            metrics: Mutex::new(LiveMetrics::default()),
        })
    }

    pub fn network(&self) -> NetConfig {
        self.network
    }

    fn channel(&self, kind: WeightsKind) -> &watch::Sender<Option<Arc<Published>>> {
        match kind {
            WeightsKind::WeightsMain => &self.main,
            WeightsKind::WeightsTarget => &self.target,
        }
    }

    /// Publishes a blob as `version` of `kind`; a version not newer than the current one is
    /// ignored, so subscribers only ever see increasing versions.
    pub fn publish(&self, kind: WeightsKind, version: u64, updates: u64, blob: Vec<u8>) {
        let channel = self.channel(kind);
        if channel
            .borrow()
            .as_ref()
            .is_some_and(|p| p.info.version >= version)
        {
            return;
        }
        let info = WeightsInfo {
            kind: kind as i32,
            version,
            network: Some(NetworkConfig::from(self.network)),
            total_bytes: 0,
            crc32: 0,
            updates,
            published_unix_ms: unix_ms(),
        };
        let chunks = chunk_weights(info, &blob);
        let info = chunks[0].info.expect("first chunk has the info");
        channel.send_replace(Some(Arc::new(Published { info, blob, chunks })));
    }

    pub fn current(&self, kind: WeightsKind) -> Option<Arc<Published>> {
        self.channel(kind).borrow().clone()
    }

    pub fn subscribe(&self, kind: WeightsKind) -> watch::Receiver<Option<Arc<Published>>> {
        self.channel(kind).subscribe()
    }

    pub fn metrics(&self) -> LiveMetrics {
        self.metrics.lock().expect("metrics lock").clone()
    }

    pub fn update_metrics(&self, f: impl FnOnce(&mut LiveMetrics)) {
        f(&mut self.metrics.lock().expect("metrics lock"));
    }
}

/// Milliseconds since the Unix epoch (0 if the clock is before it).
fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}
