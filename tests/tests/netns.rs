//! Several hosts over gRPC, for real: the test hosts are Linux network namespaces on this machine,
//! each with an `eth0` veth plugged into a bridge in a "switch" namespace (addresses in
//! 10.231.0.0/24, which exist inside these namespaces only; the root namespace is not touched).
//!
//! `learner serve` runs in one namespace, `actor --count 2 --transport grpc` in two others (actor
//! ids 0–1 and 2–3, through `--first-index`), `deploy run` in a fourth. The test checks that
//! transitions from both actor hosts arrive and newer weights reach them, that a robot fetches
//! weights with the read-only token and is refused (UNAUTHENTICATED) without it, then pulls one
//! actor host's cable (its switch port goes down) for 30 s and plugs it back: that host's actors
//! reconnect their weights subscriptions and resume streaming (their insert sinks resend what
//! was not acknowledged), the learner never stops, and the learner's counts show that nothing
//! was lost, duplicated or corrupted (no item refused, `inserted_total` the sum of the per-actor
//! counts, and each actor's own count of what it delivered exactly equal to the learner's).
//!
//! Network namespaces need root and iproute2's `ip`. Where they cannot be made the tests print
//! `SKIPPED: <reason>` on stderr and pass; with `PEDREG_REQUIRE_NETNS=1` they fail instead.
//!
//! The benchmark (transitions/s across the veth with 1, 2 and 4 actor hosts) runs only when asked:
//! `PEDREG_NETNS_BENCH=1 cargo test -p pedreg-tests --test netns -- --nocapture bench`.

use pedreg_proto::auth::with_token;
use pedreg_proto::v1::replay_client::ReplayClient;
use pedreg_proto::v1::{InsertRequest, LearnerStatus, StatusRequest};
use pedreg_tests::{
    Process, binary, learner_args_at_size, log_tail, robot_run_args, strip_ansi, wait_for_with,
};
use std::collections::BTreeMap;
use std::io::Write;
use std::os::fd::AsRawFd;
use std::path::Path;
use std::process::{Command, ExitStatus};
use std::time::{Duration, Instant};
use tonic::{Code, Request, Status};

const SUBNET: &str = "10.231.0";
const PORT: u16 = 50051;
const ACTOR_TOKEN: &str = "netns-test-actor-token";
const ROBOT_TOKEN: &str = "netns-test-robot-token";
/// How long the cut actor host stays unplugged, in two parts: the first lets what was already
/// in flight land, over the second nothing may arrive from it.
const CUT_SETTLE: Duration = Duration::from_secs(3);
/// Seconds of the second part; `PEDREG_NETNS_CUT_S` overrides it. 30 s in all outlasts the
/// clients' HTTP/2 keepalive (a ping every 10 s, 10 s to answer), so the cut host's weights
/// subscriptions and insert streams break: the subscriptions reconnect, the insert sinks
/// reconnect and resend what was not acknowledged.
const CUT_HOLD_S: u64 = 27;
/// A cut at least this long must have made the cut host's actors reconnect their subscriptions.
const CUT_BREAKS_KEEPALIVE: Duration = Duration::from_secs(25);

/// A line on the test's real stderr, past the test harness's capture, so CI's log shows it.
fn say(line: &str) {
    let _ = writeln!(std::io::stderr(), "netns: {line}");
}

/// Runs `ip ARGS`; its stdout, or a message with its stderr.
fn ip(args: &[&str]) -> Result<String, String> {
    let out = Command::new("ip").args(args).output().map_err(|e| {
        format!(
            "cannot run `ip {}`: {e} (iproute2's `ip` is needed)",
            args.join(" ")
        )
    })?;
    if out.status.success() {
        Ok(String::from_utf8_lossy(&out.stdout).into_owned())
    } else {
        Err(format!(
            "`ip {}` failed ({}): {}",
            args.join(" "),
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// One test host: a network namespace whose `eth0` is plugged into the switch at `port`.
struct Host {
    ns: String,
    addr: String,
    port: String,
}

/// The test network: a namespace holding bridge `br0` (the switch) and the hosts plugged into it.
/// Dropping it (also on a panic) kills whatever still runs in its namespaces and deletes them,
/// which deletes the veths with them.
struct Net {
    prefix: String,
    switch: String,
    namespaces: Vec<String>,
}

impl Net {
    /// Unique names per process and `tag`, so parallel tests and runs never meet.
    fn create(tag: &str) -> Result<Self, String> {
        let prefix = format!("pedreg-{}-{tag}", std::process::id());
        let mut net = Net {
            switch: format!("{prefix}-sw"),
            prefix,
            namespaces: Vec::new(),
        };
        ip(&["netns", "add", &net.switch])?;
        net.namespaces.push(net.switch.clone());
        let sw = net.switch.clone();
        ip(&["-n", &sw, "link", "add", "br0", "type", "bridge"])?;
        ip(&["-n", &sw, "link", "set", "br0", "up"])?;
        Ok(net)
    }

    /// A new host `name` at 10.231.0.`octet`, on the switch's port `p<octet>`.
    fn add_host(&mut self, name: &str, octet: u8) -> Result<Host, String> {
        let ns = format!("{}-{name}", self.prefix);
        ip(&["netns", "add", &ns])?;
        self.namespaces.push(ns.clone());
        let port = format!("p{octet}");
        let sw = self.switch.as_str();
        // Both ends are created inside their namespaces: no name ever appears in the root one.
        ip(&[
            "link", "add", "eth0", "netns", &ns, "type", "veth", "peer", "name", &port, "netns", sw,
        ])?;
        ip(&["-n", sw, "link", "set", &port, "master", "br0"])?;
        ip(&["-n", sw, "link", "set", &port, "up"])?;
        let addr = format!("{SUBNET}.{octet}");
        ip(&[
            "-n",
            &ns,
            "addr",
            "add",
            &format!("{addr}/24"),
            "dev",
            "eth0",
        ])?;
        ip(&["-n", &ns, "link", "set", "eth0", "up"])?;
        ip(&["-n", &ns, "link", "set", "lo", "up"])?;
        Ok(Host { ns, addr, port })
    }

    /// Plugs `host`'s cable in or pulls it out (its switch port up or down).
    fn set_link(&self, host: &Host, up: bool) {
        let state = if up { "up" } else { "down" };
        ip(&["-n", &self.switch, "link", "set", &host.port, state])
            .unwrap_or_else(|e| panic!("{e}"));
    }

    /// Bytes the switch has received from `host` (what the host sent over its link).
    fn rx_bytes(&self, host: &Host) -> u64 {
        let text = ip(&["-n", &self.switch, "-s", "link", "show", "dev", &host.port])
            .unwrap_or_else(|e| panic!("{e}"));
        let mut lines = text.lines().map(str::trim);
        lines
            .find(|l| l.starts_with("RX:"))
            .and_then(|_| lines.next())
            .and_then(|l| l.split_whitespace().next())
            .and_then(|b| b.parse().ok())
            .unwrap_or_else(|| panic!("no RX bytes in `ip -s link show`:\n{text}"))
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        let mut killed = false;
        for ns in &self.namespaces {
            for pid in ip(&["netns", "pids", ns])
                .unwrap_or_default()
                .split_whitespace()
                .filter_map(|p| p.parse::<libc::pid_t>().ok())
            {
                // SAFETY: kill(2) of a process inside a namespace this test created.
                unsafe { libc::kill(pid, libc::SIGKILL) };
                killed = true;
            }
        }
        if killed {
            std::thread::sleep(Duration::from_millis(300));
        }
        for ns in self.namespaces.iter().rev() {
            if let Err(e) = ip(&["netns", "delete", ns]) {
                say(&format!("cleaning up: {e}"));
            }
        }
    }
}

/// The network, or `None` after saying `SKIPPED: <reason>` where namespaces cannot be made.
fn network(test: &str, tag: &str) -> Option<Net> {
    // SAFETY: geteuid(2) has no preconditions.
    let reason = if unsafe { libc::geteuid() } != 0 {
        "not running as root (network namespaces need CAP_SYS_ADMIN)".to_string()
    } else {
        match Net::create(tag) {
            Ok(net) => return Some(net),
            Err(e) => e,
        }
    };
    if std::env::var_os("PEDREG_REQUIRE_NETNS").is_some_and(|v| v != "0") {
        panic!(
            "{test}: PEDREG_REQUIRE_NETNS is set but network namespaces cannot be made: {reason}"
        );
    }
    say(&format!(
        "SKIPPED: {test}: cannot make network namespaces: {reason}"
    ));
    None
}

/// Runs `f` on a thread that has entered namespace `ns`: every socket it opens lives there.
fn in_netns<T: Send + 'static>(ns: &str, f: impl FnOnce() -> T + Send + 'static) -> T {
    let path = format!("/run/netns/{ns}");
    std::thread::spawn(move || {
        let file = std::fs::File::open(&path).unwrap_or_else(|e| panic!("open {path}: {e}"));
        // SAFETY: setns(2) moves only this new thread, with a namespace file held open.
        let rc = unsafe { libc::setns(file.as_raw_fd(), libc::CLONE_NEWNET) };
        assert_eq!(rc, 0, "setns {path}: {}", std::io::Error::last_os_error());
        f()
    })
    .join()
    .unwrap_or_else(|e| std::panic::resume_unwind(e))
}

/// One call from host `from` to the learner at `learner`, bounded by 10 s.
fn call<T: Send + 'static, F>(
    from: &Host,
    learner: &str,
    body: impl FnOnce(tonic::transport::Channel) -> F + Send + 'static,
) -> Result<T, Status>
where
    F: std::future::Future<Output = Result<T, Status>>,
{
    let learner = learner.to_string();
    in_netns(&from.ns, move || {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("runtime");
        runtime.block_on(async move {
            let work = async {
                let channel = pedreg_proto::client::connect(&learner)
                    .await
                    .map_err(|e| Status::unavailable(format!("connect {learner}: {e}")))?;
                body(channel).await
            };
            tokio::time::timeout(Duration::from_secs(10), work)
                .await
                .map_err(|_| Status::deadline_exceeded("no answer within 10 s"))?
        })
    })
}

fn status(from: &Host, learner: &str, token: Option<&str>) -> Result<LearnerStatus, Status> {
    let token = token.map(str::to_string);
    call(from, learner, move |channel| async move {
        let mut client = pedreg_proto::client::learner_client(channel);
        let request = with_token(Request::new(StatusRequest {}), token.as_deref())?;
        Ok(client.status(request).await?.into_inner())
    })
}

/// Transitions and newest acting weights version per actor id, per the learner's replay.
fn per_actor(s: &LearnerStatus) -> BTreeMap<u32, (u64, u64)> {
    s.replay
        .iter()
        .flat_map(|r| &r.actors)
        .map(|a| (a.actor_id, (a.transitions, a.last_weights_version)))
        .collect()
}

fn transitions_of(s: &LearnerStatus, ids: &[u32]) -> u64 {
    let actors = per_actor(s);
    ids.iter().map(|id| actors.get(id).map_or(0, |a| a.0)).sum()
}

fn inserted(s: &LearnerStatus) -> u64 {
    s.replay.as_ref().map_or(0, |r| r.inserted_total)
}

/// Nothing refused as malformed, and every stored transition belongs to exactly one actor.
fn assert_consistent(s: &LearnerStatus, when: &str, context: &dyn Fn() -> String) {
    let replay = s.replay.as_ref().expect("status has replay stats");
    let sum: u64 = replay.actors.iter().map(|a| a.transitions).sum();
    assert_eq!(
        replay.rejected_total,
        0,
        "{when}: the replay rejected items\n{}",
        context()
    );
    assert_eq!(
        replay.inserted_total,
        sum,
        "{when}: inserted_total is not the sum of the per-actor counts {:?}\n{}",
        per_actor(s),
        context()
    );
}

/// `program ARGS` inside `host`'s namespace; output in `<dir>/<name>.log`.
fn start_in(
    host: &Host,
    name: &str,
    program: &Path,
    args: &[&str],
    envs: &[(&str, &str)],
    dir: &Path,
) -> Process {
    let program = program.to_str().expect("utf-8 path");
    let mut full = vec!["netns", "exec", host.ns.as_str(), program];
    full.extend_from_slice(args);
    let mut envs = envs.to_vec();
    envs.extend([
        ("RUST_LOG", "info"),
        ("NO_COLOR", "1"),
        ("RUST_BACKTRACE", "0"),
    ]);
    Process::start(name, Path::new("ip"), &full, &envs, dir)
}

fn start_learner(host: &Host, listen: &str, size: u32, dir: &Path) -> Process {
    let run_dir = dir.join("run");
    let mut args = learner_args_at_size(listen, run_dir.to_str().unwrap(), size);
    args.extend(["--set", "replay_source.shm=false"].map(String::from));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    start_in(
        host,
        "learner",
        &binary("pedreg-learner", "learner"),
        &args,
        &[
            ("PEDREG_ACTOR_TOKEN", ACTOR_TOKEN),
            ("PEDREG_ROBOT_TOKEN", ROBOT_TOKEN),
        ],
        dir,
    )
}

fn start_actors(
    host: &Host,
    name: &str,
    learner: &str,
    count: u32,
    first: u32,
    dir: &Path,
) -> Process {
    let (count, first) = (count.to_string(), first.to_string());
    let args = [
        "--count",
        &count,
        "--first-index",
        &first,
        "--learner",
        learner,
        "--transport",
        "grpc",
        "--seconds",
        "20",
        "--hang-timeout-s",
        "30",
    ];
    start_in(
        host,
        name,
        &binary("pedreg-actor", "actor"),
        &args,
        // `-v`'s per-episode time split feeds the bench's send share.
        &[
            ("PEDREG_ACTOR_TOKEN", ACTOR_TOKEN),
            ("RUST_LOG", "info,pedreg_actor=debug"),
        ],
        dir,
    )
}

/// A process's whole log, without colour escapes.
fn read_log(dir: &Path, name: &str) -> String {
    strip_ansi(&std::fs::read_to_string(dir.join(format!("{name}.log"))).unwrap_or_default())
}

/// Waits for `process` to exit, at most `timeout`.
fn wait_exit(process: &mut Process, timeout: Duration, context: &dyn Fn() -> String) -> ExitStatus {
    wait_for_with(
        timeout,
        &format!("{} to exit", process.name),
        context,
        || process.try_wait(),
    )
}

/// Per actor id, the transitions its worker says it delivered (`actor exiting ... steps=N`) and
/// whether it ever lost its replay connection, from a supervisor's log.
fn worker_reports(dir: &Path, name: &str) -> BTreeMap<u32, (Option<u64>, bool)> {
    let text = read_log(dir, name);
    let mut reports = BTreeMap::new();
    // A replaced worker's successor counts from 0 again: its report says nothing about the id.
    let replaced = text.contains("; restarting") || text.contains("killed it, restarting");
    for line in text.lines() {
        let field = |key: &str| {
            line.split_whitespace()
                .find_map(|w| w.strip_prefix(key)?.parse::<u64>().ok())
        };
        // The supervisor's own lines name its local slot; only the worker's name the actor id.
        let exiting = line.contains("actor exiting");
        let lost = line.contains("lost the replay");
        let Some(actor) = field("actor=").filter(|_| exiting || lost) else {
            continue;
        };
        let entry = reports.entry(actor as u32).or_insert((None, false));
        if exiting && !replaced {
            entry.0 = field("steps=");
        }
        entry.1 |= lost;
    }
    reports
}

#[test]
fn actor_hosts_feed_a_learner_across_network_namespaces_and_survive_a_cut_link() {
    let test = "actor_hosts_feed_a_learner_across_network_namespaces_and_survive_a_cut_link";
    let mut dir = tempfile::tempdir().unwrap();
    if std::env::var_os("PEDREG_NETNS_KEEP_LOGS").is_some() {
        dir.disable_cleanup(true);
        say(&format!("logs kept in {}", dir.path().display()));
    }
    let Some(mut net) = network(test, "t") else {
        return;
    };
    let (deploy, learner_bin, actor_bin) = (
        binary("pedreg-deploy", "deploy"),
        binary("pedreg-learner", "learner"),
        binary("pedreg-actor", "actor"),
    );
    assert!(learner_bin.exists() && actor_bin.exists());
    let hosts = [("learner", 1), ("act1", 11), ("act2", 12), ("robot", 21)]
        .map(|(name, octet)| net.add_host(name, octet).unwrap_or_else(|e| panic!("{e}")));
    let [learner_host, act1, act2, robot] = &hosts;
    let addr = format!("{}:{PORT}", learner_host.addr);
    let d = dir.path();
    let context = || {
        [
            "learner",
            "actors-1",
            "actors-2",
            "deploy",
            "deploy-no-token",
        ]
        .iter()
        .map(|n| format!("--- {n}.log ---\n{}", log_tail(d, n, 12)))
        .collect::<Vec<_>>()
        .join("\n")
    };
    let observe = || status(robot, &addr, Some(ROBOT_TOKEN));

    let mut learner = start_learner(learner_host, &addr, 36, d);
    wait_for_with(
        Duration::from_secs(90),
        "the learner answering Status across the switch",
        context,
        || observe().ok(),
    );
    say(&format!(
        "learner up at {addr} in {}; hosts {} (actors 0-1), {} (actors 2-3), robot {}",
        learner_host.ns, act1.addr, act2.addr, robot.addr
    ));
    let mut actors1 = start_actors(act1, "actors-1", &addr, 2, 0, d);
    let mut actors2 = start_actors(act2, "actors-2", &addr, 2, 2, d);

    // A robot in the fourth namespace plans with the learner's weights, read-only token.
    let robot_args = robot_run_args(&addr, None, 90);
    let robot_args: Vec<&str> = robot_args.iter().map(String::as_str).collect();
    let mut planner = start_in(
        robot,
        "deploy",
        &deploy,
        &robot_args,
        &[("PEDREG_TOKEN", ROBOT_TOKEN)],
        d,
    );
    let exit = wait_exit(&mut planner, Duration::from_secs(120), &context);
    let log = read_log(d, "deploy");
    assert!(
        exit.success() && log.contains("weights=v"),
        "deploy run with the robot token: {exit}\n{log}"
    );
    say("deploy run in the robot namespace planned 3 decisions with the learner's weights");

    // Without the token, or with a wrong one, the learner refuses: UNAUTHENTICATED.
    let deploy_path = deploy.to_str().unwrap();
    let short_wait = robot_run_args(&addr, None, 5);
    let mut refused_args = vec!["-u", "PEDREG_TOKEN", deploy_path];
    refused_args.extend(short_wait.iter().map(String::as_str));
    let mut refused = start_in(
        robot,
        "deploy-no-token",
        Path::new("env"),
        &refused_args,
        &[],
        d,
    );
    let exit = wait_exit(&mut refused, Duration::from_secs(60), &context);
    let log = read_log(d, "deploy-no-token");
    assert!(
        !exit.success()
            && log.contains("does not have valid authentication credentials")
            && log.contains("no weights from"),
        "deploy run without a token must fail with UNAUTHENTICATED: {exit}\n{log}"
    );
    for token in [None, Some("not-the-token"), Some(ACTOR_TOKEN)] {
        let got = status(robot, &addr, token);
        match token {
            Some(ACTOR_TOKEN) => assert!(got.is_ok(), "the actor token may read: {got:?}"),
            _ => assert_eq!(
                got.as_ref().map_err(Status::code).err(),
                Some(Code::Unauthenticated),
                "Status with token {token:?}: {got:?}"
            ),
        }
    }
    let write = call(robot, &addr, |channel| async move {
        let mut client = ReplayClient::new(channel);
        let items = tokio_stream::iter(Vec::<InsertRequest>::new());
        let request = with_token(Request::new(items), Some(ROBOT_TOKEN))?;
        client.insert(request).await.map(|r| r.into_inner())
    });
    assert_eq!(
        write.as_ref().map_err(Status::code).err(),
        Some(Code::PermissionDenied),
        "Insert with the robot token: {write:?}"
    );
    say("no token / wrong token: UNAUTHENTICATED; robot token on Insert: PERMISSION_DENIED");

    // Transitions from both actor hosts, under their own ids, and newer weights reaching them.
    let all = [0, 1, 2, 3];
    let first = wait_for_with(
        Duration::from_secs(120),
        "transitions from actors 0-3 on both hosts and learner updates",
        context,
        || {
            let s = observe().ok()?;
            let actors = per_actor(&s);
            (all.iter().all(|id| actors.get(id).is_some_and(|a| a.0 > 0)) && s.updates > 0)
                .then_some(s)
        },
    );
    assert_eq!(
        per_actor(&first).keys().copied().collect::<Vec<_>>(),
        all,
        "actor ids seen by the learner"
    );
    assert_consistent(&first, "both hosts streaming", &context);
    let versions = wait_for_with(
        Duration::from_secs(90),
        "every actor acting with weights published after the start",
        context,
        || {
            let s = observe().ok()?;
            let actors = per_actor(&s);
            (all.iter().all(|id| actors.get(id).is_some_and(|a| a.1 > 0))
                && s.main_version > first.main_version)
                .then_some(s)
        },
    );
    assert_consistent(&versions, "weights reached the actors", &context);
    say(&format!(
        "both hosts streaming: per actor (transitions, acting version) {:?}; learner v{} after {} updates",
        per_actor(&versions),
        versions.main_version,
        versions.updates
    ));

    // Pull host 2's cable for a while, then plug it back.
    let (host1, host2) = ([0, 1], [2, 3]);
    let before = observe().unwrap();
    net.set_link(act2, false);
    let cut_at = Instant::now();
    say(&format!(
        "CUT {} (actors 2-3): host 1 {} / host 2 {} transitions, {} updates",
        act2.ns,
        transitions_of(&before, &host1),
        transitions_of(&before, &host2),
        before.updates
    ));
    std::thread::sleep(CUT_SETTLE);
    let settled = observe().unwrap();
    let hold = std::env::var("PEDREG_NETNS_CUT_S")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(CUT_HOLD_S);
    std::thread::sleep(Duration::from_secs(hold));
    let during = observe().unwrap();
    assert_eq!(
        transitions_of(&during, &host2),
        transitions_of(&settled, &host2),
        "nothing may arrive over a link that is down\n{}",
        context()
    );
    assert!(
        transitions_of(&during, &host1) > transitions_of(&before, &host1),
        "host 1 kept streaming while host 2 was cut\n{}",
        context()
    );
    assert!(
        during.updates > before.updates && learner.try_wait().is_none(),
        "the learner kept training while host 2 was cut\n{}",
        context()
    );
    assert_consistent(&during, "during the cut", &context);
    net.set_link(act2, true);
    let down_for = cut_at.elapsed();
    say(&format!(
        "RESTORED {} after {down_for:.1?}: host 1 {} / host 2 {} transitions, {} updates",
        act2.ns,
        transitions_of(&during, &host1),
        transitions_of(&during, &host2),
        during.updates
    ));
    let resumed = wait_for_with(
        Duration::from_secs(90),
        "both actors of the cut host streaming again",
        context,
        || {
            let s = observe().ok()?;
            let (now, then) = (per_actor(&s), per_actor(&during));
            host2
                .iter()
                .all(|id| now.get(id).map(|a| a.0) > then.get(id).map(|a| a.0))
                .then_some(s)
        },
    );
    assert_consistent(&resumed, "after the cut", &context);
    say(&format!(
        "RESUMED {:.1?} after the restore: host 1 {} / host 2 {} transitions, {} updates",
        cut_at.elapsed() - down_for,
        transitions_of(&resumed, &host1),
        transitions_of(&resumed, &host2),
        resumed.updates
    ));
    // ... and weights published since the cut reach them again.
    let acting = |s: &LearnerStatus, id: u32| per_actor(s).get(&id).map_or(0, |a| a.1);
    let updated = wait_for_with(
        Duration::from_secs(90),
        "the cut host's actors acting with weights published after the cut",
        context,
        || {
            let s = observe().ok()?;
            host2
                .iter()
                .all(|&id| acting(&s, id) > acting(&before, id).max(during.main_version))
                .then_some(s)
        },
    );
    say(&format!(
        "WEIGHTS back on the cut host {:.1?} after the restore: actors 2-3 act with v{} / v{} \
         (v{} when cut, learner at v{})",
        cut_at.elapsed() - down_for,
        acting(&updated, 2),
        acting(&updated, 3),
        acting(&before, 2).max(acting(&before, 3)),
        updated.main_version
    ));
    let log2 = read_log(d, "actors-2");
    let reconnected: Vec<u32> = host2
        .into_iter()
        .filter(|id| {
            log2.lines()
                .any(|l| l.contains("weights subscription") && l.contains(&format!("actor={id} ")))
        })
        .collect();
    say(&format!(
        "weights subscriptions of the cut host that broke and reconnected: actors {reconnected:?}"
    ));
    if down_for >= CUT_BREAKS_KEEPALIVE {
        assert_eq!(
            reconnected,
            host2,
            "a {down_for:?} cut outlasts the keepalive: both actors' subscriptions must have \
             broken and come back\n{}",
            context()
        );
    }

    // Stop the actors cleanly: each worker flushes its stream and says how many it delivered.
    for actors in [&mut actors1, &mut actors2] {
        assert!(
            actors.terminate(Duration::from_secs(20)).is_some(),
            "{} stops on SIGTERM\n{}",
            actors.name,
            context()
        );
    }
    assert!(
        learner.try_wait().is_none(),
        "the learner never stopped\n{}",
        context()
    );
    let last = observe().unwrap();
    assert_consistent(&last, "at the end", &context);
    let counts = per_actor(&last);
    assert_eq!(counts.keys().copied().collect::<Vec<_>>(), all);
    let mut reports = worker_reports(d, "actors-1");
    reports.append(&mut worker_reports(d, "actors-2"));
    // The cut broke the host's insert streams (HTTP/2 keepalive); their sinks reconnected and
    // resent what was unacknowledged, and the store dropped what it held already: every actor's
    // own count of what it delivered is exactly what the learner stored.
    for id in all {
        let stored = counts[&id].0;
        match reports.get(&id).copied().unwrap_or((None, false)) {
            (Some(sent), false) => assert_eq!(
                stored,
                sent,
                "actor {id}: stored vs delivered\n{}",
                context()
            ),
            (Some(_), true) => panic!(
                "actor {id} lost the replay: its sink should have resent across the cut\n{}",
                context()
            ),
            (None, _) => panic!("actor {id} left no exit report\n{}", context()),
        }
    }
    let replay = last.replay.as_ref().expect("status has replay stats");
    say(&format!(
        "END: per actor (transitions, acting version) {counts:?}; inserted_total {} = their sum, \
         rejected_total 0; all 4 actors' own delivered counts equal the learner's, once each \
         ({} resent items dropped as duplicates)",
        inserted(&last),
        replay.duplicates_total
    ));
    assert!(
        learner.terminate(Duration::from_secs(30)).is_some(),
        "learner stops on SIGTERM\n{}",
        context()
    );
    drop(net);
}

/// Busy and total jiffies of the whole machine, from /proc/stat.
fn cpu_jiffies() -> (u64, u64) {
    let stat = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let fields: Vec<u64> = stat
        .lines()
        .next()
        .unwrap_or_default()
        .split_whitespace()
        .skip(1)
        .filter_map(|f| f.parse().ok())
        .collect();
    let total: u64 = fields.iter().take(8).sum();
    let idle = fields.get(3).copied().unwrap_or(0) + fields.get(4).copied().unwrap_or(0);
    (total - idle, total)
}

/// Mean share of the actors' time spent sending, from their `actor time split` log lines.
fn send_share(dir: &Path, names: &[String]) -> Option<f64> {
    let shares: Vec<f64> = names
        .iter()
        .filter_map(|name| {
            let text = strip_ansi(&std::fs::read_to_string(dir.join(format!("{name}.log"))).ok()?);
            let line = text
                .lines()
                .rev()
                .find(|l| l.contains("actor time split"))?;
            line.split_whitespace()
                .find_map(|w| w.strip_prefix("send_share=")?.parse().ok())
        })
        .collect();
    (!shares.is_empty()).then(|| shares.iter().sum::<f64>() / shares.len() as f64)
}

/// Transitions/s arriving at the learner over gRPC with `hosts` actor hosts (one actor process
/// each) across the veth links, or with one actor beside the learner when `hosts` is 0.
fn bench_one(hosts: u8, size: u32, seconds: u64) -> Option<String> {
    let dir = tempfile::tempdir().unwrap();
    let mut net = network("bench", &format!("b{hosts}"))?;
    let learner_host = net.add_host("learner", 1).unwrap();
    let actor_hosts: Vec<Host> = (0..hosts)
        .map(|h| net.add_host(&format!("act{h}"), 11 + h).unwrap())
        .collect();
    let d = dir.path();
    let addr = format!("{}:{PORT}", learner_host.addr);
    let mut learner = start_learner(&learner_host, &format!("0.0.0.0:{PORT}"), size, d);
    let names: Vec<String> = (0..hosts.max(1)).map(|h| format!("actors-{h}")).collect();
    let context = || {
        std::iter::once("learner".to_string())
            .chain(names.iter().cloned())
            .map(|n| format!("--- {n}.log ---\n{}", log_tail(d, &n, 12)))
            .collect::<Vec<_>>()
            .join("\n")
    };
    let observe = || status(&learner_host, &addr, Some(ROBOT_TOKEN));
    wait_for_with(Duration::from_secs(90), "the learner", context, || {
        observe().ok()
    });
    let mut actors: Vec<Process> = if hosts == 0 {
        let local = format!("127.0.0.1:{PORT}");
        vec![start_actors(&learner_host, &names[0], &local, 1, 0, d)]
    } else {
        actor_hosts
            .iter()
            .enumerate()
            .map(|(h, host)| start_actors(host, &names[h], &addr, 1, h as u32, d))
            .collect()
    };
    let ids = u32::from(hosts.max(1));
    wait_for_with(
        Duration::from_secs(180),
        "every actor streaming",
        context,
        || {
            let s = observe().ok()?;
            let actors = per_actor(&s);
            (0..ids)
                .all(|id| actors.get(&id).is_some_and(|a| a.0 > 0))
                .then_some(())
        },
    );
    std::thread::sleep(Duration::from_secs(5));
    let rx = |net: &Net| actor_hosts.iter().map(|h| net.rx_bytes(h)).sum::<u64>();
    let (s0, t0, c0, r0) = (observe().unwrap(), Instant::now(), cpu_jiffies(), rx(&net));
    std::thread::sleep(Duration::from_secs(seconds));
    let (s1, t1, c1, r1) = (observe().unwrap(), Instant::now(), cpu_jiffies(), rx(&net));
    let dt = (t1 - t0).as_secs_f64();
    let delta = inserted(&s1) - inserted(&s0);
    let rate = delta as f64 / dt;
    let per_host: Vec<String> = (0..ids)
        .map(|id| {
            let of = |s: &LearnerStatus| per_actor(s).get(&id).map_or(0, |a| a.0);
            format!("{:.1}", (of(&s1) - of(&s0)) as f64 / dt)
        })
        .collect();
    let updates = (s1.updates - s0.updates) as f64 / dt;
    let busy = (c1.0 - c0.0) as f64 / (c1.1 - c0.1).max(1) as f64;
    let wire = if hosts == 0 || delta == 0 {
        "—".to_string()
    } else {
        format!("{:.0}", (r1 - r0) as f64 / delta as f64)
    };
    for a in &mut actors {
        a.terminate(Duration::from_secs(10));
    }
    let send = send_share(d, &names).map_or("—".into(), |s| format!("{:.1}%", 100.0 * s));
    assert_consistent(&s1, "bench", &context);
    learner.terminate(Duration::from_secs(20));
    drop(net);
    let label = if hosts == 0 {
        "0 (1 actor beside the learner, loopback)".to_string()
    } else {
        format!("{hosts}")
    };
    Some(format!(
        "| {label} | {ids} | {rate:.1} | {} | {wire} | {send} | {updates:.1} | {:.0}% |",
        per_host.join(" / "),
        100.0 * busy
    ))
}

#[test]
fn bench_transitions_per_second_across_hosts() {
    if std::env::var_os("PEDREG_NETNS_BENCH").is_none_or(|v| v == "0") {
        say("bench_transitions_per_second_across_hosts: not run (set PEDREG_NETNS_BENCH=1)");
        return;
    }
    let env = |key: &str, default: u64| {
        std::env::var(key)
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(default)
    };
    let size = env("PEDREG_NETNS_BENCH_SIZE", 84) as u32;
    let seconds = env("PEDREG_NETNS_BENCH_SECONDS", 20);
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    say(&format!(
        "transitions/s arriving at the learner over gRPC, {size} px frames, {seconds} s each; \
         load average before: {}",
        load.trim()
    ));
    let mut rows = vec![
        "| actor hosts | actor processes | transitions/s at the learner | per actor | link bytes/transition | actors' send share | learner updates/s | machine CPU busy |".to_string(),
        "| --- | ---: | ---: | --- | ---: | ---: | ---: | ---: |".to_string(),
    ];
    for hosts in [0u8, 1, 2, 4] {
        let Some(row) = bench_one(hosts, size, seconds) else {
            return;
        };
        say(&row);
        rows.push(row);
    }
    say(&format!("\n{}", rows.join("\n")));
}
