//! Helpers for pedreg's end-to-end tests: build and start the real binaries, on loopback only,
//! and stop them again whatever happens in the test.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Path of a workspace binary, built (debug profile) on first use.
///
/// Cargo builds other packages' binaries only for their own integration tests, so the tests
/// crate builds what it starts; once built this is a no-op taking well under a second.
pub fn binary(package: &str, name: &str) -> PathBuf {
    static BUILT: Mutex<Vec<String>> = Mutex::new(Vec::new());
    let mut built = BUILT.lock().unwrap_or_else(|e| e.into_inner());
    if !built.iter().any(|b| b == name) {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let status = Command::new(cargo)
            .args(["build", "--quiet", "-p", package, "--bin", name])
            .current_dir(workspace_root())
            .status()
            .expect("cargo runs");
        assert!(status.success(), "building {package}/{name} failed");
        built.push(name.to_string());
    }
    target_dir().join("debug").join(name)
}

/// The workspace's root folder (where `scripts/` and `docs/` are).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ is in the workspace")
        .to_path_buf()
}

fn target_dir() -> PathBuf {
    std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join("target"))
}

/// A child process that is killed (SIGKILL) when dropped, so no test leaves one behind.
pub struct Process {
    pub name: String,
    child: Child,
}

impl Process {
    /// Starts `program` with `args`; stdout and stderr go to `<log_dir>/<name>.log`.
    pub fn start(
        name: &str,
        program: &Path,
        args: &[&str],
        envs: &[(&str, &str)],
        log_dir: &Path,
    ) -> Self {
        let log = std::fs::File::create(log_dir.join(format!("{name}.log"))).expect("log file");
        let child = Command::new(program)
            .args(args)
            .envs(envs.iter().copied())
            .stdin(Stdio::null())
            .stdout(log.try_clone().expect("log file"))
            .stderr(log)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", program.display()));
        Self {
            name: name.to_string(),
            child,
        }
    }

    pub fn id(&self) -> u32 {
        self.child.id()
    }

    /// Sends SIGTERM and waits up to `timeout` for the exit; returns the exit status if it came.
    pub fn terminate(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        // SAFETY: kill(2) on our own child, which has not been reaped yet.
        unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if let Ok(Some(status)) = self.child.try_wait() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }

    /// Panics, with `context()` (e.g. log tails), if the process has exited: for polls that
    /// would otherwise wait their whole timeout on a dead server.
    pub fn assert_running(&mut self, context: impl Fn() -> String) {
        if let Some(status) = self.try_wait() {
            panic!("{} exited ({status}):\n{}", self.name, context());
        }
    }

    pub fn try_wait(&mut self) -> Option<std::process::ExitStatus> {
        self.child.try_wait().ok().flatten()
    }

    /// Waits up to `timeout` for the process to exit by itself; `None` if it is still running.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if let Some(status) = self.try_wait() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `--set` overrides that make `learner serve --preset cpu` train within seconds on two cores:
/// tiny replay, training from 32 transitions, weights published every 5 updates.
pub const TINY_LEARNER_SETTINGS: [&str; 16] = [
    "--set",
    "replay.capacity=2000",
    "--set",
    "replay.min_size_to_sample=32",
    "--set",
    "train.min_replay=32",
    "--set",
    "server.publish_every=5",
    "--set",
    "train.target_sync_every=20",
    // The tests' maps and crowds are not the evaluation's, nor the pilot's.
    "--set",
    "evaluation.every_s=0",
    "--set",
    "pilot.share=0",
    "--set",
    "pilot.ratio_shares=[]",
];

/// `learner serve --preset cpu` at 36 px on `listen` with its run directory `run_dir`, no
/// Prometheus, and [`TINY_LEARNER_SETTINGS`]; callers add the auth and transport flags.
pub fn tiny_learner_args(listen: &str, run_dir: &str) -> Vec<String> {
    learner_args_at_size(listen, run_dir, 36)
}

/// [`tiny_learner_args`] with a network and frames of `size` px.
pub fn learner_args_at_size(listen: &str, run_dir: &str, size: u32) -> Vec<String> {
    let mut args: Vec<String> = [
        "serve",
        "--preset",
        "cpu",
        "--listen",
        listen,
        "--run-dir",
        run_dir,
        "--prometheus",
        "",
    ]
    .map(String::from)
    .into();
    for key in ["network.input_size", "replay.frame.size"] {
        args.extend(["--set".to_string(), format!("{key}={size}")]);
    }
    args.extend(TINY_LEARNER_SETTINGS.map(String::from));
    args
}

/// A free TCP port on 127.0.0.1 (bound, then released for the process under test).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .expect("bind")
        .local_addr()
        .expect("addr")
        .port()
}

/// Polls `check` every 100 ms until it returns `Some` or `timeout` passes.
pub fn wait_for<T>(timeout: Duration, what: &str, check: impl FnMut() -> Option<T>) -> T {
    wait_for_with(timeout, what, String::new, check)
}

/// The tail of a process log, for assertion messages.
pub fn log_tail(log_dir: &Path, name: &str, lines: usize) -> String {
    let text = std::fs::read_to_string(log_dir.join(format!("{name}.log"))).unwrap_or_default();
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join("\n")
}

/// Polls `check` every 100 ms until it returns `Some` or `timeout` passes; a timeout's panic
/// message ends with `context()` (e.g. log tails).
pub fn wait_for_with<T>(
    timeout: Duration,
    what: &str,
    context: impl Fn() -> String,
    mut check: impl FnMut() -> Option<T>,
) -> T {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(value) = check() {
            return value;
        }
        assert!(
            Instant::now() < deadline,
            "timed out after {timeout:?} waiting for {what}\n{}",
            context()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// `text` without ANSI colour escapes (`ESC [ ... letter`), for parsing logs.
pub fn strip_ansi(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for c in chars.by_ref() {
                if c.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// The learner's `Status` on loopback `port`; `None` while it does not answer.
pub fn learner_status(port: u16) -> Option<pedreg_proto::v1::LearnerStatus> {
    learner_status_at(&format!("127.0.0.1:{port}"), None, None)
}

/// The learner's `Status` at `endpoint`, over TLS when `ca_pem` is given, with `token` when the
/// learner checks tokens; `None` while it does not answer.
pub fn learner_status_at(
    endpoint: &str,
    ca_pem: Option<&[u8]>,
    token: Option<&str>,
) -> Option<pedreg_proto::v1::LearnerStatus> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("a tokio runtime");
    runtime.block_on(async {
        let channel = pedreg_proto::client::connect_with_ca(endpoint, ca_pem)
            .await
            .ok()?;
        let mut client = pedreg_proto::client::learner_client(channel);
        let request = pedreg_proto::auth::with_token(
            tonic::Request::new(pedreg_proto::v1::StatusRequest {}),
            token,
        )
        .ok()?;
        client.status(request).await.ok().map(|r| r.into_inner())
    })
}

/// `deploy run` arguments for a robot that plans 3 one-second decisions on the simulator with the
/// weights of the learner at `learner`, waiting up to `wait_weights_s` for them.
pub fn robot_run_args(learner: &str, tls_ca: Option<&str>, wait_weights_s: u32) -> Vec<String> {
    let mut args = vec!["run".to_string(), "--learner".into(), learner.into()];
    if let Some(ca) = tls_ca {
        args.extend(["--tls-ca".to_string(), ca.into()]);
    }
    for a in [
        "--source",
        "sim",
        "--seconds",
        "5",
        "--steps",
        "3",
        "--period-ms",
        "0",
    ] {
        args.push(a.into());
    }
    args.extend(["--wait-weights".to_string(), wait_weights_s.to_string()]);
    args
}
