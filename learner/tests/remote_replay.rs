//! The learner's client of an external replay against a real `ReplayStore` behind the real gRPC
//! service on 127.0.0.1, on a runtime of its own that a test can drop at once (as if the process
//! were killed).

use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use pedreg_learner::{BatchSource, DeviceBatch, RECONNECT_MAX, RemoteReplay, RemoteReplayConfig};
use pedreg_proto::auth::Tokens;
use pedreg_proto::v1::{Frame, Transition};
use pedreg_qnet::NetConfig;
use pedreg_replay::{Batch, ReplayConfig, ReplayStore, Returns};

/// Whether the learner takes `batch`: its columns agree and it becomes tensors.
fn check(batch: &Batch) {
    DeviceBatch::from_host(batch, tch::Device::Cpu).unwrap();
}

const SIZE: u32 = 36;

struct Served {
    store: Arc<ReplayStore>,
    addr: std::net::SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<JoinHandle<()>>,
}

impl Drop for Served {
    fn drop(&mut self) {
        drop(self.stop.take());
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn replay_config(frame: u32, prioritized: bool) -> ReplayConfig {
    let mut c = ReplayConfig::default();
    c.frame.size = frame;
    c.capacity = 200;
    c.min_size_to_sample = 8;
    c.prioritized = prioritized.then(pedreg_replay::Prioritized::default);
    c
}

fn serve_replay(config: ReplayConfig, addr: &str, tokens: Tokens) -> Served {
    let store = Arc::new(ReplayStore::new(config).unwrap());
    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let (served, addr) = (store.clone(), addr.to_owned());
    let thread = std::thread::spawn(move || {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap();
        runtime.block_on(async move {
            let listener = tokio::net::TcpListener::bind(addr).await.unwrap();
            addr_tx.send(listener.local_addr().unwrap()).unwrap();
            tokio::spawn(pedreg_replay::grpc::serve(
                listener,
                served,
                tokens,
                None,
                std::future::pending(),
            ));
            let _ = stopped.await;
        });
        // Connections drop without a goodbye.
        runtime.shutdown_timeout(Duration::ZERO);
    });
    Served {
        store,
        addr: addr_rx.recv_timeout(Duration::from_secs(10)).unwrap(),
        stop: Some(stop),
        thread: Some(thread),
    }
}

fn frame(size: u32, value: u8) -> Frame {
    Frame {
        channels: 3,
        height: size,
        width: size,
        data: vec![value; (3 * size * size) as usize],
    }
}

/// One episode whose frames are constant images `base + t`, action t % 4 and reward t, so a
/// sampled transition shows whether its columns stayed together.
fn fill(store: &ReplayStore, size: u32, episode: u64, steps: u32, base: u8) {
    for step in 0..steps {
        store
            .insert(Transition {
                episode,
                step,
                observation: (step == 0).then(|| frame(size, base)),
                next_observation: Some(frame(size, base + step as u8 + 1)),
                action: step % 4,
                reward: step as f32,
                done: step + 1 == steps,
                epsilon: 1.0,
                ..Default::default()
            })
            .unwrap();
    }
}

fn next_batch(remote: &RemoteReplay, within: Duration) -> Batch {
    let deadline = Instant::now() + within;
    loop {
        if let Some(b) = remote.sample(8).unwrap() {
            return b;
        }
        assert!(Instant::now() < deadline, "no batch within {within:?}");
    }
}

fn check_columns(batch: &Batch, base: u8) {
    check(batch);
    let image = (3 * SIZE * SIZE) as usize;
    for i in 0..batch.len() {
        let obs = &batch.observations[i * image..(i + 1) * image];
        let next = &batch.next_observations[i * image..(i + 1) * image];
        let t = obs[0] - base;
        assert!(obs.iter().all(|&v| v == obs[0]) && next.iter().all(|&v| v == obs[0] + 1));
        assert_eq!(
            (batch.actions[i], batch.rewards[i]),
            (u32::from(t) % 4, f32::from(t))
        );
    }
}

/// Plain text to the replay at `addr` with `token`, batches of 8 for a SIZE px network.
fn config_at(addr: &str, token: Option<String>, returns: Returns) -> RemoteReplayConfig {
    RemoteReplayConfig {
        endpoint: addr.to_owned(),
        ca_pem: None,
        token,
        batch_size: 8,
        returns,
        queue: 2,
        network: NetConfig::paper(SIZE),
    }
}

/// A plain-text client of the replay at `addr` for a SIZE px network, batches of 8.
fn remote_at(addr: &str) -> RemoteReplay {
    remote_with(addr, Returns::ONE_STEP)
}

/// [`remote_at`] asking for `returns`.
fn remote_with(addr: &str, returns: Returns) -> RemoteReplay {
    RemoteReplay::start(config_at(addr, None, returns)).unwrap()
}

/// The error that ends `remote`'s sampling, which must come before `deadline`; `accepted`
/// says what a batch arriving instead would mean.
fn first_error(remote: &RemoteReplay, deadline: Instant, accepted: &str) -> String {
    loop {
        match remote.sample(8) {
            Err(e) => return e.to_string(),
            Ok(_) => assert!(Instant::now() < deadline, "{accepted}"),
        }
    }
}

#[test]
fn a_remote_replay_samples_the_n_step_returns_the_learner_asks_for() {
    let served = serve_replay(
        replay_config(SIZE, false),
        "127.0.0.1:0",
        Tokens::disabled(),
    );
    fill(&served.store, SIZE, 0, 20, 10);
    let returns = Returns {
        steps: 3,
        gamma: 0.5,
    };
    let addr = served.addr.to_string();
    let remote = remote_with(&addr, returns);
    let image = (3 * SIZE * SIZE) as usize;
    for _ in 0..4 {
        let batch = next_batch(&remote, Duration::from_secs(20));
        check(&batch);
        for i in 0..batch.len() {
            // Step t of 20 (rewards t) sums k = min(3, 20 − t) steps and ends at x_{t+k}.
            let t = u32::from(batch.observations[i * image] - 10);
            let k = 3.min(20 - t);
            let reward: f32 = (0..k).map(|j| 0.5f32.powi(j as i32) * (t + j) as f32).sum();
            assert_eq!(batch.steps[i], k, "step {t}");
            assert_eq!(batch.rewards[i], reward, "step {t}");
            assert_eq!(batch.dones[i], t + k == 20, "step {t}");
            assert_eq!(u32::from(batch.next_observations[i * image] - 10), t + k);
        }
    }

    // The replay refuses a return the learner should never ask for, and says why.
    let too_long = Returns {
        steps: 65,
        gamma: 0.5,
    };
    let remote = remote_with(&addr, too_long);
    let deadline = Instant::now() + Duration::from_secs(20);
    let err = first_error(&remote, deadline, "65-step returns were sampled");
    assert!(err.contains("return_steps 65"), "{err}");
}

#[test]
fn a_remote_replay_samples_whole_batches_and_sends_priorities_back() {
    let served = serve_replay(replay_config(SIZE, true), "127.0.0.1:0", Tokens::disabled());
    fill(&served.store, SIZE, 0, 20, 10);
    let remote = remote_at(&served.addr.to_string());
    let batch = next_batch(&remote, Duration::from_secs(20));
    assert_eq!(batch.len(), 8);
    check_columns(&batch, 10);
    assert!(remote.prioritized(), "the replay is prioritized");
    remote.update_priorities(&batch.keys, &[2.0; 8]).unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    // Distinct keys of the batch are what the store reports as updated.
    while remote.priority_counts().0 < 8 {
        assert!(Instant::now() < deadline, "{:?}", remote.priority_counts());
        std::thread::sleep(Duration::from_millis(20));
    }
    while remote.stats().is_none_or(|s| s.inserted_total != 20) {
        assert!(Instant::now() < deadline, "no replay counts");
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(remote.len(), 20);
    assert!(
        remote.sample(4).is_err(),
        "the stream's batch size is fixed"
    );
    assert!(remote.update_priorities(&[1], &[]).is_err());
}

#[test]
fn a_remote_replay_waits_through_a_restart_and_samples_the_new_one() {
    let first = serve_replay(
        replay_config(SIZE, false),
        "127.0.0.1:0",
        Tokens::disabled(),
    );
    let addr = first.addr;
    fill(&first.store, SIZE, 0, 20, 10);
    let remote = remote_at(&addr.to_string());
    check_columns(&next_batch(&remote, Duration::from_secs(20)), 10);
    assert!(!remote.prioritized());
    drop(first);
    // While it is away: no batch (after the few already queued), and no error.
    let away = Instant::now();
    let mut empty = 0;
    while away.elapsed() < Duration::from_secs(1) {
        if remote.sample(8).unwrap().is_none() {
            empty += 1;
        }
    }
    assert!(empty > 0, "batches kept coming from a stopped replay");
    let second = serve_replay(
        replay_config(SIZE, false),
        &addr.to_string(),
        Tokens::disabled(),
    );
    fill(&second.store, SIZE, 0, 20, 100);
    // The new store's frames (base 100) prove the stream was reopened, within the backoff.
    let deadline = Instant::now() + RECONNECT_MAX * 3;
    loop {
        let batch = next_batch(&remote, Duration::from_secs(20));
        if batch.observations[0] >= 100 {
            check_columns(&batch, 100);
            break;
        }
        assert!(Instant::now() < deadline, "still sampling the old replay");
    }
}

#[test]
fn a_remote_replay_refuses_frames_the_network_cannot_take_and_wrong_tokens() {
    let served = serve_replay(replay_config(40, false), "127.0.0.1:0", Tokens::disabled());
    fill(&served.store, 40, 0, 20, 10);
    let remote = remote_at(&served.addr.to_string());
    let deadline = Instant::now() + Duration::from_secs(20);
    let err = first_error(&remote, deadline, "a 40 px batch was accepted");
    assert!(
        err.contains("3x40x40") && err.contains("--frame-size 36"),
        "{err}"
    );

    let guarded = serve_replay(
        replay_config(SIZE, false),
        "127.0.0.1:0",
        Tokens::new("actor-tok", "robot-tok").unwrap(),
    );
    let robot = config_at(
        &guarded.addr.to_string(),
        Some("robot-tok".into()),
        Returns::ONE_STEP,
    );
    let remote = RemoteReplay::start(robot).unwrap();
    let err = first_error(&remote, deadline, "a robot token sampled");
    assert!(err.contains("external_token"), "{err}");
}
