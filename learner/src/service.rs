//! The `Learner` gRPC service: weights get and subscribe (chunked), the planner, status.

use std::pin::Pin;
use std::sync::{Arc, Mutex};

use pedreg_proto::auth::{Access, Tokens};
use pedreg_proto::v1::learner_server::{Learner, LearnerServer};
use pedreg_proto::v1::*;
use pedreg_qnet::{NetConfig, QNet, argmax};
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

use crate::board::Board;

type ChunkStream = Pin<Box<dyn Stream<Item = Result<WeightsChunk, Status>> + Send>>;

/// Replay figures for Status, when a replay is attached.
pub type ReplayStatsFn = Arc<dyn Fn() -> Option<ReplayStats> + Send + Sync>;

/// The service state: the board the trainer publishes to, and a planner network.
pub struct LearnerService {
    board: Arc<Board>,
    tokens: Tokens,
    replay_stats: ReplayStatsFn,
    planner: Arc<Mutex<Option<(u64, QNet)>>>,
    shutdown: tokio_util::sync::CancellationToken,
}

impl LearnerService {
    /// Subscriptions end when `shutdown` is cancelled, so a graceful shutdown can drain.
    pub fn new(
        board: Arc<Board>,
        tokens: Tokens,
        replay_stats: ReplayStatsFn,
        shutdown: tokio_util::sync::CancellationToken,
    ) -> Self {
        Self {
            board,
            tokens,
            replay_stats,
            planner: Arc::new(Mutex::new(None)),
            shutdown,
        }
    }

    /// The tonic server with pedreg's message limits.
    pub fn into_server(self) -> LearnerServer<Self> {
        LearnerServer::new(self)
            .max_decoding_message_size(pedreg_proto::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(pedreg_proto::MAX_MESSAGE_BYTES)
    }
}

fn kind_of(raw: i32) -> Result<WeightsKind, Status> {
    WeightsKind::try_from(raw).map_err(|_| {
        Status::invalid_argument(format!(
            "kind = {raw} is not a WeightsKind (0 = main, 1 = target)"
        ))
    })
}

#[tonic::async_trait]
impl Learner for LearnerService {
    type GetWeightsStream = ChunkStream;
    type SubscribeWeightsStream = ChunkStream;

    async fn get_weights(
        &self,
        request: Request<GetWeightsRequest>,
    ) -> Result<Response<ChunkStream>, Status> {
        self.tokens.authorize(&request, Access::Read)?;
        let request = request.into_inner();
        let kind = kind_of(request.kind)?;
        let published = self
            .board
            .current(kind)
            .ok_or_else(|| Status::unavailable("the learner has not published weights yet"))?;
        if published.info.version < request.min_version {
            return Err(Status::not_found(format!(
                "newest {kind:?} version is {}, older than min_version {}",
                published.info.version, request.min_version
            )));
        }
        let chunks = published.chunks.clone();
        Ok(Response::new(Box::pin(tokio_stream::iter(
            chunks.into_iter().map(Ok),
        ))))
    }

    async fn subscribe_weights(
        &self,
        request: Request<SubscribeWeightsRequest>,
    ) -> Result<Response<ChunkStream>, Status> {
        self.tokens.authorize(&request, Access::Read)?;
        let request = request.into_inner();
        let kind = kind_of(request.kind)?;
        let mut updates = self.board.subscribe(kind);
        let (sender, receiver) = tokio::sync::mpsc::channel(8);
        let shutdown = self.shutdown.clone();
        tokio::spawn(async move {
            let mut last = request.after_version;
            let mut include_equal = request.after_version == 0;
            loop {
                let current = updates.borrow_and_update().clone();
                if let Some(p) = current
                    && (p.info.version > last || include_equal)
                {
                    include_equal = false;
                    last = p.info.version;
                    for chunk in &p.chunks {
                        if sender.send(Ok(chunk.clone())).await.is_err() {
                            return;
                        }
                    }
                }
                tokio::select! {
                    changed = updates.changed() => if changed.is_err() { return },
                    () = sender.closed() => return,
                    () = shutdown.cancelled() => return,
                }
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(receiver),
        )))
    }

    async fn plan(&self, request: Request<PlanRequest>) -> Result<Response<PlanResponse>, Status> {
        self.tokens.authorize(&request, Access::Read)?;
        let network = self.board.network();
        let image = request
            .into_inner()
            .image
            .ok_or_else(|| Status::invalid_argument("image is required"))?;
        image
            .check_shape(network.input_channels, network.input_size)
            .map_err(|e| Status::invalid_argument(format!("image: {e}")))?;
        let published = self
            .board
            .current(WeightsKind::WeightsMain)
            .ok_or_else(|| Status::unavailable("the learner has not published weights yet"))?;
        let planner = self.planner.clone();
        let (q, version) = tokio::task::spawn_blocking(move || {
            plan_blocking(&planner, &published, network, &image.data)
        })
        .await
        .map_err(|e| Status::internal(format!("planner task: {e}")))??;
        Ok(Response::new(PlanResponse {
            action: argmax(&q) as i32,
            q_values: q,
            weights_version: version,
        }))
    }

    async fn status(
        &self,
        request: Request<StatusRequest>,
    ) -> Result<Response<LearnerStatus>, Status> {
        self.tokens.authorize(&request, Access::Read)?;
        let m = self.board.metrics();
        Ok(Response::new(LearnerStatus {
            updates: m.updates,
            main_version: m.main_version,
            target_version: m.target_version,
            updates_per_second: m.updates_per_second,
            last_loss: m.last_loss,
            mean_q: m.mean_q,
            data_wait_fraction: m.data_wait_fraction,
            policy_lag_mean: m.policy_lag_mean,
            replay: (self.replay_stats)(),
            network: Some(NetworkConfig::from(self.board.network())),
            episodes: m.episodes,
            recent_accumulated_outflow: m.recent_accumulated_outflow,
        }))
    }
}

/// Q-values from the newest main weights (the planner network is rebuilt when they change).
fn plan_blocking(
    planner: &Mutex<Option<(u64, QNet)>>,
    published: &crate::board::Published,
    network: NetConfig,
    image: &[u8],
) -> Result<(Vec<f32>, u64), Status> {
    let mut slot = planner
        .lock()
        .map_err(|_| Status::internal("planner lock poisoned"))?;
    let version = published.info.version;
    if slot.as_ref().is_none_or(|(v, _)| *v != version) {
        let net = QNet::from_safetensors(&published.blob, tch::Device::Cpu)
            .map_err(|e| Status::internal(format!("loading weights for the planner: {e}")))?;
        debug_assert_eq!(*net.config(), network);
        *slot = Some((version, net));
    }
    let (_, net) = slot.as_ref().expect("set above");
    let q = net
        .try_q_values(image, 1)
        .map_err(|e| Status::invalid_argument(format!("image: {e}")))?;
    Ok((q, version))
}
