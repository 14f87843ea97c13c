//! End to end: producer processes publish over shared memory and gRPC into a running service;
//! counts add up exactly, malformed items are rejected and counted, a producer killed with
//! SIGKILL leaves the service running and its store consistent; `replay serve` snapshots on
//! SIGTERM and restores on start.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use pedreg_proto::v1::StatusRequest;
use pedreg_replay::{ReplayConfig, ReplayStore, ShmIngest};

mod support;
use support::{GrpcServer, small_config};

const PRODUCER: &str = env!("CARGO_BIN_EXE_replay-test-producer");
const REPLAY: &str = env!("CARGO_BIN_EXE_replay");
const SIZE: u32 = 32;

fn producer(args: &[&str]) -> Child {
    Command::new(PRODUCER)
        .args(["--size", &SIZE.to_string()])
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start the test producer")
}

fn finish(child: Child) -> String {
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "producer failed: {stdout}");
    stdout
}

fn wait_for(what: &str, timeout: Duration, mut f: impl FnMut() -> bool) {
    let start = Instant::now();
    while !f() {
        assert!(start.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn actor_transitions(store: &ReplayStore, actor: u32) -> u64 {
    store
        .stats()
        .actors
        .iter()
        .find(|a| a.actor_id == actor)
        .map_or(0, |a| a.transitions)
}

#[test]
fn shm_and_grpc_producers_add_up_and_a_killed_producer_is_survived() {
    let _ = tracing_subscriber::fmt().with_test_writer().try_init();
    let config = ReplayConfig {
        max_envs_per_actor: 4,
        ..small_config(10_000, SIZE, 8)
    };
    let store = Arc::new(ReplayStore::new(config).unwrap());
    let service = format!("pedreg-test/{}/e2e", std::process::id());
    let ingest = ShmIngest::start(store.clone(), &service).unwrap();

    let server = GrpcServer::start(store.clone());
    let addr = server.addr.clone();

    // Two shared-memory actors and one gRPC actor, each 2 envs x 3 episodes x 10 steps = 60
    // transitions and 6 episode reports, plus 4 malformed items.
    let common = [
        "--envs",
        "2",
        "--episodes",
        "3",
        "--steps",
        "10",
        "--malformed",
        "4",
    ];
    let shm1 = producer(
        &[
            &[
                "--transport",
                "shm",
                "--service",
                &service,
                "--actor-id",
                "1",
            ][..],
            &common,
        ]
        .concat(),
    );
    let shm2 = producer(
        &[
            &[
                "--transport",
                "shm",
                "--service",
                &service,
                "--actor-id",
                "2",
            ][..],
            &common,
        ]
        .concat(),
    );
    let grpc = producer(
        &[
            &[
                "--transport",
                "grpc",
                "--endpoint",
                &addr,
                "--actor-id",
                "3",
            ][..],
            &common,
        ]
        .concat(),
    );
    for child in [shm1, shm2, grpc] {
        let line = finish(child);
        assert!(
            line.contains("transitions=60 episodes=6 malformed=4"),
            "{line}"
        );
    }
    wait_for("all 180 transitions", Duration::from_secs(20), || {
        let st = store.stats();
        st.inserted_total >= 180 && st.episodes_total >= 18 && st.rejected_total >= 12
    });
    let st = store.stats();
    assert_eq!(st.inserted_total, 180, "{st:?}");
    assert_eq!(st.size, 180);
    assert_eq!(st.episodes_total, 18);
    assert_eq!(
        st.rejected_total, 12,
        "4 malformed per producer, over both transports"
    );
    for actor in 1..=3 {
        assert_eq!(actor_transitions(&store, actor), 60, "actor {actor}");
    }
    let c = ingest.counters();
    assert_eq!(
        c.transitions.load(std::sync::atomic::Ordering::Relaxed),
        120
    );
    assert_eq!(c.rejected.load(std::sync::atomic::Ordering::Relaxed), 8);
    store.check_consistency().unwrap();

    // A producer killed mid-stream: the service keeps running, the store stays consistent and
    // the next producer's items all arrive.
    let victim = producer(&[
        "--transport",
        "shm",
        "--service",
        &service,
        "--actor-id",
        "4",
        "--envs",
        "2",
        "--episodes",
        "1000",
        "--steps",
        "10",
        "--pause-ms",
        "1",
    ]);
    wait_for(
        "the victim's first transitions",
        Duration::from_secs(20),
        || actor_transitions(&store, 4) > 30,
    );
    let mut victim = victim;
    victim.kill().unwrap(); // SIGKILL
    victim.wait().unwrap();
    // What the victim had queued before it died is still received; wait until that has settled.
    let mut last = (actor_transitions(&store, 4), Instant::now());
    wait_for(
        "the victim's queue to drain",
        Duration::from_secs(20),
        || {
            let now = actor_transitions(&store, 4);
            if now != last.0 {
                last = (now, Instant::now());
            }
            last.1.elapsed() > Duration::from_millis(500)
        },
    );
    store.check_consistency().unwrap();
    let before = store.stats().inserted_total;
    // The next producers, one over shared memory and one over gRPC at the same time: the service
    // keeps accepting and counting exactly. A producer process exits only once the replay has
    // confirmed its items (`ShmSink::flush`; the gRPC stream's summary), so the counts are exact
    // as soon as both have exited.
    let after_kill = |transport: &str, actor: &str| {
        let target: [&str; 2] = if transport == "shm" {
            ["--service", &service]
        } else {
            ["--endpoint", &addr]
        };
        producer(
            &[
                &["--transport", transport][..],
                &target,
                &[
                    "--actor-id",
                    actor,
                    "--envs",
                    "1",
                    "--episodes",
                    "2",
                    "--steps",
                    "10",
                ],
            ]
            .concat(),
        )
    };
    let shm5 = after_kill("shm", "5");
    let grpc6 = after_kill("grpc", "6");
    for child in [shm5, grpc6] {
        let line = finish(child);
        assert!(line.contains("transitions=20 episodes=2"), "{line}");
    }
    assert_eq!(actor_transitions(&store, 5), 20, "over shared memory");
    assert_eq!(actor_transitions(&store, 6), 20, "over gRPC");
    assert_eq!(store.stats().inserted_total, before + 40);
    assert_eq!(
        c.transitions.load(std::sync::atomic::Ordering::Relaxed),
        120 + actor_transitions(&store, 4) + 20,
        "the shared-memory ingest counted the victim's and the next producer's transitions"
    );
    store.check_consistency().unwrap();
    // The gRPC side still answers.
    let status = server.block_on(async {
        let mut client = pedreg_replay::grpc::connect_client(&addr, None)
            .await
            .unwrap();
        client
            .replay_status(StatusRequest {})
            .await
            .unwrap()
            .into_inner()
    });
    assert_eq!(status.inserted_total, before + 40);

    ingest.stop();
    server.stop().unwrap();
}

/// A running `replay serve` and the address it printed.
struct Served {
    child: Child,
    addr: String,
}

fn replay_serve(args: &[&str]) -> Served {
    let mut child = Command::new(REPLAY)
        .arg("serve")
        .args([
            "--listen",
            "127.0.0.1:0",
            "--no-shm",
            "--frame-size",
            &SIZE.to_string(),
        ])
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start replay serve");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .trim()
        .strip_prefix("replay listening on ")
        .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
        .to_string();
    Served { child, addr }
}

/// Runs a future on its own runtime, dropped afterwards so its connections close (a kept-open
/// connection would hold the server's graceful shutdown for its grace period).
fn block_on<F: std::future::Future>(f: F) -> F::Output {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
        .block_on(f)
}

fn terminate(mut s: Served) -> std::process::ExitStatus {
    let ok = Command::new("kill")
        .args(["-TERM", &s.child.id().to_string()])
        .status()
        .unwrap();
    assert!(ok.success());
    s.child.wait().unwrap()
}

#[test]
fn replay_serve_snapshots_on_shutdown_and_restores_with_auth() {
    let dir = tempfile::tempdir().unwrap();
    let snap = dir.path().to_str().unwrap().to_string();
    let tokens = [
        "--actor-token",
        "actor-secret",
        "--robot-token",
        "robot-secret",
    ];
    let base = [
        &tokens[..],
        &[
            "--snapshot-dir",
            &snap,
            "--snapshot-interval",
            "0",
            "--capacity",
            "1000",
        ],
    ]
    .concat();
    let served = replay_serve(&[&base[..], &["--restore"]].concat());
    // Health is reported.
    block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", served.addr))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
        let r = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: "pedreg.v1.Replay".into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            r.status,
            tonic_health::pb::health_check_response::ServingStatus::Serving as i32
        );
    });
    let out = finish(producer(&[
        "--transport",
        "grpc",
        "--endpoint",
        &served.addr,
        "--token",
        "actor-secret",
        "--actor-id",
        "0",
        "--envs",
        "2",
        "--episodes",
        "2",
        "--steps",
        "10",
        "--malformed",
        "1",
    ]));
    assert!(out.contains("transitions=40"), "{out}");
    // The robot token may read but not write; no token is refused.
    block_on(async {
        let sink =
            pedreg_replay::GrpcSink::connect(&served.addr, Some("robot-secret".into()), None)
                .await
                .unwrap();
        let err = sink.finish().await.unwrap_err();
        assert!(
            matches!(
                &err,
                pedreg_replay::ReplayError::Remote {
                    code: tonic::Code::PermissionDenied,
                    ..
                }
            ),
            "{err}"
        );
        let mut client = pedreg_replay::grpc::connect_client(&served.addr, None)
            .await
            .unwrap();
        let err = client.replay_status(StatusRequest {}).await.unwrap_err();
        assert_eq!(err.code(), tonic::Code::Unauthenticated);
        let req = pedreg_proto::auth::with_token(
            tonic::Request::new(StatusRequest {}),
            Some("robot-secret"),
        )
        .unwrap();
        let st = client.replay_status(req).await.unwrap().into_inner();
        assert_eq!((st.inserted_total, st.rejected_total), (40, 1));
    });
    assert!(terminate(served).success(), "graceful shutdown");
    let markers = std::fs::read_dir(dir.path())
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .ends_with(".complete")
        })
        .count();
    assert_eq!(markers, 1, "one snapshot written on shutdown");

    // Restart: the store and its counters come back.
    let served = replay_serve(&[&base[..], &["--restore"]].concat());
    block_on(async {
        let mut client = pedreg_replay::grpc::connect_client(&served.addr, None)
            .await
            .unwrap();
        let req = pedreg_proto::auth::with_token(
            tonic::Request::new(StatusRequest {}),
            Some("actor-secret"),
        )
        .unwrap();
        let st = client.replay_status(req).await.unwrap().into_inner();
        assert_eq!(
            (
                st.size,
                st.inserted_total,
                st.rejected_total,
                st.episodes_total
            ),
            (40, 40, 1, 4)
        );
    });
    assert!(terminate(served).success());

    // A different capacity is refused by default, with a message naming it.
    let out = Command::new(REPLAY)
        .args([
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--no-shm",
            "--frame-size",
            &SIZE.to_string(),
        ])
        .args(tokens)
        .args(["--snapshot-dir", &snap, "--capacity", "500", "--restore"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("capacity") && stderr.contains("adapt"),
        "{stderr}"
    );
}
