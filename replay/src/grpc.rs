//! The gRPC side: the `Replay` service of `proto/pedreg.proto` over a [`ReplayStore`], a server
//! runner on a caller's listener, and [`GrpcSink`], the actors' client-streaming insert.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use pedreg_proto::MAX_MESSAGE_BYTES;
use pedreg_proto::auth::{Access, Tokens, with_token};
use pedreg_proto::v1::insert_request::Item;
use pedreg_proto::v1::replay_client::ReplayClient;
use pedreg_proto::v1::replay_server::{Replay, ReplayServer};
use pedreg_proto::v1::{
    Frame, InsertRequest, InsertSummary, ReplayStats, SampleBatch, SampleRequest,
    SampledTransition, StatusRequest, UpdatePrioritiesRequest, UpdatePrioritiesResponse,
};
use tokio::net::TcpListener;
use tokio::sync::mpsc;
use tokio_stream::StreamExt;
use tokio_stream::wrappers::{ReceiverStream, TcpListenerStream};
use tonic::{Request, Response, Status, Streaming};

use crate::store::MAX_BATCH;
use crate::{Batch, ReplayError, ReplayStore, Returns};

/// Items an actor's [`GrpcSink`] may have in flight before `send` waits (backpressure).
pub const SINK_QUEUE: usize = 64;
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

#[tonic::async_trait]
impl Replay for ReplayService {
    async fn insert(
        &self,
        request: Request<Streaming<InsertRequest>>,
    ) -> Result<Response<InsertSummary>, Status> {
        self.tokens.authorize(&request, Access::Write)?;
        let mut stream = request.into_inner();
        let mut summary = InsertSummary::default();
        while let Some(req) = stream.message().await? {
            let store = self.store.clone();
            let result = blocking(move || match req.item {
                Some(Item::Transition(t)) => store.insert(t).map(|()| true),
                Some(Item::Episode(e)) => store.report_episode(e).map(|()| false),
                None => {
                    let e = ReplayError::invalid(
                        "item",
                        "empty InsertRequest: set `transition` or `episode`",
                    );
                    store.record_rejected("item", "empty InsertRequest");
                    Err(e)
                }
            })
            .await;
            match result {
                Ok(true) => summary.transitions_accepted += 1,
                Ok(false) => summary.episodes_accepted += 1,
                Err(e) => {
                    let status = Status::from(e);
                    return Err(Status::new(
                        status.code(),
                        format!(
                            "{} (after {} transitions and {} episode reports were accepted on this stream)",
                            status.message(),
                            summary.transitions_accepted,
                            summary.episodes_accepted
                        ),
                    ));
                }
            }
        }
        Ok(Response::new(summary))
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

/// An actor's connection to a remote replay: items go through a bounded channel into one
/// client-streaming `Insert`, so a slow replay slows `send` down instead of losing anything.
#[derive(Debug)]
pub struct GrpcSink {
    tx: Option<mpsc::Sender<InsertRequest>>,
    call: Option<tokio::task::JoinHandle<Result<InsertSummary, Status>>>,
}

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
        let mut client = connect_client(endpoint, ca_pem).await?;
        let (tx, rx) = mpsc::channel(SINK_QUEUE);
        let request = with_token(Request::new(ReceiverStream::new(rx)), token.as_deref())?;
        let call =
            tokio::spawn(async move { client.insert(request).await.map(|r| r.into_inner()) });
        Ok(Self {
            tx: Some(tx),
            call: Some(call),
        })
    }

    /// Queues one item; waits while the queue is full. If the service ended the stream (a
    /// malformed item, a rate-limiter timeout, a lost connection), returns its status.
    pub async fn send(&mut self, item: InsertRequest) -> Result<(), ReplayError> {
        let Some(tx) = self.tx.as_ref() else {
            return Err(ReplayError::Transport("the insert stream has ended".into()));
        };
        if tx.send(item).await.is_ok() {
            return Ok(());
        }
        self.tx = None;
        match self.call.take() {
            Some(call) => match call.await {
                Ok(Err(status)) => Err(status.into()),
                Ok(Ok(_)) => Err(ReplayError::Transport(
                    "the service closed the insert stream".into(),
                )),
                Err(e) => Err(ReplayError::Transport(format!("insert call failed: {e}"))),
            },
            None => Err(ReplayError::Transport("the insert stream has ended".into())),
        }
    }

    /// Closes the stream and returns the service's count of what it accepted.
    pub async fn finish(mut self) -> Result<InsertSummary, ReplayError> {
        self.tx = None;
        let call = self
            .call
            .take()
            .ok_or_else(|| ReplayError::Transport("the insert stream has ended".into()))?;
        match call.await {
            Ok(r) => r.map_err(ReplayError::from),
            Err(e) => Err(ReplayError::Transport(format!("insert call failed: {e}"))),
        }
    }
}
