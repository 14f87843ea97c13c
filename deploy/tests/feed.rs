//! A robot that loses the learner keeps planning on its last weights and catches up when the
//! learner comes back. A minimal in-test `Learner` server on 127.0.0.1 stands in for the learner.

use pedreg_deploy::{
    BackendKind, FeedConfig, FeedStatus, NetConfig, Planner, WeightsFeed, random_weights,
};
use pedreg_proto::auth::{Access, Tokens};
use pedreg_proto::chunk_weights;
use pedreg_proto::v1::learner_server::{Learner, LearnerServer};
use pedreg_proto::v1::*;
use std::net::SocketAddr;
use std::pin::Pin;
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

mod common;

const SIZE: u32 = 36;
type Blob = Option<(u64, Vec<u8>)>;
type ChunkStream = Pin<Box<dyn Stream<Item = Result<WeightsChunk, Status>> + Send>>;

struct TestLearner {
    current: watch::Receiver<Blob>,
    stop: watch::Receiver<bool>,
    tokens: Tokens,
}

fn chunks(version: u64, blob: &[u8]) -> Vec<WeightsChunk> {
    let info = WeightsInfo {
        kind: WeightsKind::WeightsMain as i32,
        version,
        network: Some(NetConfig::paper(SIZE).into()),
        ..Default::default()
    };
    chunk_weights(info, blob)
}

#[tonic::async_trait]
impl Learner for TestLearner {
    type GetWeightsStream = ChunkStream;
    type SubscribeWeightsStream = ChunkStream;

    async fn get_weights(
        &self,
        r: Request<GetWeightsRequest>,
    ) -> Result<Response<ChunkStream>, Status> {
        self.tokens.authorize(&r, Access::Read)?;
        let Some((version, blob)) = self.current.borrow().clone() else {
            return Err(Status::not_found("no weights yet"));
        };
        Ok(Response::new(Box::pin(tokio_stream::iter(
            chunks(version, &blob).into_iter().map(Ok),
        ))))
    }

    async fn subscribe_weights(
        &self,
        r: Request<SubscribeWeightsRequest>,
    ) -> Result<Response<ChunkStream>, Status> {
        self.tokens.authorize(&r, Access::Read)?;
        let mut after = r.into_inner().after_version;
        let (mut current, mut stop) = (self.current.clone(), self.stop.clone());
        let (tx, rx) = mpsc::channel(4);
        tokio::spawn(async move {
            loop {
                let next: Blob = {
                    let seen = current.borrow_and_update();
                    seen.clone()
                };
                if let Some((version, blob)) = next
                    && version > after
                {
                    after = version;
                    for chunk in chunks(version, &blob) {
                        if tx.send(Ok(chunk)).await.is_err() {
                            return;
                        }
                    }
                }
                tokio::select! {
                    changed = current.changed() => if changed.is_err() { return },
                    _ = async { let _ = stop.wait_for(|s| *s).await; } => {
                        let _ = tx.send(Err(Status::unavailable("learner shutting down"))).await;
                        return;
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }

    async fn plan(&self, _: Request<PlanRequest>) -> Result<Response<PlanResponse>, Status> {
        Err(Status::unimplemented("not in this test"))
    }
    async fn status(&self, _: Request<StatusRequest>) -> Result<Response<LearnerStatus>, Status> {
        Err(Status::unimplemented("not in this test"))
    }
}

/// A running test learner: publish new versions, stop it.
struct Running {
    publish: watch::Sender<Blob>,
    stop: watch::Sender<bool>,
    task: tokio::task::JoinHandle<()>,
}

async fn start(listener: tokio::net::TcpListener, first: Blob, tokens: Tokens) -> Running {
    let (publish, current) = watch::channel(first);
    let (stop, stop_rx) = watch::channel(false);
    let service = TestLearner {
        current,
        stop: stop_rx.clone(),
        tokens,
    };
    let mut shutdown = stop_rx;
    let task = tokio::spawn(async move {
        tonic::transport::Server::builder()
            .add_service(LearnerServer::new(service))
            .serve_with_incoming_shutdown(
                tokio_stream::wrappers::TcpListenerStream::new(listener),
                async move {
                    let _ = shutdown.wait_for(|s| *s).await;
                },
            )
            .await
            .unwrap();
    });
    Running {
        publish,
        stop,
        task,
    }
}

impl Running {
    async fn shut_down(self) {
        self.stop.send_replace(true);
        tokio::time::timeout(Duration::from_secs(10), self.task)
            .await
            .expect("server stops")
            .unwrap();
    }
}

fn blob(seed: u64) -> Vec<u8> {
    random_weights(NetConfig::paper(SIZE), seed)
        .unwrap()
        .to_safetensors()
}

fn config(addr: SocketAddr, token: &str) -> FeedConfig {
    let mut config = FeedConfig::new(addr.to_string(), Some(token.to_owned()));
    config.backoff_min = Duration::from_millis(20);
    config.backoff_max = Duration::from_millis(200);
    config.connect_timeout = Duration::from_secs(2);
    config
}

async fn wait_status(feed: &WeightsFeed, want: impl Fn(&FeedStatus) -> bool) -> FeedStatus {
    let mut statuses = feed.statuses();
    tokio::time::timeout(Duration::from_secs(10), statuses.wait_for(|s| want(s)))
        .await
        .expect("status reached in time")
        .unwrap()
        .clone()
}

#[tokio::test]
async fn robot_keeps_its_last_weights_while_the_learner_is_away_and_recovers() {
    let tokens = Tokens::new("actor-token", "robot-token").unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let first = start(listener, Some((1, blob(1))), tokens.clone()).await;

    let mut feed = WeightsFeed::spawn(config(addr, "robot-token"));
    let got = tokio::time::timeout(Duration::from_secs(10), feed.wait_for_version(1))
        .await
        .unwrap();
    let mut planner = Planner::from_safetensors(
        BackendKind::Pure,
        &got.blob,
        got.network.as_ref(),
        got.version,
    )
    .unwrap();
    let frame = &common::frames(SIZE, 1)[0];
    let before = planner.decide(frame).unwrap();
    assert_eq!(before.weights_version, 1);

    // A newer version while connected arrives through the subscription.
    first.publish.send_replace(Some((2, blob(2))));
    let got = tokio::time::timeout(Duration::from_secs(10), feed.wait_for_version(2))
        .await
        .unwrap();
    planner
        .replace(&got.blob, got.network.as_ref(), got.version)
        .unwrap();
    let v2 = planner.decide(frame).unwrap();
    assert_eq!(v2.weights_version, 2);
    assert_ne!(v2.q_values, before.q_values, "new weights plan differently");

    // The learner goes away: the feed says so and keeps version 2; the planner keeps working.
    first.shut_down().await;
    let status = wait_status(&feed, |s| matches!(s, FeedStatus::Unreachable { .. })).await;
    let FeedStatus::Unreachable {
        last_version,
        error,
        ..
    } = status
    else {
        unreachable!()
    };
    assert_eq!(last_version, Some(2));
    assert!(!error.is_empty());
    assert_eq!(feed.latest().unwrap().version, 2);
    // Reconnection attempts fail while it is down, and nothing is lost meanwhile.
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(!matches!(feed.status(), FeedStatus::Live { .. }));
    assert_eq!(planner.decide(frame).unwrap(), v2);

    // The learner comes back on the same address with a newer version: the robot catches up.
    let listener = tokio::net::TcpListener::bind(addr).await.unwrap();
    let second = start(listener, Some((5, blob(5))), tokens).await;
    let got = tokio::time::timeout(Duration::from_secs(10), feed.wait_for_version(5))
        .await
        .unwrap();
    assert_eq!(got.version, 5);
    wait_status(&feed, |s| {
        matches!(s, FeedStatus::Live { version: Some(5) })
    })
    .await;
    planner
        .replace(&got.blob, got.network.as_ref(), got.version)
        .unwrap();
    assert_eq!(planner.decide(frame).unwrap().weights_version, 5);
    second.shut_down().await;
}

#[tokio::test]
async fn a_wrong_token_is_reported_and_a_bad_blob_keeps_the_old_weights() {
    let tokens = Tokens::new("actor-token", "robot-token").unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let server = start(listener, Some((1, blob(1))), tokens).await;
    let feed = WeightsFeed::spawn(config(addr, "wrong"));
    let status = wait_status(&feed, |s| matches!(s, FeedStatus::Unreachable { .. })).await;
    let FeedStatus::Unreachable {
        error,
        last_version,
        ..
    } = status
    else {
        unreachable!()
    };
    assert!(error.contains("check --token"), "{error}");
    assert_eq!(last_version, None);
    drop(feed);

    let mut planner = Planner::from_safetensors(BackendKind::Pure, &blob(1), None, 1).unwrap();
    let err = planner
        .replace(b"corrupt", None, 2)
        .unwrap_err()
        .to_string();
    assert!(err.contains("not a safetensors blob"), "{err}");
    assert_eq!(planner.version(), 1);
    server.shut_down().await;
}
