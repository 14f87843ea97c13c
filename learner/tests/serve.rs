//! `learner serve` in process on 127.0.0.1: auth, weights subscription, Plan, checkpoint on
//! shutdown, a bit-identical resume, a start from given weights, and the end on a time budget.

use std::time::Duration;

use pedreg_learner::{LearnerConfig, ServeOptions, serve};
use pedreg_proto::WeightsAssembler;
use pedreg_proto::auth::with_token;
use pedreg_proto::v1::learner_client::LearnerClient;
use pedreg_proto::v1::replay_client::ReplayClient;
use pedreg_proto::v1::*;
use tokio_stream::StreamExt;
use tonic::Code;

const ACTOR: &str = "actor-secret";
const ROBOT: &str = "robot-secret";
const SIZE: u32 = 36;

fn config(dir: &std::path::Path, max_updates: u64) -> LearnerConfig {
    let mut c = LearnerConfig::cpu();
    c.network = pedreg_qnet::NetConfig::paper(SIZE);
    c.replay.frame.size = SIZE;
    c.replay.min_size_to_sample = 8;
    c.replay.capacity = 1000;
    c.train.min_replay = 8;
    c.train.batch_size = 8;
    c.train.max_updates = max_updates;
    c.train.target_sync_every = 4;
    c.train.device = pedreg_learner::DeviceChoice::Cpu;
    c.server.publish_every = 2;
    c.server.actor_token = ACTOR.into();
    c.server.robot_token = ROBOT.into();
    c.output.dir = dir.to_owned();
    c.output.prometheus_listen = String::new();
    c.output.log_every = 5;
    c.replay_source.shm = false;
    c
}

fn frame(v: u8) -> Frame {
    Frame {
        channels: 3,
        height: SIZE,
        width: SIZE,
        data: vec![v; (3 * SIZE * SIZE) as usize],
    }
}

fn episode(steps: u32) -> Vec<InsertRequest> {
    (0..steps)
        .map(|step| InsertRequest {
            item: Some(insert_request::Item::Transition(Transition {
                step,
                observation: (step == 0).then(|| frame(0)),
                next_observation: Some(frame((step * 7 % 250) as u8)),
                action: step % 4,
                reward: (step % 3) as f32,
                done: step + 1 == steps,
                ..Default::default()
            })),
        })
        .collect()
}

async fn start(
    config: LearnerConfig,
    resume: bool,
) -> (
    String,
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<pedreg_learner::ServeOutcome>,
) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = format!("http://{}", listener.local_addr().unwrap());
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let handle = tokio::spawn(async move {
        serve(
            config.validate().unwrap(),
            ServeOptions {
                resume,
                ..ServeOptions::default()
            },
            listener,
            async {
                let _ = rx.await;
            },
        )
        .await
        .unwrap()
    });
    (addr, tx, handle)
}

/// A channel to the server `start` began, once it listens.
async fn open_channel(addr: &str) -> tonic::transport::Channel {
    loop {
        match tonic::transport::Endpoint::new(addr.to_owned())
            .unwrap()
            .connect()
            .await
        {
            Ok(c) => break c,
            Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
        }
    }
}

/// The error `serve` stops with before it starts (the config is refused).
async fn refusal(config: LearnerConfig) -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let config = match config.validate() {
        Ok(config) => config,
        Err(e) => return e.to_string(),
    };
    serve(config, ServeOptions::default(), listener, async {})
        .await
        .unwrap_err()
        .to_string()
}

async fn fetch(
    client: &mut LearnerClient<tonic::transport::Channel>,
    token: &str,
) -> (WeightsInfo, Vec<u8>) {
    fetch_kind(client, token, WeightsKind::WeightsMain).await
}

async fn fetch_kind(
    client: &mut LearnerClient<tonic::transport::Channel>,
    token: &str,
    kind: WeightsKind,
) -> (WeightsInfo, Vec<u8>) {
    let request = with_token(
        tonic::Request::new(GetWeightsRequest {
            kind: kind as i32,
            min_version: 0,
        }),
        Some(token),
    )
    .unwrap();
    let mut stream = client.get_weights(request).await.unwrap().into_inner();
    let mut assembler = WeightsAssembler::default();
    while let Some(chunk) = stream.next().await {
        if let Some(done) = assembler.push(chunk.unwrap()).unwrap() {
            return done;
        }
    }
    panic!("no complete blob");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_authenticates_streams_increasing_versions_and_resumes_bit_identically() {
    let dir = tempfile::tempdir().unwrap();
    let (addr, stop, handle) = start(config(dir.path(), 0), false).await;
    let channel = open_channel(&addr).await;
    let mut learner = LearnerClient::new(channel.clone());
    let mut replay = ReplayClient::new(channel);

    // Missing or wrong tokens: UNAUTHENTICATED; the robot token reads but cannot insert.
    let status = learner.status(StatusRequest {}).await.unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated);
    let wrong = with_token(tonic::Request::new(StatusRequest {}), Some("nope")).unwrap();
    assert_eq!(
        learner.status(wrong).await.unwrap_err().code(),
        Code::Unauthenticated
    );
    let robot = with_token(tonic::Request::new(StatusRequest {}), Some(ROBOT)).unwrap();
    assert_eq!(
        learner
            .status(robot)
            .await
            .unwrap()
            .into_inner()
            .network
            .unwrap()
            .input_size,
        SIZE
    );
    let robot_insert = with_token(
        tonic::Request::new(tokio_stream::iter(episode(3))),
        Some(ROBOT),
    )
    .unwrap();
    let denied = replay.insert(robot_insert).await.unwrap_err();
    assert_eq!(denied.code(), Code::PermissionDenied, "{denied:?}");
    let no_token_insert = tonic::Request::new(tokio_stream::iter(episode(3)));
    assert_eq!(
        replay.insert(no_token_insert).await.unwrap_err().code(),
        Code::Unauthenticated
    );

    // Subscribe (robot token) before data arrives: version 0 first, then strictly increasing.
    let subscribe = with_token(
        tonic::Request::new(SubscribeWeightsRequest {
            kind: 0,
            after_version: 0,
        }),
        Some(ROBOT),
    )
    .unwrap();
    let mut chunks = learner
        .subscribe_weights(subscribe)
        .await
        .unwrap()
        .into_inner();
    // The episode's report says it is episode 41: a resumed run's actors start at 42.
    let report = EpisodeReport {
        episode: 41,
        ratio_a: 2,
        ratio_b: 1,
        steps: 20,
        ..Default::default()
    };
    let mut items = episode(20);
    items.push(InsertRequest {
        item: Some(insert_request::Item::Episode(report)),
    });
    let inserted = with_token(tonic::Request::new(tokio_stream::iter(items)), Some(ACTOR)).unwrap();
    let mut acks = replay.insert(inserted).await.unwrap().into_inner();
    let mut summary = None;
    while let Some(ack) = acks.message().await.unwrap() {
        summary = Some(ack);
    }
    let accepted = summary.map(|s| (s.transitions_accepted, s.episodes_accepted));
    assert_eq!(accepted, Some((20, 1)));
    let mut assembler = WeightsAssembler::default();
    let mut versions = Vec::new();
    while versions.len() < 4 {
        let chunk = tokio::time::timeout(Duration::from_secs(30), chunks.next())
            .await
            .expect("a new version within 30 s")
            .unwrap()
            .unwrap();
        if let Some((info, blob)) = assembler.push(chunk).unwrap() {
            assert!(pedreg_qnet::QNet::from_safetensors(&blob, tch::Device::Cpu).is_ok());
            versions.push(info.version);
        }
    }
    assert_eq!(versions[0], 0);
    assert!(versions.windows(2).all(|w| w[0] < w[1]), "{versions:?}");

    // Plan agrees with qnet on the published weights.
    let (info, blob) = fetch(&mut learner, ROBOT).await;
    let image = frame(77);
    let plan = with_token(
        tonic::Request::new(PlanRequest {
            image: Some(image.clone()),
        }),
        Some(ROBOT),
    )
    .unwrap();
    let plan = learner.plan(plan).await.unwrap().into_inner();
    if plan.weights_version == info.version {
        let net = pedreg_qnet::QNet::from_safetensors(&blob, tch::Device::Cpu).unwrap();
        assert_eq!(plan.q_values, net.q_values(&image.data, 1));
    }
    let bad = with_token(
        tonic::Request::new(PlanRequest {
            image: Some(frame(1)).map(|mut f| {
                f.data.pop();
                f
            }),
        }),
        Some(ROBOT),
    )
    .unwrap();
    assert_eq!(
        learner.plan(bad).await.unwrap_err().code(),
        Code::InvalidArgument
    );

    // Shutdown writes a checkpoint; the final weights are published first.
    stop.send(()).unwrap();
    let outcome = handle.await.unwrap();
    let checkpoint = outcome.checkpoint.expect("a checkpoint on shutdown");
    assert!(checkpoint.join("replay").is_dir());
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(checkpoint.join("state.json")).unwrap()).unwrap();
    assert_eq!(state["next_episode"], 42, "{state}");
    let saved_main = std::fs::read(checkpoint.join("main.safetensors")).unwrap();

    // --resume: same counters, bit-identical weights, replay data back (training goes on).
    let mut resumed_config = config(dir.path(), 0);
    resumed_config.train.min_replay = 10_000; // no updates after resuming: compare as saved
    resumed_config.replay.capacity = 20_000;
    let (addr, stop, handle) = start(resumed_config, true).await;
    let mut learner = LearnerClient::new(open_channel(&addr).await);
    let (info, blob) = fetch(&mut learner, ACTOR).await;
    assert!(blob == saved_main, "resumed main weights are bit-identical");
    assert_eq!(info.updates, outcome.updates);
    let status = with_token(tonic::Request::new(StatusRequest {}), Some(ACTOR)).unwrap();
    let status = learner.status(status).await.unwrap().into_inner();
    assert_eq!(status.main_version, info.version);
    assert_eq!(status.replay.unwrap().size, 20);
    stop.send(()).unwrap();
    let again = handle.await.unwrap();
    assert_eq!(again.updates, outcome.updates);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn init_weights_start_main_and_target_from_the_file_and_refuse_another_network() {
    let dir = tempfile::tempdir().unwrap();
    tch::manual_seed(7);
    let given = pedreg_qnet::QNet::new(pedreg_qnet::NetConfig::paper(SIZE), tch::Device::Cpu)
        .unwrap()
        .to_safetensors();
    let path = dir.path().join("given.safetensors");
    std::fs::write(&path, &given).unwrap();

    let mut warm = config(&dir.path().join("run"), 0);
    warm.train.init_weights = path.display().to_string();
    warm.train.min_replay = 10_000; // no updates: what is served is what was loaded
    let (addr, stop, handle) = start(warm.clone(), false).await;
    let mut learner = LearnerClient::new(open_channel(&addr).await);
    let (main_info, main) = fetch(&mut learner, ACTOR).await;
    assert!(main == given, "main weights are the file's");
    assert_eq!(main_info.updates, 0);
    let (_, target) = fetch_kind(&mut learner, ACTOR, WeightsKind::WeightsTarget).await;
    assert!(target == given, "target weights are the file's");
    stop.send(()).unwrap();
    handle.await.unwrap();

    // Weights of another input size are refused before anything starts, naming the key.
    let mut other = warm.clone();
    other.network = pedreg_qnet::NetConfig::paper(44);
    other.replay.frame.size = 44;
    other.output.dir = dir.path().join("other");
    let err = refusal(other).await;
    assert!(
        err.contains("train.init_weights") && err.contains("another network"),
        "{err}"
    );

    // A file that is not a weights file is refused too.
    let mut garbage = warm.clone();
    let junk = dir.path().join("junk.safetensors");
    std::fs::write(&junk, b"not safetensors").unwrap();
    garbage.train.init_weights = junk.display().to_string();
    garbage.output.dir = dir.path().join("garbage");
    let err = refusal(garbage).await;
    assert!(err.contains("not a pedreg weights file"), "{err}");

    // A missing file is an error that names the key and the path.
    let mut missing = warm;
    missing.train.init_weights = dir.path().join("nope.safetensors").display().to_string();
    let err = refusal(missing).await;
    assert!(
        err.contains("train.init_weights") && err.contains("nope.safetensors"),
        "{err}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_time_budget_ends_the_run_with_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let mut budgeted = config(dir.path(), 0);
    budgeted.train.max_seconds = 3;
    let started = std::time::Instant::now();
    // The shutdown sender stays alive: only the budget can end this run.
    let (addr, _stop, handle) = start(budgeted, false).await;
    let mut replay = ReplayClient::new(open_channel(&addr).await);
    let inserted = with_token(
        tonic::Request::new(tokio_stream::iter(episode(20))),
        Some(ACTOR),
    )
    .unwrap();
    let mut acks = replay.insert(inserted).await.unwrap().into_inner();
    while acks.message().await.unwrap().is_some() {}
    let outcome = tokio::time::timeout(Duration::from_secs(60), handle)
        .await
        .expect("the run ends on its budget")
        .unwrap();
    assert!(
        started.elapsed() >= Duration::from_secs(3),
        "ended before its budget"
    );
    assert!(outcome.updates > 0, "it trained");
    let checkpoint = outcome.checkpoint.expect("a checkpoint at the end");
    assert!(checkpoint.join("main.safetensors").is_file());
}
