//! The gRPC side: the `Replay` service of `proto/pedreg.proto` over a [`ReplayStore`], a server
//! runner on a caller's listener, and [`GrpcSink`], the actors' client-streaming insert.

use std::collections::VecDeque;
use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use pedreg_proto::MAX_MESSAGE_BYTES;
use pedreg_proto::auth::{Access, Tokens, with_token};
use pedreg_proto::client::Backoff;
use pedreg_proto::v1::insert_request::Item;
use pedreg_proto::v1::replay_client::ReplayClient;
use pedreg_proto::v1::replay_server::{Replay, ReplayServer};
use pedreg_proto::v1::{
    Frame, InsertRequest, InsertSession, InsertSummary, ReplayStats, SampleBatch, SampleRequest,
    SampledTransition, StatusRequest, UpdatePrioritiesRequest, UpdatePrioritiesResponse,
};
use tokio::net::TcpListener;
use tokio::sync::mpsc;
use tokio_stream::StreamExt;
use tokio_stream::wrappers::{ReceiverStream, TcpListenerStream};
use tonic::{Request, Response, Status, Streaming};

use crate::store::MAX_BATCH;
use crate::{Batch, Inserted, ReplayError, ReplayStore, Returns};

/// Items an actor's [`GrpcSink`] queues before `send` waits (backpressure).
pub const SINK_QUEUE: usize = 64;
/// Items a [`GrpcSink`] keeps until the service acknowledges them, for resending after a broken
/// stream; no more are sent while this many are out (at 200 px, about 15 MB).
pub const SINK_UNACKED: usize = 128;
/// Acknowledgements an insert stream queues toward a sender that does not read them yet.
const ACKS_AHEAD: usize = 2 * SINK_UNACKED;
/// How long [`GrpcSink::finish`] keeps trying to deliver what is left when the replay is gone.
pub const SINK_FLUSH_LIMIT: Duration = Duration::from_secs(30);
/// Batches a `Sample` stream prepares ahead of the client.
const SAMPLE_AHEAD: usize = 2;

/// The `Replay` service over a shared store.
#[derive(Debug, Clone)]
pub struct ReplayService {
    store: Arc<ReplayStore>,
    tokens: Tokens,
}

/// The tonic server for `store`, with message limits of [`MAX_MESSAGE_BYTES`].
pub fn grpc_service(store: Arc<ReplayStore>, tokens: Tokens) -> ReplayServer<ReplayService> {
    ReplayServer::new(ReplayService { store, tokens })
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// Serves the replay service (and gRPC health) on `listener` until `shutdown` completes, then
/// drains in-flight calls; over TLS with `tls` (the server's certificate and key). Every accepted
/// connection gets `TCP_NODELAY` (tonic's own setting is ignored for a caller's listener, which
/// measured 15x slower).
pub async fn serve(
    listener: TcpListener,
    store: Arc<ReplayStore>,
    tokens: Tokens,
    tls: Option<tonic::transport::Identity>,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), ReplayError> {
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<ReplayServer<ReplayService>>().await;
    let stop = tokio_util::sync::CancellationToken::new();
    let mut builder = tonic::transport::Server::builder();
    if let Some(identity) = tls {
        builder = builder
            .tls_config(tonic::transport::ServerTlsConfig::new().identity(identity))
            .map_err(|e| ReplayError::Transport(format!("TLS: {e}")))?;
    }
    let server = builder
        .add_service(health_service)
        .add_service(grpc_service(store, tokens))
        .serve_with_incoming_shutdown(nodelay_incoming(listener), stop.clone().cancelled_owned());
    tokio::pin!(server);
    let result = tokio::select! {
        r = &mut server => r,
        () = shutdown => {
            stop.cancel();
            // In-flight calls get a grace period; a client that keeps its connection (or a
            // sample stream) open does not hold the shutdown forever.
            tokio::select! {
                r = &mut server => r,
                () = tokio::time::sleep(SHUTDOWN_GRACE) => {
                    tracing::warn!(grace_s = SHUTDOWN_GRACE.as_secs(), "clients still connected after the grace period; closing");
                    Ok(())
                }
            }
        }
    };
    result.map_err(|e| ReplayError::Transport(format!("gRPC server: {e}")))
}

/// How long a graceful shutdown waits for open calls and connections.
pub const SHUTDOWN_GRACE: std::time::Duration = std::time::Duration::from_secs(3);

/// Accepted connections of `listener`, each with `TCP_NODELAY` set.
pub fn nodelay_incoming(
    listener: TcpListener,
) -> impl tokio_stream::Stream<Item = std::io::Result<tokio::net::TcpStream>> {
    TcpListenerStream::new(listener).map(|s| {
        if let Ok(s) = &s
            && let Err(e) = s.set_nodelay(true)
        {
            tracing::warn!(error = %e, "could not set TCP_NODELAY");
        }
        s
    })
}

fn frame(shape: crate::FrameShape, data: &[u8]) -> Frame {
    Frame {
        channels: shape.channels,
        height: shape.size,
        width: shape.size,
        data: data.to_vec(),
    }
}

/// A decoded batch as the wire message.
pub fn batch_to_proto(b: &Batch) -> SampleBatch {
    let fb = b.shape.bytes();
    SampleBatch {
        transitions: (0..b.len())
            .map(|i| SampledTransition {
                key: b.keys[i],
                observation: Some(frame(b.shape, &b.observations[i * fb..(i + 1) * fb])),
                action: b.actions[i],
                reward: b.rewards[i],
                next_observation: Some(frame(b.shape, &b.next_observations[i * fb..(i + 1) * fb])),
                done: b.dones[i],
                weight: b.weights[i],
                weights_version: b.weights_versions[i],
                steps: b.steps[i],
                demonstration: b.demonstrations[i],
            })
            .collect(),
    }
}

async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, ReplayError> + Send + 'static,
) -> Result<T, ReplayError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| ReplayError::Transport(format!("replay worker failed: {e}")))?
}

/// Stores one insert stream's items in order and answers each with the stream's counts so far;
/// ends at the first malformed item (its status the stream's last message) or when the sender
/// goes. The first item may name the sender's session, within which resends are dropped.
async fn store_stream(
    store: Arc<ReplayStore>,
    mut items: Streaming<InsertRequest>,
    acks: mpsc::Sender<Result<InsertSummary, Status>>,
) {
    let mut summary = InsertSummary::default();
    let mut session = None;
    let mut first = true;
    loop {
        let item = match items.message().await {
            Ok(Some(request)) => request.item,
            Ok(None) => return,
            Err(status) => {
                tracing::debug!(%status, "an insert stream broke");
                return;
            }
        };
        let opening = std::mem::replace(&mut first, false);
        let store = store.clone();
        let result = match item {
            Some(Item::Session(s)) if opening && s.id != 0 => {
                session = Some(s.id);
                continue;
            }
            Some(Item::Transition(t)) => {
                blocking(move || store.insert_in(session, t).map(|i| (i, true))).await
            }
            Some(Item::Episode(e)) => {
                blocking(move || store.report_episode_in(session, e).map(|i| (i, false))).await
            }
            Some(Item::Session(_)) => {
                let reason = "a session must be nonzero and the first item of its stream";
                store.record_rejected("session", reason);
                Err(ReplayError::invalid("session", reason))
            }
            None => {
                let reason = "empty InsertRequest: set `transition` or `episode`";
                store.record_rejected("item", reason);
                Err(ReplayError::invalid("item", reason))
            }
        };
        match result {
            Ok((Inserted::Duplicate, _)) => summary.duplicates += 1,
            Ok((Inserted::Stored, true)) => summary.transitions_accepted += 1,
            Ok((Inserted::Stored, false)) => summary.episodes_accepted += 1,
            Err(e) => {
                let status = Status::from(e);
                let status = Status::new(
                    status.code(),
                    format!(
                        "{} (after {} transitions and {} episode reports were accepted on this stream)",
                        status.message(),
                        summary.transitions_accepted,
                        summary.episodes_accepted
                    ),
                );
                let _ = acks.send(Err(status)).await;
                return;
            }
        }
        if acks.send(Ok(summary)).await.is_err() {
            return;
        }
    }
}

#[tonic::async_trait]
impl Replay for ReplayService {
    type InsertStream = ReceiverStream<Result<InsertSummary, Status>>;

    async fn insert(
        &self,
        request: Request<Streaming<InsertRequest>>,
    ) -> Result<Response<Self::InsertStream>, Status> {
        self.tokens.authorize(&request, Access::Write)?;
        let (acks, rx) = mpsc::channel(ACKS_AHEAD);
        tokio::spawn(store_stream(self.store.clone(), request.into_inner(), acks));
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    type SampleStream = ReceiverStream<Result<SampleBatch, Status>>;

    async fn sample(
        &self,
        request: Request<SampleRequest>,
    ) -> Result<Response<Self::SampleStream>, Status> {
        self.tokens.authorize(&request, Access::Write)?;
        let req = request.into_inner();
        if req.batch_size == 0 || req.batch_size as usize > MAX_BATCH {
            return Err(Status::invalid_argument(format!(
                "batch_size {} is outside 1 ..= {MAX_BATCH}",
                req.batch_size
            )));
        }
        let returns = match req.return_steps {
            0 | 1 => Returns::ONE_STEP,
            steps => {
                let returns = Returns {
                    steps,
                    gamma: req.gamma,
                };
                returns.validate().map_err(Status::from)?;
                returns
            }
        };
        let (tx, rx) = mpsc::channel(SAMPLE_AHEAD);
        let store = self.store.clone();
        tokio::spawn(async move {
            let mut sent = 0u32;
            while req.max_batches == 0 || sent < req.max_batches {
                if tx.is_closed() {
                    break;
                }
                let s = store.clone();
                let bs = req.batch_size as usize;
                match blocking(move || s.sample_returns(bs, returns).map(|b| batch_to_proto(&b)))
                    .await
                {
                    Ok(batch) => {
                        if tx.send(Ok(batch)).await.is_err() {
                            break;
                        }
                        sent += 1;
                    }
                    // The stream waits for data (the learner is told by the gap, not an error);
                    // it ends when the client goes.
                    Err(ReplayError::Timeout { .. }) => continue,
                    Err(e) => {
                        let _ = tx.send(Err(Status::from(e))).await;
                        break;
                    }
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn update_priorities(
        &self,
        request: Request<UpdatePrioritiesRequest>,
    ) -> Result<Response<UpdatePrioritiesResponse>, Status> {
        self.tokens.authorize(&request, Access::Write)?;
        let req = request.into_inner();
        let store = self.store.clone();
        let updated = blocking(move || store.update_priorities(&req.keys, &req.priorities)).await?;
        Ok(Response::new(UpdatePrioritiesResponse {
            updated: updated as u32,
        }))
    }

    async fn replay_status(
        &self,
        request: Request<StatusRequest>,
    ) -> Result<Response<ReplayStats>, Status> {
        self.tokens.authorize(&request, Access::Read)?;
        Ok(Response::new(self.store.stats()))
    }
}

/// An actor's connection to a remote replay: items go through a bounded queue into an insert
/// stream, so a slow replay slows `send` down instead of losing anything, and every item is kept
/// until the service acknowledges it. When the stream breaks (a cut link, a restarted proxy) the
/// sink reconnects and resends what is unacknowledged on a new stream of the same session, and
/// the store drops what it already holds: each item is stored once. A refusal (a malformed item,
/// a missing right) ends the sink; `send` or `finish` returns it.
#[derive(Debug)]
pub struct GrpcSink {
    items: Option<mpsc::Sender<InsertRequest>>,
    delivery: Option<tokio::task::JoinHandle<Result<InsertSummary, ReplayError>>>,
}

type Client = ReplayClient<tonic::transport::Channel>;

/// A connected `Replay` client with pedreg's message limits and `TCP_NODELAY`. `endpoint` is
/// `host:port` or a URL; with `ca_pem` (PEM CA certificate) it is TLS, as
/// [`pedreg_proto::client::connect_with_ca`] describes.
pub async fn connect_client(
    endpoint: &str,
    ca_pem: Option<&[u8]>,
) -> Result<ReplayClient<tonic::transport::Channel>, ReplayError> {
    let channel = pedreg_proto::client::endpoint(endpoint, ca_pem, Duration::from_secs(3))
        .map_err(|e| ReplayError::Transport(format!("bad endpoint {endpoint}: {e}")))?
        .connect()
        .await
        .map_err(|e| ReplayError::Transport(format!("cannot connect to {endpoint}: {e}")))?;
    Ok(ReplayClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
}

impl GrpcSink {
    /// Connects and opens the insert stream. `endpoint` and `ca_pem` as for [`connect_client`].
    pub async fn connect(
        endpoint: &str,
        token: Option<String>,
        ca_pem: Option<&[u8]>,
    ) -> Result<Self, ReplayError> {
        let client = connect_client(endpoint, ca_pem).await?;
        // Validated here, so that a bad token is the caller's error and not a retried one.
        with_token(Request::new(()), token.as_deref())?;
        let (items, queued) = mpsc::channel(SINK_QUEUE);
        let delivery = Delivery {
            endpoint: endpoint.to_string(),
            token,
            ca_pem: ca_pem.map(<[u8]>::to_vec),
            session: new_session(),
            queued,
            closed: false,
            unacked: VecDeque::new(),
            delivered: InsertSummary::default(),
            backoff: Backoff::new(Duration::from_millis(200), Duration::from_secs(5)),
        };
        Ok(Self {
            items: Some(items),
            delivery: Some(tokio::spawn(delivery.run(client))),
        })
    }

    /// Queues one item; waits while the queue is full. If the sink has ended (the service
    /// refused an item or the right to insert), returns why.
    pub async fn send(&mut self, item: InsertRequest) -> Result<(), ReplayError> {
        let Some(items) = self.items.as_ref() else {
            return Err(ReplayError::Transport("the insert stream has ended".into()));
        };
        if items.send(item).await.is_ok() {
            return Ok(());
        }
        self.items = None;
        match self.delivery.take() {
            Some(delivery) => Err(ended(delivery.await).err().unwrap_or_else(|| {
                ReplayError::Transport("the service closed the insert stream".into())
            })),
            None => Err(ReplayError::Transport("the insert stream has ended".into())),
        }
    }

    /// Delivers what is queued and waits for its acknowledgement (reconnecting for up to
    /// [`SINK_FLUSH_LIMIT`] if the replay is unreachable), then closes the stream; returns the
    /// acknowledgements over the sink's life, each item counted once: as stored, or as a
    /// duplicate when the stream that stored it broke before its acknowledgement came back.
    pub async fn finish(mut self) -> Result<InsertSummary, ReplayError> {
        self.items = None;
        let delivery = self
            .delivery
            .take()
            .ok_or_else(|| ReplayError::Transport("the insert stream has ended".into()))?;
        ended(delivery.await)
    }
}

fn ended(
    joined: Result<Result<InsertSummary, ReplayError>, tokio::task::JoinError>,
) -> Result<InsertSummary, ReplayError> {
    joined.map_err(|e| ReplayError::Transport(format!("insert task failed: {e}")))?
}

/// A session id no other sender is likely to have: the clock and the process id through the
/// standard library's randomly keyed hasher (never 0, which means "no session").
fn new_session() -> u64 {
    use std::hash::BuildHasher;
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    std::hash::RandomState::new()
        .hash_one((nanos, std::process::id()))
        .max(1)
}

/// The task behind a [`GrpcSink`]: streams, counts acknowledgements, reconnects and resends.
struct Delivery {
    endpoint: String,
    token: Option<String>,
    ca_pem: Option<Vec<u8>>,
    session: u64,
    queued: mpsc::Receiver<InsertRequest>,
    /// The sink was finished: nothing more will be queued.
    closed: bool,
    /// Sent and not yet acknowledged, oldest first.
    unacked: VecDeque<InsertRequest>,
    /// Acknowledged over all streams.
    delivered: InsertSummary,
    backoff: Backoff,
}

impl Delivery {
    async fn run(mut self, client: Client) -> Result<InsertSummary, ReplayError> {
        let mut client = Some(client);
        loop {
            let error = match client.take() {
                Some(c) => match self.stream(c).await {
                    Ok(()) => return Ok(self.delivered),
                    Err(e) => e,
                },
                None => match connect_client(&self.endpoint, self.ca_pem.as_deref()).await {
                    Ok(c) => {
                        client = Some(c);
                        continue;
                    }
                    Err(e) => e,
                },
            };
            if !resendable(&error) {
                return Err(error);
            }
            let wait = self.backoff.failed();
            let outage = self
                .backoff
                .outage()
                .map_or(Duration::ZERO, |o| o.since.elapsed());
            // Finished: nothing more will be queued. `closed` says so once `stream` has read the
            // queue to its end; a sink finished while the replay is away never gets that far, so
            // the dropped sender is asked too (or `finish` would wait for the replay forever).
            let finished = self.closed || self.queued.is_closed();
            if finished && outage >= SINK_FLUSH_LIMIT {
                return Err(ReplayError::Transport(format!(
                    "{} items were never acknowledged: the replay at {} has been unreachable for {outage:.0?} ({error})",
                    self.unacked.len() + self.queued.len(),
                    self.endpoint
                )));
            }
            if self.backoff.outage().is_some_and(|o| o.failures == 1) {
                tracing::warn!(
                    endpoint = %self.endpoint,
                    unacknowledged = self.unacked.len(),
                    %error,
                    "insert stream broke; reconnecting to resend what was not acknowledged"
                );
            }
            tokio::time::sleep(wait).await;
        }
    }

    /// One insert stream: opens the session, resends what is unacknowledged, then forwards new
    /// items. `Ok` once the sink is finished and everything is acknowledged.
    async fn stream(&mut self, mut client: Client) -> Result<(), ReplayError> {
        // Holds the session, every unacknowledged item and the one being added.
        let (tx, rx) = mpsc::channel(SINK_UNACKED + 2);
        let session = InsertRequest {
            item: Some(Item::Session(InsertSession { id: self.session })),
        };
        let _ = tx.try_send(session);
        for item in &self.unacked {
            let _ = tx.try_send(item.clone());
        }
        let resent = self.unacked.len();
        let request = with_token(Request::new(ReceiverStream::new(rx)), self.token.as_deref())?;
        let mut acks = client.insert(request).await?.into_inner();
        if let Some(outage) = self.backoff.reconnected() {
            tracing::info!(
                endpoint = %self.endpoint,
                after_s = outage.since.elapsed().as_secs(),
                resent,
                "insert stream reopened"
            );
        }
        let mut tx = Some(tx);
        let mut last = InsertSummary::default();
        loop {
            if self.closed && self.unacked.is_empty() {
                tx = None; // half-close: the service ends the stream after its last ack
            }
            let room = tx.is_some() && !self.closed && self.unacked.len() < SINK_UNACKED;
            tokio::select! {
                item = self.queued.recv(), if room => match (item, &tx) {
                    (Some(item), Some(tx)) => {
                        // Cannot be full (sized for every unacknowledged item); a closed stream
                        // shows as the acknowledgements' error.
                        let _ = tx.try_send(item.clone());
                        self.unacked.push_back(item);
                    }
                    _ => self.closed = true,
                },
                ack = acks.message() => match ack? {
                    Some(summary) => {
                        let count = |s: &InsertSummary| {
                            s.transitions_accepted + s.episodes_accepted + s.duplicates
                        };
                        let acknowledged = (count(&summary) - count(&last)) as usize;
                        self.unacked.drain(..acknowledged.min(self.unacked.len()));
                        self.delivered.transitions_accepted +=
                            summary.transitions_accepted - last.transitions_accepted;
                        self.delivered.episodes_accepted +=
                            summary.episodes_accepted - last.episodes_accepted;
                        self.delivered.duplicates += summary.duplicates - last.duplicates;
                        last = summary;
                        self.backoff.succeeded();
                    }
                    None if self.closed && self.unacked.is_empty() => return Ok(()),
                    None => {
                        return Err(ReplayError::Transport(
                            "the service closed the insert stream".into(),
                        ));
                    }
                },
            }
        }
    }
}

/// Whether a failed stream may be retried with a resend: transport trouble and timeouts, not a
/// refusal of the items or of the caller.
fn resendable(error: &ReplayError) -> bool {
    match error {
        ReplayError::Transport(_) | ReplayError::Timeout { .. } => true,
        ReplayError::Remote { code, .. } => !matches!(
            code,
            tonic::Code::InvalidArgument
                | tonic::Code::PermissionDenied
                | tonic::Code::Unauthenticated
                | tonic::Code::Unimplemented
                | tonic::Code::FailedPrecondition
                | tonic::Code::OutOfRange
        ),
        _ => false,
    }
}
