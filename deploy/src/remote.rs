//! The learner's planner RPC, for robots that do not run the network themselves.

use crate::DeployError;
use crate::feed::{FeedConfig, describe};
use crate::planner::Decision;
use pedreg_proto::auth::with_token;
use pedreg_proto::v1::learner_client::LearnerClient;
use pedreg_proto::v1::{Frame, PlanRequest};
use std::time::Duration;
use tonic::transport::Channel;

/// A client of `Learner.Plan`.
#[derive(Debug, Clone)]
pub struct RemotePlanner {
    client: LearnerClient<Channel>,
    config: FeedConfig,
    timeout: Duration,
}

impl RemotePlanner {
    /// A lazily connecting client: an unreachable learner shows up as an error per decision, and
    /// the client reconnects by itself once the learner is back.
    pub fn new(config: FeedConfig, timeout: Duration) -> Result<Self, DeployError> {
        let channel = config
            .endpoint()
            .map_err(|message| DeployError::Learner {
                addr: config.addr.clone(),
                message,
            })?
            .connect_lazy();
        Ok(Self {
            client: pedreg_proto::client::learner_client(channel),
            config,
            timeout,
        })
    }

    /// Sends one CHW image of `size` × `size`; the learner's action and Q-values come back.
    pub async fn plan(&mut self, image: &[u8], size: u32) -> Result<Decision, DeployError> {
        let learner = |message: String| DeployError::Learner {
            addr: self.config.addr.clone(),
            message,
        };
        let mut request = with_token(
            tonic::Request::new(PlanRequest {
                image: Some(Frame {
                    channels: 3,
                    height: size,
                    width: size,
                    data: image.to_vec(),
                }),
            }),
            self.config.token.as_deref(),
        )
        .map_err(|s| learner(s.message().to_owned()))?;
        request.set_timeout(self.timeout);
        let response = self
            .client
            .plan(request)
            .await
            .map_err(|s| learner(describe(&s)))?
            .into_inner();
        Ok(Decision {
            action: response.action as usize,
            q_values: response.q_values,
            weights_version: response.weights_version,
        })
    }
}
