//! The learner's Replay service when the replay is external: every call goes on to that replay.

use std::pin::Pin;
use std::sync::Arc;

use pedreg_proto::auth::{Access, Tokens, with_token};
use pedreg_proto::client::{describe_status, replay_client};
use pedreg_proto::v1::insert_request::Item;
use pedreg_proto::v1::replay_client::ReplayClient;
use pedreg_proto::v1::replay_server::{Replay, ReplayServer};
use pedreg_proto::v1::{
    InsertRequest, InsertSummary, ReplayStats, SampleBatch, SampleRequest, StatusRequest,
    UpdatePrioritiesRequest, UpdatePrioritiesResponse,
};
use tokio_stream::{Stream, StreamExt};
use tonic::transport::Channel;
use tonic::{Request, Response, Status, Streaming};

use crate::{LearnerError, RemoteReplay};

/// The learner's Replay service when the replay is external: each call, once the learner's own
/// tokens allow it, goes on to that replay with the learner's token for it, and its answer (or
/// error, prefixed with the replay's address) comes back. Episode reports in forwarded inserts
/// are also kept for the trainer's metrics and training curve.
pub(crate) struct ForwardReplay {
    client: ReplayClient<Channel>,
    remote: Arc<RemoteReplay>,
    tokens: Tokens,
    token: Option<String>,
}

impl ForwardReplay {
    /// Its own connection (lazily made, remade after an outage), so inserts do not queue behind
    /// sample batches.
    pub(crate) fn start(
        remote: Arc<RemoteReplay>,
        tokens: Tokens,
        token: Option<String>,
    ) -> Result<Self, LearnerError> {
        let client = replay_client(remote.endpoint().connect_lazy());
        Ok(Self {
            client,
            remote,
            tokens,
            token,
        })
    }

    pub(crate) fn into_server(self) -> ReplayServer<Self> {
        ReplayServer::new(self)
            .max_decoding_message_size(pedreg_proto::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(pedreg_proto::MAX_MESSAGE_BYTES)
    }

    fn onward<T>(&self, message: T) -> Result<Request<T>, Status> {
        with_token(Request::new(message), self.token.as_deref())
    }

    /// The replay's status, saying where it came from.
    fn relay(&self, status: Status) -> Status {
        let uri = self.remote.uri();
        match status.code() {
            tonic::Code::Unavailable | tonic::Code::Unknown | tonic::Code::Cancelled => {
                Status::unavailable(format!(
                    "this learner's replay is the external `replay serve` at {uri}, which is unreachable now ({}); retry later, or send transitions to it directly",
                    describe_status(&status)
                ))
            }
            code => Status::new(
                code,
                format!("external replay at {uri}: {}", status.message()),
            ),
        }
    }
}

/// A stream of the external replay's answers, passed through.
type Relayed<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl Replay for ForwardReplay {
    type InsertStream = Relayed<InsertSummary>;

    async fn insert(
        &self,
        request: Request<Streaming<InsertRequest>>,
    ) -> Result<Response<Self::InsertStream>, Status> {
        self.tokens.authorize(&request, Access::Write)?;
        let remote = self.remote.clone();
        // Items flow as the replay takes them, so its backpressure reaches the actor. An actor
        // that goes away mid-stream ends the onward stream too.
        // The stream's session (its first item) tells a report resent after a broken stream
        // from a new one.
        let mut session = None;
        let items = request.into_inner().map_while(move |item| {
            let item = item.ok()?;
            match &item.item {
                Some(Item::Session(s)) if s.id != 0 => session = Some(s.id),
                Some(Item::Episode(report)) if report.accumulated_outflow.is_finite() => {
                    remote.record_episode(*report, session)
                }
                _ => {}
            }
            Some(item)
        });
        let onward = self.onward(items)?;
        let acks = self
            .client
            .clone()
            .insert(onward)
            .await
            .map_err(|s| self.relay(s))?
            .into_inner();
        Ok(Response::new(Box::pin(acks)))
    }

    type SampleStream = Relayed<SampleBatch>;

    async fn sample(
        &self,
        request: Request<SampleRequest>,
    ) -> Result<Response<Self::SampleStream>, Status> {
        self.tokens.authorize(&request, Access::Write)?;
        let onward = self.onward(request.into_inner())?;
        let stream = self
            .client
            .clone()
            .sample(onward)
            .await
            .map_err(|s| self.relay(s))?
            .into_inner();
        Ok(Response::new(Box::pin(stream)))
    }

    async fn update_priorities(
        &self,
        request: Request<UpdatePrioritiesRequest>,
    ) -> Result<Response<UpdatePrioritiesResponse>, Status> {
        self.tokens.authorize(&request, Access::Write)?;
        let onward = self.onward(request.into_inner())?;
        self.client
            .clone()
            .update_priorities(onward)
            .await
            .map_err(|s| self.relay(s))
    }

    async fn replay_status(
        &self,
        request: Request<StatusRequest>,
    ) -> Result<Response<ReplayStats>, Status> {
        self.tokens.authorize(&request, Access::Read)?;
        let onward = self.onward(StatusRequest {})?;
        self.client
            .clone()
            .replay_status(onward)
            .await
            .map_err(|s| self.relay(s))
    }
}
