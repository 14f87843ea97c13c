//! Weights from the learner over gRPC: `GetWeights` for the newest main weights, then
//! `SubscribeWeights` for every newer version. When the learner cannot be reached the feed says
//! so, keeps what it last received (the planner keeps planning on it), and reconnects with
//! exponential backoff; when the learner is back the feed catches up with its newest version.

use pedreg_proto::client;
use pedreg_proto::v1::learner_client::LearnerClient;
use pedreg_proto::v1::{NetworkConfig, WeightsKind};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;
use tokio_stream::StreamExt;
use tonic::transport::{Channel, Endpoint};

/// Where and how to fetch weights.
#[derive(Debug, Clone)]
pub struct FeedConfig {
    /// `host:port` or a full `http://host:port` URL.
    pub addr: String,
    /// The robot (read-only) or actor token; `None` for a learner with authorisation off.
    pub token: Option<String>,
    /// PEM CA certificate of a TLS learner; a bare `host:port` then means https.
    pub tls_ca: Option<Vec<u8>>,
    pub kind: WeightsKind,
    pub connect_timeout: Duration,
    /// First wait after a failure; doubled after each further failure up to `backoff_max`.
    pub backoff_min: Duration,
    pub backoff_max: Duration,
}

impl FeedConfig {
    pub fn new(addr: impl Into<String>, token: Option<String>) -> Self {
        Self {
            addr: addr.into(),
            token,
            tls_ca: None,
            kind: WeightsKind::WeightsMain,
            connect_timeout: Duration::from_secs(5),
            backoff_min: Duration::from_millis(500),
            backoff_max: Duration::from_secs(30),
        }
    }

    /// The same, for a TLS learner whose certificate `ca_pem` signed (none: plain text).
    pub fn with_tls_ca(mut self, ca_pem: Option<Vec<u8>>) -> Self {
        self.tls_ca = ca_pem;
        self
    }

    /// The endpoint to the learner (pedreg's client settings, TLS when configured).
    pub(crate) fn endpoint(&self) -> Result<Endpoint, String> {
        pedreg_proto::client::endpoint(&self.addr, self.tls_ca.as_deref(), self.connect_timeout)
            .map_err(|e| format!("address {:?} is not usable: {}", self.addr, error_chain(&e)))
    }
}

/// A complete weights blob as received.
#[derive(Debug, Clone, PartialEq)]
pub struct Received {
    pub version: u64,
    /// The config announced with the blob (`WeightsInfo.network`).
    pub network: Option<NetworkConfig>,
    pub blob: Arc<Vec<u8>>,
}

/// What the feed is doing.
#[derive(Debug, Clone, PartialEq)]
pub enum FeedStatus {
    /// Connecting for the first time or again.
    Connecting { last_version: Option<u64> },
    /// Subscribed; `version` is the newest received (None: the learner has no weights yet).
    Live { version: Option<u64> },
    /// The learner could not be reached or the stream broke; the last weights stay in use.
    Unreachable {
        last_version: Option<u64>,
        error: String,
        retry_in: Duration,
    },
}

/// The background task and what it publishes.
#[derive(Debug)]
pub struct WeightsFeed {
    weights: watch::Receiver<Option<Received>>,
    status: watch::Receiver<FeedStatus>,
    task: tokio::task::JoinHandle<()>,
}

impl WeightsFeed {
    /// Starts the feed on the current tokio runtime.
    pub fn spawn(config: FeedConfig) -> Self {
        let (weights_tx, weights) = watch::channel(None);
        let (status_tx, status) = watch::channel(FeedStatus::Connecting { last_version: None });
        let task = tokio::spawn(run(config, weights_tx, status_tx));
        Self {
            weights,
            status,
            task,
        }
    }

    /// The newest weights received so far.
    pub fn latest(&self) -> Option<Received> {
        self.weights.borrow().clone()
    }

    pub fn status(&self) -> FeedStatus {
        self.status.borrow().clone()
    }

    /// A receiver that sees every new blob.
    pub fn weights(&self) -> watch::Receiver<Option<Received>> {
        self.weights.clone()
    }

    /// A receiver that sees every status change.
    pub fn statuses(&self) -> watch::Receiver<FeedStatus> {
        self.status.clone()
    }

    /// Waits until weights of at least `version` have arrived.
    pub async fn wait_for_version(&mut self, version: u64) -> Received {
        loop {
            if let Some(r) = self.weights.borrow_and_update().clone()
                && r.version >= version
            {
                return r;
            }
            if self.weights.changed().await.is_err() {
                std::future::pending::<()>().await;
            }
        }
    }
}

impl Drop for WeightsFeed {
    fn drop(&mut self) {
        self.task.abort();
    }
}

async fn run(
    config: FeedConfig,
    weights: watch::Sender<Option<Received>>,
    status: watch::Sender<FeedStatus>,
) {
    let mut backoff = pedreg_proto::client::Backoff::new(config.backoff_min, config.backoff_max);
    loop {
        let last = weights.borrow().as_ref().map(|r| r.version);
        status.send_replace(FeedStatus::Connecting { last_version: last });
        let mut reached = false;
        let error = match session(&config, &weights, &status, &mut reached).await {
            Ok(()) => "the learner ended the weights subscription".to_owned(),
            Err(e) => e,
        };
        if reached {
            backoff.succeeded();
        }
        let retry_in = backoff.failed();
        let last = weights.borrow().as_ref().map(|r| r.version);
        match last {
            Some(v) => tracing::warn!(
                addr = %config.addr, %error, retry_in_ms = retry_in.as_millis() as u64, last_version = v,
                "learner unreachable; planning on the last good weights"
            ),
            None => tracing::warn!(
                addr = %config.addr, %error, retry_in_ms = retry_in.as_millis() as u64,
                "learner unreachable and no weights received yet"
            ),
        }
        status.send_replace(FeedStatus::Unreachable {
            last_version: last,
            error,
            retry_in,
        });
        tokio::time::sleep(retry_in).await;
    }
}

/// One connection: get the newest weights, then follow the subscription until it breaks.
/// `reached` is set once the learner answered (so the backoff starts again from its minimum).
async fn session(
    config: &FeedConfig,
    weights: &watch::Sender<Option<Received>>,
    status: &watch::Sender<FeedStatus>,
    reached: &mut bool,
) -> Result<(), String> {
    let mut client = connect(config).await?;
    let token = config.token.as_deref();
    let current = |w: &watch::Sender<Option<Received>>| w.borrow().as_ref().map(|r| r.version);
    match client::fetch_weights(&mut client, config.kind, 0, token).await {
        Ok(blob) => {
            *reached = true;
            publish(weights, blob);
        }
        // The learner is up but has published nothing yet: subscribe and wait.
        Err(s) if s.code() == tonic::Code::NotFound => *reached = true,
        Err(s) => return Err(describe(&s)),
    }
    status.send_replace(FeedStatus::Live {
        version: current(weights),
    });
    let mut blobs = client::subscribe_weights(
        client,
        config.kind,
        current(weights).unwrap_or(0),
        config.token.clone(),
    );
    while let Some(blob) = blobs.next().await {
        publish(weights, blob.map_err(|s| describe(&s))?);
        status.send_replace(FeedStatus::Live {
            version: current(weights),
        });
    }
    Ok(())
}

async fn connect(config: &FeedConfig) -> Result<LearnerClient<Channel>, String> {
    let channel = config
        .endpoint()?
        .connect()
        .await
        .map_err(|e| format!("cannot connect: {}", error_chain(&e)))?;
    Ok(client::learner_client(channel))
}

/// Publishes a blob if it is newer than what the feed holds.
fn publish(
    weights: &watch::Sender<Option<Received>>,
    (info, blob): (pedreg_proto::v1::WeightsInfo, Vec<u8>),
) {
    let newer = weights
        .borrow()
        .as_ref()
        .is_none_or(|r| info.version > r.version);
    if newer {
        tracing::info!(
            version = info.version,
            bytes = blob.len(),
            "weights received"
        );
        weights.send_replace(Some(Received {
            version: info.version,
            network: info.network,
            blob: Arc::new(blob),
        }));
    }
}

/// A status in one line: its code and message (with a hint when the token was refused), and the
/// transport error under it (e.g. "connection refused"), which tonic keeps as the source.
pub(crate) fn describe(status: &tonic::Status) -> String {
    let text = match status.code() {
        tonic::Code::Unauthenticated | tonic::Code::PermissionDenied => {
            format!("{} ({}); check --token", status.message(), status.code())
        }
        code => format!("{code}: {}", status.message()),
    };
    match std::error::Error::source(status) {
        Some(source) => format!("{text} ({})", error_chain(source)),
        None => text,
    }
}

/// An error and its sources in one line, joined by `: `.
pub(crate) fn error_chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        text.push_str(": ");
        text.push_str(&s.to_string());
        source = s.source();
    }
    text
}
