//! `learner serve` and `actor --count 2` on loopback, over shared memory and over gRPC: the
//! learner sees transitions from both actors, makes updates, publishes rising weights versions,
//! and the actors act with newer ones. Then the failure cases: an actor killed with SIGKILL is
//! replaced (going on after its episode), and a restarted learner gets its actors back. And the pilot's demonstrations reach
//! the learner tagged, and shaped rewards its replay.

use pedreg_proto::v1::LearnerStatus;
use pedreg_tests::{
    Process, binary, free_port, learner_status, log_tail, tiny_learner_args, wait_for,
};
use std::path::Path;
use std::time::Duration;

const DEADLINE: Duration = Duration::from_secs(150);

/// A learner small enough to train within seconds on two cores.
fn start_learner(
    name: &str,
    port: u16,
    run_dir: &Path,
    shm_service: &str,
    extra: &[&str],
) -> Process {
    let listen = format!("127.0.0.1:{port}");
    let dir = run_dir.to_str().unwrap().to_string();
    let shm = format!("replay_source.shm_service={shm_service}");
    let mut args = tiny_learner_args(&listen, &dir);
    args.extend(["--insecure-no-auth", "--set", &shm].map(String::from));
    args.extend(extra.iter().map(|a| a.to_string()));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    Process::start(
        name,
        &binary("pedreg-learner", "learner"),
        &args,
        &[("RUST_LOG", "info")],
        run_dir,
    )
}

fn start_actors(
    name: &str,
    port: u16,
    transport: &str,
    shm_service: &str,
    log_dir: &Path,
    extra: &[&str],
) -> Process {
    let learner = format!("127.0.0.1:{port}");
    let transport = format!("--transport={transport}");
    let shm = format!("--shm-service={shm_service}");
    let mut args = vec![
        "--count",
        "2",
        "--learner",
        &learner,
        &transport,
        &shm,
        "--seconds",
        "20",
        "--hang-timeout-s",
        "30",
    ];
    args.extend(extra);
    Process::start(
        name,
        &binary("pedreg-actor", "actor"),
        &args,
        &[("RUST_LOG", "info")],
        log_dir,
    )
}

/// Transitions from each actor id, per the learner's replay.
fn per_actor(status: &LearnerStatus) -> Vec<(u32, u64, u64)> {
    let mut actors: Vec<(u32, u64, u64)> = status
        .replay
        .as_ref()
        .map(|r| {
            r.actors
                .iter()
                .map(|a| (a.actor_id, a.transitions, a.last_weights_version))
                .collect()
        })
        .unwrap_or_default();
    actors.sort();
    actors
}

fn both_actors_train(transport: &str) {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let shm = format!("pedreg-test-{}-{transport}", std::process::id());
    let _learner = start_learner("learner", port, dir.path(), &shm, &[]);
    let _actors = start_actors("actors", port, transport, &shm, dir.path(), &[]);
    let context = || {
        format!(
            "{}\n---\n{}",
            log_tail(dir.path(), "learner", 15),
            log_tail(dir.path(), "actors", 15)
        )
    };

    let first = wait_for(DEADLINE, "transitions from both actors and updates", || {
        let s = learner_status(port)?;
        let actors = per_actor(&s);
        (actors.len() == 2 && actors.iter().all(|a| a.1 > 0) && s.updates > 0 && s.main_version > 0)
            .then_some(s)
    });
    let later = wait_for(
        DEADLINE,
        "weights versions rising and actors on a newer version",
        || {
            let s = learner_status(port)?;
            let newer = per_actor(&s).iter().all(|a| a.2 > 0);
            (s.main_version > first.main_version && newer).then_some(s)
        },
    );
    assert!(later.updates > first.updates, "{}", context());
    // The rate limiter keeps the tiny replay from being sampled thousands of times per insert,
    // which drove this configuration's Q to about 1e10 when it was off.
    assert!(
        later.mean_q.is_finite() && later.mean_q.abs() < 1e3,
        "mean Q {} diverged\n{}",
        later.mean_q,
        context()
    );
    assert_eq!(
        per_actor(&later).iter().map(|a| a.0).collect::<Vec<_>>(),
        [0, 1]
    );
}

#[test]
fn actors_feed_the_learner_over_shared_memory() {
    both_actors_train("shm");
}

#[test]
fn actors_feed_the_learner_over_grpc() {
    both_actors_train("grpc");
}

/// Demonstrations: with every episode of a mapped ratio the pilot's (`--pilot-share 1`) and a map
/// for 2:1 only, the 2:1 episodes reach the learner's metrics tagged `piloted`, and the others
/// untagged; the pilot's moves reach its batches marked as demonstrations, which the margin loss
/// (`train.demonstration_loss`) trains on. Ape-X's ε (0.4 and about 0.0007 for two actors) lets
/// the pilot move: under the paper's schedule every early move is random.
#[test]
fn the_pilots_episodes_reach_the_learner_tagged() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let shm = format!("pedreg-test-{}-pilot", std::process::id());
    let margin = ["--set", "train.demonstration_loss=1.0"];
    let _learner = start_learner("learner", port, dir.path(), &shm, &margin);
    let map = format!(
        "--pilot-map=2:1={}/../docs/hri/2-1/map.csv",
        env!("CARGO_MANIFEST_DIR")
    );
    let pilot = ["--pilot-share=1", map.as_str(), "--exploration=ape-x"];
    let _actors = start_actors("actors", port, "shm", &shm, dir.path(), &pilot);
    let metrics = dir.path().join("metrics.jsonl");
    let episodes = wait_for(DEADLINE, "a piloted and a network episode reported", || {
        let episodes = records(&metrics, "episode");
        let piloted = |v: &&serde_json::Value| v["piloted"] == true;
        let both = episodes.iter().any(|v| piloted(&v)) && !episodes.iter().all(|v| piloted(&v));
        both.then_some(episodes)
    });
    for e in &episodes {
        assert_eq!(e["piloted"] == true, e["ratio"] == "2:1", "{e}");
    }
    let update = wait_for(DEADLINE, "a batch with demonstrations", || {
        records(&metrics, "update")
            .into_iter()
            .find(|u| u["demonstration_share"].as_f64().is_some_and(|s| s > 0.0))
    });
    let (share, loss) = (
        update["demonstration_share"].as_f64().unwrap(),
        update["loss"].as_f64().unwrap(),
    );
    assert!(share <= 1.0 && loss.is_finite(), "{update}");
}

/// Case-3-like episodes: with `--switch-share 1` every episode's ratio switches once, in the
/// episode's middle half (5–15 s of 20), to another ratio, and its record in the learner's
/// metrics says to which and when; with `--paper-start-share 1` every episode's robot starts
/// within 0.4 m (two grid cells each way) of one of the paper's starts, and its record says where.
/// With `--first-episode 300` the episodes are numbered from 300, past the paper's ε schedule's
/// decay (250 and 500 epochs of the fleet, two epochs per episode here), so ε is its final 0.1.
#[test]
fn switched_episodes_reach_the_learner_with_their_switch_and_start() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let shm = format!("pedreg-test-{}-switch", std::process::id());
    let _learner = start_learner("learner", port, dir.path(), &shm, &[]);
    let switch = [
        "--switch-share=1",
        "--paper-start-share=1",
        "--first-episode=300",
    ];
    let _actors = start_actors("actors", port, "shm", &shm, dir.path(), &switch);
    let metrics = dir.path().join("metrics.jsonl");
    let episodes = wait_for(DEADLINE, "two episodes reported", || {
        let episodes = records(&metrics, "episode");
        (episodes.len() >= 2).then_some(episodes)
    });
    for e in &episodes {
        assert!(e["episode"].as_u64().is_some_and(|n| n >= 300), "{e}");
        let epsilon = e["epsilon"].as_f64().unwrap();
        assert!((epsilon - 0.1).abs() < 1e-6, "{e}");
        let switch = e["switch"]
            .as_str()
            .unwrap_or_else(|| panic!("no switch: {e}"));
        let (to, at) = switch.split_once(" at ").unwrap();
        assert_ne!(Some(to), e["ratio"].as_str(), "{e}");
        let at: u32 = at.trim_end_matches(" s").parse().unwrap();
        assert!((5..=15).contains(&at), "{e}");
        let start = e["robot_start"]
            .as_array()
            .unwrap_or_else(|| panic!("no robot start: {e}"));
        let (x, y) = (start[0].as_f64().unwrap(), start[1].as_f64().unwrap());
        // The paper's starts, (0.4, 2) m and (3.4, 7.4) m; the records round to the millimetre.
        let near = |(px, py): (f64, f64)| (x - px).abs() <= 0.401 && (y - py).abs() <= 0.401;
        assert!(near((0.4, 2.0)) || near((3.4, 7.4)), "{e}");
    }
}

/// Reward shaping reaches the replay: with `--shaping 100 --shaping-potential moves` by a map for
/// every training ratio (the 2:1 map for each, so that every episode is shaped), each move's
/// reward gains about ±155 (100 × the map's best gain, 1.57 persons/s, per move toward or away
/// from its best pair), so the rewards sampled from the learner's replay include some below −50,
/// which a smoothed outflow never is.
#[test]
fn shaped_rewards_reach_the_replay() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let shm = format!("pedreg-test-{}-shaping", std::process::id());
    let _learner = start_learner("learner", port, dir.path(), &shm, &[]);
    let map = format!("{}/../docs/hri/2-1/map.csv", env!("CARGO_MANIFEST_DIR"));
    let mut args: Vec<String> = pedreg_sim::Ratio::TRAINING
        .iter()
        .map(|r| format!("--pilot-map={r}={map}"))
        .collect();
    args.extend(["--shaping=100", "--shaping-potential=moves"].map(String::from));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let _actors = start_actors("actors", port, "shm", &shm, dir.path(), &args);
    let rewards = wait_for(DEADLINE, "a sampled batch with a shaped reward", || {
        sampled_rewards(port).filter(|rewards| rewards.iter().any(|&r| r < -50.0))
    });
    assert!(rewards.iter().all(|r| r.is_finite()), "{rewards:?}");
}

/// The rewards of a batch of 32 one-step transitions sampled from the replay of the learner on
/// loopback `port`; `None` while it does not answer or cannot sample yet.
fn sampled_rewards(port: u16) -> Option<Vec<f32>> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("a tokio runtime");
    runtime.block_on(async {
        let address = format!("127.0.0.1:{port}");
        let channel = pedreg_proto::client::connect(&address).await.ok()?;
        let mut client = pedreg_proto::client::replay_client(channel);
        let request = pedreg_proto::v1::SampleRequest {
            batch_size: 32,
            max_batches: 1,
            return_steps: 0,
            gamma: 0.0,
        };
        let batch = tokio::time::timeout(Duration::from_secs(10), async {
            client
                .sample(request)
                .await
                .ok()?
                .into_inner()
                .message()
                .await
                .ok()?
        })
        .await
        .ok()??;
        Some(batch.transitions.iter().map(|t| t.reward).collect())
    })
}

/// The records of `event` in a learner's metrics.jsonl so far (none before it exists).
fn records(metrics: &std::path::Path, event: &str) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(metrics).unwrap_or_default();
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["event"] == event)
        .collect()
}

/// Every process: its pid, its parent's pid and its command line (arguments joined by spaces).
fn processes() -> Vec<(u32, Option<u32>, String)> {
    std::fs::read_dir("/proc")
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
        .map(|pid| {
            let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
            let parent = stat
                .rsplit(')')
                .next()
                .and_then(|r| r.split_whitespace().nth(1))
                .and_then(|p| p.parse::<u32>().ok());
            let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
            (
                pid,
                parent,
                String::from_utf8_lossy(&cmdline).replace('\0', " "),
            )
        })
        .collect()
}

/// Pids of the supervisor's worker processes for actor `index`.
fn worker_pids(supervisor: u32, index: u32) -> Vec<u32> {
    let needle = format!("--index={index}");
    processes()
        .into_iter()
        .filter(|(_, parent, cmdline)| {
            *parent == Some(supervisor) && cmdline.contains(" worker ") && cmdline.contains(&needle)
        })
        .map(|(pid, _, _)| pid)
        .collect()
}

/// Worker processes still running with `shm_service` on their command line, whoever their
/// parent is now.
fn workers_of(shm_service: &str) -> Vec<u32> {
    let needle = format!("--shm-service={shm_service}");
    processes()
        .into_iter()
        .filter(|(_, _, cmdline)| cmdline.contains(" worker ") && cmdline.contains(&needle))
        .map(|(pid, _, _)| pid)
        .collect()
}

fn transitions_of(port: u16, actor: u32) -> Option<u64> {
    per_actor(&learner_status(port)?)
        .into_iter()
        .find(|a| a.0 == actor)
        .map(|a| a.1)
}

#[test]
fn a_killed_actor_is_replaced_and_a_restarted_learner_gets_its_actors_back() {
    killed_and_restarted("grpc");
}

#[test]
fn over_shared_memory_a_killed_actor_is_replaced_and_a_restarted_learner_gets_its_actors_back() {
    killed_and_restarted("shm");
}

fn killed_and_restarted(transport: &str) {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let shm = format!("pedreg-test-{}-restart-{transport}", std::process::id());
    let mut learner = start_learner("learner", port, dir.path(), &shm, &[]);
    let actors = start_actors("actors", port, transport, &shm, dir.path(), &[]);
    wait_for(DEADLINE, "both actors streaming", || {
        let s = learner_status(port)?;
        (per_actor(&s).iter().filter(|a| a.1 > 0).count() == 2).then_some(())
    });

    // SIGKILL one actor process: the supervisor replaces it and its count keeps rising.
    let victims = worker_pids(actors.id(), 0);
    assert_eq!(victims.len(), 1, "one worker process for actor 0");
    let before = transitions_of(port, 0).unwrap();
    // SAFETY: kill(2) on a process this test found as a child of its own supervisor.
    unsafe { libc::kill(victims[0] as libc::pid_t, libc::SIGKILL) };
    let replacement = wait_for(Duration::from_secs(30), "a replacement actor 0", || {
        let pids = worker_pids(actors.id(), 0);
        (pids.len() == 1 && pids[0] != victims[0]).then(|| pids[0])
    });
    wait_for(DEADLINE, "the replacement streaming", || {
        (transitions_of(port, 0)? > before).then_some(())
    });
    assert_ne!(replacement, victims[0]);
    // It goes on after the killed worker's episode instead of replaying its ε and crowds.
    let command = processes()
        .into_iter()
        .find(|p| p.0 == replacement)
        .map(|p| p.2)
        .unwrap_or_default();
    let first = command
        .split(' ')
        .find_map(|a| a.strip_prefix("--first-episode="))
        .and_then(|n| n.parse::<u64>().ok());
    assert!(first.is_some_and(|n| n >= 1), "{command}");

    // Restart the learner on the same port: the actors reconnect and stream to the new one.
    assert!(
        learner.terminate(Duration::from_secs(30)).is_some(),
        "learner stops on SIGTERM"
    );
    drop(learner);
    learner = start_learner("learner-2", port, dir.path(), &shm, &["--resume"]);
    wait_for(
        DEADLINE,
        "both actors back on the restarted learner",
        || {
            let s = learner_status(port)?;
            (per_actor(&s).iter().filter(|a| a.1 > 0).count() == 2).then_some(())
        },
    );

    // With the learner gone for good and the supervisor killed, no worker outlives them: the
    // kernel's SIGTERM reaches workers that wait for the lost replay, and their last flush
    // gives up after pedreg_replay::SINK_FLUSH_LIMIT (30 s).
    drop(learner);
    drop(actors);
    let limit = Duration::from_secs(45);
    let started = std::time::Instant::now();
    while !workers_of(&shm).is_empty() && started.elapsed() < limit {
        std::thread::sleep(Duration::from_millis(200));
    }
    let left = workers_of(&shm);
    for pid in &left {
        // SAFETY: kill(2) on a worker this test started, so that a failure leaks nothing.
        unsafe { libc::kill(*pid as libc::pid_t, libc::SIGKILL) };
    }
    assert!(
        left.is_empty(),
        "workers {left:?} outlived their supervisor by {limit:?}"
    );
}
