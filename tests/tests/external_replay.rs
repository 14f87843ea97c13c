//! `learner serve` sampling from a separate `replay serve` on loopback: the learner trains on the
//! replay's transitions, publishes rising weights versions, shows the replay's counts in its
//! status, and forwards inserts sent to it on to the replay. Then the failure case: the replay is
//! killed and started again on the same port, and the learner keeps running and trains on.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use pedreg_proto::v1::{LearnerStatus, ReplayStats, StatusRequest};
use pedreg_tests::{
    Process, binary, free_port, learner_status, log_tail, strip_ansi, tiny_learner_args,
    wait_for_with,
};

const DEADLINE: Duration = Duration::from_secs(150);
const SIZE: &str = "36";
/// Differs from the learner's own (unused) `replay.capacity`, so the status shows whose it is.
const REPLAY_CAPACITY: u64 = 1500;

fn start_replay(name: &str, port: u16, dir: &Path) -> Process {
    let listen = format!("127.0.0.1:{port}");
    let capacity = REPLAY_CAPACITY.to_string();
    let replay = Process::start(
        name,
        &binary("pedreg-replay", "replay"),
        &[
            "serve",
            "--listen",
            &listen,
            "--insecure-no-auth",
            "--no-shm",
            "--frame-size",
            SIZE,
            "--capacity",
            &capacity,
            "--min-size-to-sample",
            "32",
        ],
        &[("RUST_LOG", "info")],
        dir,
    );
    wait_for_with(
        Duration::from_secs(60),
        "replay serve to listen",
        || log_tail(dir, name, 20),
        || {
            log_tail(dir, name, 50)
                .contains("replay listening on")
                .then_some(())
        },
    );
    replay
}

/// Sends `envs × episodes × steps` synthetic transitions (and one report per episode) over gRPC
/// to `port`; the producer checks the service's count of what it accepted.
fn produce(port: u16, actor: u32, episodes: u32, steps: u32) {
    let output = Command::new(binary("pedreg-replay", "replay-test-producer"))
        .args(["--transport", "grpc", "--size", SIZE, "--envs", "2"])
        .arg(format!("--endpoint=127.0.0.1:{port}"))
        .arg(format!("--actor-id={actor}"))
        .arg(format!("--episodes={episodes}"))
        .arg(format!("--steps={steps}"))
        .output()
        .expect("the producer runs");
    assert!(
        output.status.success(),
        "producer to port {port} failed:\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
}

fn start_learner(port: u16, dir: &Path, replay: &[&str]) -> Process {
    let listen = format!("127.0.0.1:{port}");
    let run = dir.join("run").to_str().unwrap().to_string();
    let mut args = tiny_learner_args(&listen, &run);
    args.push("--insecure-no-auth".into());
    args.extend(replay.iter().map(|a| a.to_string()));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    Process::start(
        "learner",
        &binary("pedreg-learner", "learner"),
        &args,
        &[("RUST_LOG", "info")],
        dir,
    )
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

/// The Replay service's status on `port` (the replay itself, or the learner forwarding to it).
fn replay_status(port: u16) -> Result<ReplayStats, String> {
    runtime().block_on(async {
        let channel = pedreg_proto::client::connect(&format!("127.0.0.1:{port}"))
            .await
            .map_err(|e| format!("{e:?}"))?;
        pedreg_proto::v1::replay_client::ReplayClient::new(channel)
            .replay_status(StatusRequest {})
            .await
            .map(|r| r.into_inner())
            .map_err(|s| s.to_string())
    })
}

fn replay_of(s: &LearnerStatus) -> ReplayStats {
    s.replay.clone().unwrap_or_default()
}

fn learner_log(dir: &Path) -> String {
    strip_ansi(&std::fs::read_to_string(dir.join("learner.log")).unwrap_or_default())
}

#[test]
fn the_learner_trains_from_an_external_replay_and_forwards_inserts_to_it() {
    let dir = tempfile::tempdir().unwrap();
    let (replay_port, learner_port) = (free_port(), free_port());
    let _replay = start_replay("replay", replay_port, dir.path());
    produce(replay_port, 0, 3, 20);
    let external = format!("replay_source.external=http://127.0.0.1:{replay_port}");
    let mut learner = start_learner(learner_port, dir.path(), &["--set", &external]);
    let context = || {
        format!(
            "{}\n---\n{}",
            log_tail(dir.path(), "learner", 20),
            log_tail(dir.path(), "replay", 10)
        )
    };

    let first = wait_for_with(
        DEADLINE,
        "updates from the external replay",
        context,
        || {
            let s = learner_status(learner_port)?;
            (s.updates >= 10 && s.main_version > 0).then_some(s)
        },
    );
    // The learner's status shows the replay's own counts: its capacity, what the producer sent.
    let replay = replay_of(&first);
    assert_eq!(
        (replay.capacity, replay.inserted_total, replay.size),
        (REPLAY_CAPACITY, 120, 120),
        "{}",
        context()
    );
    let later = wait_for_with(DEADLINE, "weights versions rising", context, || {
        let s = learner_status(learner_port)?;
        (s.main_version > first.main_version && replay_of(&s).sampled_total > 0).then_some(s)
    });
    assert!(later.updates > first.updates);

    // An actor that sends to the learner reaches the replay through it, episode reports
    // included (the learner counts those for its training curve).
    produce(learner_port, 1, 1, 10);
    let direct = replay_status(replay_port).unwrap();
    assert_eq!(direct.inserted_total, 140, "{}", context());
    assert!(
        direct
            .actors
            .iter()
            .any(|a| a.actor_id == 1 && a.transitions == 20)
    );
    let forwarded = replay_status(learner_port).unwrap();
    assert_eq!(
        (forwarded.inserted_total, forwarded.capacity),
        (140, REPLAY_CAPACITY)
    );
    wait_for_with(DEADLINE, "forwarded episode reports", context, || {
        (learner_status(learner_port)?.episodes == 2).then_some(())
    });

    // A clean stop; the checkpoint has no replay in it (the replay keeps its own).
    let exit = learner
        .terminate(Duration::from_secs(60))
        .expect("learner stops");
    assert!(exit.success(), "{}", context());
    let checkpoints: Vec<_> = std::fs::read_dir(dir.path().join("run/checkpoints"))
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    assert!(!checkpoints.is_empty());
    assert!(checkpoints.iter().all(|c| !c.join("replay").exists()));
    assert!(learner_log(dir.path()).contains("connected to the external replay"));
}

#[test]
fn the_learner_waits_for_a_restarted_external_replay_and_trains_on() {
    let dir = tempfile::tempdir().unwrap();
    let (replay_port, learner_port) = (free_port(), free_port());
    let replay = start_replay("replay", replay_port, dir.path());
    produce(replay_port, 0, 3, 20);
    let address = format!("127.0.0.1:{replay_port}");
    let mut learner = start_learner(learner_port, dir.path(), &["--replay", &address]);
    let context = || {
        format!(
            "{}\n---\n{}",
            log_tail(dir.path(), "learner", 20),
            log_tail(dir.path(), "replay-again", 10)
        )
    };
    wait_for_with(
        DEADLINE,
        "updates from the external replay",
        context,
        || (learner_status(learner_port)?.updates > 0).then_some(()),
    );

    // Killed (SIGKILL): the learner says so, keeps serving, and updates stop for want of data.
    drop(replay);
    wait_for_with(DEADLINE, "the outage in the learner's log", context, || {
        learner_log(dir.path())
            .contains("external replay unreachable")
            .then_some(())
    });
    std::thread::sleep(Duration::from_secs(2));
    learner.assert_running(context);
    let during =
        learner_status(learner_port).expect("the learner answers while the replay is away");
    let forwarded = replay_status(learner_port).unwrap_err();
    assert!(forwarded.contains(&address), "{forwarded}");

    // Started again (empty) on the same port and fed less than before (80 transitions, so its
    // counts tell it from the first): the learner reconnects and trains on.
    let _replay = start_replay("replay-again", replay_port, dir.path());
    produce(replay_port, 0, 2, 20);
    let after = wait_for_with(DEADLINE, "updates after the restart", context, || {
        let s = learner_status(learner_port)?;
        let fresh = replay_of(&s).inserted_total == 80 && replay_of(&s).sampled_total > 0;
        (fresh && s.updates > during.updates + 10).then_some(s)
    });
    assert!(after.main_version > during.main_version);
    assert!(learner_log(dir.path()).contains("external replay reachable again"));
    assert!(learner.try_wait().is_none());
    let exit = learner
        .terminate(Duration::from_secs(60))
        .expect("learner stops");
    assert!(exit.success(), "{}", context());
}
