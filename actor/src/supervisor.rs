//! The supervisor of `actor --count N`: N worker processes (so one crash never takes the others
//! down), each restarted with backoff when it dies or hangs.
//!
//! A worker proves it is alive by printing heartbeat lines on its stdout (see [`HEARTBEAT`]); one
//! that prints none for `hang_timeout` is killed and replaced. Ctrl-C or SIGTERM is passed on to
//! every worker as SIGTERM; workers finish their in-flight transition and exit, and any still
//! running after `grace` is killed.

use std::process::Stdio;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::{Child, Command};
use tokio_util::sync::CancellationToken;

/// Environment variable holding the supervisor's pid, so a worker can tell whether the process
/// that started it is still its parent.
pub const SUPERVISOR_PID_ENV: &str = "PEDREG_SUPERVISOR_PID";

/// Prefix of a worker's heartbeat line.
pub const HEARTBEAT: &str = "pedreg-actor-heartbeat";

/// What a worker reports in each heartbeat: its transitions so far, the episode it is in and
/// where its time went (cumulative nanoseconds). A line `<HEARTBEAT> waiting` says it is alive
/// but retrying.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Heartbeat {
    pub transitions: u64,
    pub episode: u64,
    pub step_ns: u64,
    pub render_ns: u64,
    pub infer_ns: u64,
    pub send_ns: u64,
}

impl Heartbeat {
    pub fn line(&self) -> String {
        format!(
            "{HEARTBEAT} {} {} {} {} {} {}",
            self.transitions,
            self.episode,
            self.step_ns,
            self.render_ns,
            self.infer_ns,
            self.send_ns
        )
    }

    /// `None` for a `waiting` line or anything else.
    pub fn parse(line: &str) -> Option<Self> {
        let mut fields = line
            .strip_prefix(HEARTBEAT)?
            .split_whitespace()
            .map(|f| f.parse::<u64>());
        let mut next = || fields.next()?.ok();
        let beat = Self {
            transitions: next()?,
            episode: next()?,
            step_ns: next()?,
            render_ns: next()?,
            infer_ns: next()?,
            send_ns: next()?,
        };
        fields.next().is_none().then_some(beat)
    }

    /// The line saying the worker now acts with weights `version`, `delay_ms` after the learner
    /// published them.
    pub fn adopted_line(version: u64, delay_ms: u64) -> String {
        format!("{HEARTBEAT} adopted {version} {delay_ms}")
    }

    /// The line saying the worker is alive but retrying (waiting is not hanging).
    pub fn waiting_line() -> String {
        format!("{HEARTBEAT} waiting")
    }

    /// A worker's side: writes `line` to the supervisor on stdout. A closed stdout means the
    /// supervisor is gone; the worker carries on regardless.
    pub fn tell(line: &str) {
        use std::io::Write;
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "{line}");
        let _ = out.flush();
    }

    /// `(version, delay_ms)` of a `<HEARTBEAT> adopted VERSION DELAY_MS` line: the worker acts
    /// with weights `VERSION`, `DELAY_MS` after the learner published them.
    pub fn parse_adopted(line: &str) -> Option<(u64, u64)> {
        let rest = line.strip_prefix(HEARTBEAT)?.trim_start();
        let mut fields = rest.strip_prefix("adopted")?.split_whitespace();
        let version = fields.next()?.parse().ok()?;
        let delay_ms = fields.next()?.parse().ok()?;
        fields.next().is_none().then_some((version, delay_ms))
    }
}

/// Delays (ms) from the learner publishing weights to a worker acting with them, the most
/// recent [`AdoptionDelays::KEEP`] of them, for percentiles.
#[derive(Debug, Default)]
pub struct AdoptionDelays {
    recent: std::collections::VecDeque<u64>,
    pub count: u64,
}

impl AdoptionDelays {
    pub const KEEP: usize = 100_000;

    pub fn push(&mut self, delay_ms: u64) {
        if self.recent.len() == Self::KEEP {
            self.recent.pop_front();
        }
        self.recent.push_back(delay_ms);
        self.count += 1;
    }

    /// The `q`-quantile (0..=1, nearest rank) of the kept delays; `None` when there are none.
    pub fn quantile(&self, q: f64) -> Option<u64> {
        let mut sorted: Vec<u64> = self.recent.iter().copied().collect();
        sorted.sort_unstable();
        let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len().max(1));
        sorted.get(rank - 1).copied()
    }
}

/// The first and the latest heartbeat of a slot's current process, with when they came.
#[derive(Debug, Default, Clone, Copy)]
pub struct SlotProgress {
    pub first: Option<(tokio::time::Instant, Heartbeat)>,
    pub last: Option<(tokio::time::Instant, Heartbeat)>,
}

impl SlotProgress {
    /// Transitions per second between the first and the latest heartbeat.
    pub fn rate(&self) -> Option<f64> {
        let ((t0, h0), (t1, h1)) = (self.first?, self.last?);
        let seconds = (t1 - t0).as_secs_f64();
        (seconds > 0.0).then(|| (h1.transitions - h0.transitions) as f64 / seconds)
    }
}

/// The program and arguments that start worker `i` at episode `e`, given `(i, e)`.
pub type WorkerCommand = Arc<dyn Fn(u32, u64) -> (std::path::PathBuf, Vec<String>) + Send + Sync>;

/// How the supervisor starts and watches its workers.
#[derive(Clone)]
pub struct SupervisorConfig {
    pub count: u32,
    pub worker_command: WorkerCommand,
    /// The workers' first episode number; a restarted worker goes on after its last one.
    pub first_episode: u64,
    pub hang_timeout: Duration,
    pub grace: Duration,
    pub backoff_initial: Duration,
    pub backoff_max: Duration,
    /// A worker alive this long has its backoff reset.
    pub healthy_after: Duration,
}

/// What the supervisor did, for its caller and tests.
#[derive(Debug, Default)]
pub struct SupervisorStats {
    pub restarts: AtomicU64,
    pub transitions: AtomicU64,
    /// One entry per slot, reset when its process is replaced.
    pub slots: std::sync::Mutex<Vec<SlotProgress>>,
    /// Publish-to-act delays of new weights over all workers.
    pub adoption: std::sync::Mutex<AdoptionDelays>,
}

/// Runs until `shutdown` is cancelled, then stops every worker.
pub async fn supervise(
    config: SupervisorConfig,
    shutdown: CancellationToken,
    stats: Arc<SupervisorStats>,
) {
    *stats.slots.lock().expect("slots lock") = vec![SlotProgress::default(); config.count as usize];
    let mut slots = tokio::task::JoinSet::new();
    for index in 0..config.count {
        slots.spawn(run_slot(
            index,
            config.clone(),
            shutdown.clone(),
            stats.clone(),
        ));
    }
    while slots.join_next().await.is_some() {}
}

/// Why a worker went away.
enum Ended {
    Exited(std::process::ExitStatus),
    Hung,
    Shutdown,
}

async fn run_slot(
    index: u32,
    config: SupervisorConfig,
    shutdown: CancellationToken,
    stats: Arc<SupervisorStats>,
) {
    let mut backoff = config.backoff_initial;
    let mut first_episode = config.first_episode;
    loop {
        let (program, args) = (config.worker_command)(index, first_episode);
        let started = tokio::time::Instant::now();
        let child = Command::new(&program)
            .args(&args)
            .env(SUPERVISOR_PID_ENV, std::process::id().to_string())
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .kill_on_drop(true)
            .spawn();
        let ended = match child {
            Ok(child) => {
                tracing::info!(actor = index, pid = child.id(), "actor started");
                watch(index, child, &config, &shutdown, &stats).await
            }
            Err(error) => {
                tracing::error!(actor = index, program = %program.display(), %error, "cannot start actor process");
                Ended::Exited(std::process::ExitStatus::default())
            }
        };
        match ended {
            Ended::Shutdown => return,
            Ended::Exited(status) if shutdown.is_cancelled() => {
                tracing::info!(actor = index, %status, "actor stopped");
                return;
            }
            // A worker exits 0 only when it is done (its --max-episodes): not a failure to undo.
            Ended::Exited(status) if status.success() => {
                tracing::info!(actor = index, "actor finished its episodes");
                return;
            }
            Ended::Exited(status) => {
                tracing::warn!(actor = index, %status, ?backoff, "actor exited; restarting")
            }
            Ended::Hung => tracing::warn!(
                actor = index,
                hang_timeout = ?config.hang_timeout,
                ?backoff,
                "actor sent no heartbeat in time; killed it, restarting"
            ),
        }
        // After the episode the worker was in: its ε and crowds go on, and an episode that made
        // it crash is not replayed.
        if let Some(slot) = stats.slots.lock().expect("slots lock").get(index as usize)
            && let Some((_, beat)) = slot.last
        {
            first_episode = beat.episode.saturating_add(1);
        }
        if started.elapsed() >= config.healthy_after {
            backoff = config.backoff_initial;
        }
        stats.restarts.fetch_add(1, Ordering::Relaxed);
        tokio::select! {
            () = tokio::time::sleep(backoff) => {}
            () = shutdown.cancelled() => return,
        }
        backoff = (backoff * 2).min(config.backoff_max);
    }
}

async fn watch(
    index: u32,
    mut child: Child,
    config: &SupervisorConfig,
    shutdown: &CancellationToken,
    stats: &SupervisorStats,
) -> Ended {
    if let Some(slot) = stats
        .slots
        .lock()
        .expect("slots lock")
        .get_mut(index as usize)
    {
        *slot = SlotProgress::default();
    }
    let stdout = child.stdout.take().expect("stdout is piped");
    let mut lines = BufReader::new(stdout).lines();
    let mut last_count = 0u64;
    let mut record = |line: &str| {
        if let Some((_, delay_ms)) = Heartbeat::parse_adopted(line) {
            stats.adoption.lock().expect("adoption lock").push(delay_ms);
        } else if let Some(beat) = Heartbeat::parse(line) {
            let count = beat.transitions;
            stats
                .transitions
                .fetch_add(count.saturating_sub(last_count), Ordering::Relaxed);
            last_count = count;
            let now = tokio::time::Instant::now();
            if let Some(slot) = stats
                .slots
                .lock()
                .expect("slots lock")
                .get_mut(index as usize)
            {
                slot.first.get_or_insert((now, beat));
                slot.last = Some((now, beat));
            }
        }
    };
    loop {
        tokio::select! {
            status = child.wait() => {
                // The exit can be seen before its last heartbeats are read: read what is left
                // in the pipe, so the final counts are not lost.
                let drain = async {
                    while let Ok(Some(line)) = lines.next_line().await {
                        record(&line);
                    }
                };
                let _ = tokio::time::timeout(Duration::from_secs(1), drain).await;
                return Ended::Exited(status.unwrap_or_default());
            }
            line = tokio::time::timeout(config.hang_timeout, lines.next_line()) => {
                match line {
                    Err(_elapsed) => {
                        let _ = child.kill().await;
                        return Ended::Hung;
                    }
                    Ok(Ok(Some(line))) => record(&line),
                    // stdout closed: the process is exiting; wait for its status.
                    Ok(Ok(None)) | Ok(Err(_)) => {
                        return Ended::Exited(child.wait().await.unwrap_or_default());
                    }
                }
            }
            () = shutdown.cancelled() => {
                stop(index, child, config.grace).await;
                return Ended::Shutdown;
            }
        }
    }
}

/// SIGTERM, then SIGKILL after `grace`.
async fn stop(index: u32, mut child: Child, grace: Duration) {
    if let Some(pid) = child.id() {
        // SAFETY: kill(2) with a pid we spawned and still own (not yet reaped).
        unsafe { libc::kill(pid as libc::pid_t, libc::SIGTERM) };
    }
    match tokio::time::timeout(grace, child.wait()).await {
        Ok(status) => tracing::info!(actor = index, status = ?status.ok(), "actor stopped"),
        Err(_) => {
            tracing::warn!(actor = index, ?grace, "actor ignored SIGTERM; killing it");
            let _ = child.kill().await;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heartbeats_round_trip_and_waiting_lines_are_not_progress() {
        let beat = Heartbeat {
            transitions: 12,
            episode: 4,
            step_ns: 3,
            render_ns: 1,
            infer_ns: 2,
            send_ns: 9,
        };
        assert_eq!(Heartbeat::parse(&beat.line()), Some(beat));
        assert_eq!(Heartbeat::parse(&Heartbeat::waiting_line()), None);
        assert_eq!(Heartbeat::parse("some log line"), None);
        assert_eq!(Heartbeat::parse(&format!("{HEARTBEAT} 1 2 3")), None);
        // Before the episode field: five numbers are not a heartbeat; nor are seven.
        assert_eq!(Heartbeat::parse(&format!("{HEARTBEAT} 1 2 3 4 5")), None);
        assert_eq!(
            Heartbeat::parse(&format!("{HEARTBEAT} 1 2 3 4 5 6 7")),
            None
        );
        assert_eq!(Heartbeat::parse(&Heartbeat::adopted_line(7, 120)), None);
    }

    #[test]
    fn adopted_lines_parse_and_quantiles_use_nearest_rank() {
        assert_eq!(
            Heartbeat::parse_adopted(&Heartbeat::adopted_line(7, 120)),
            Some((7, 120))
        );
        assert_eq!(
            Heartbeat::parse_adopted(&format!("{HEARTBEAT} adopted 7")),
            None
        );
        assert_eq!(
            Heartbeat::parse_adopted(&format!("{HEARTBEAT} adopted 7 1 2")),
            None
        );
        assert_eq!(
            Heartbeat::parse_adopted(&format!("{HEARTBEAT} 1 2 3 4 5 6")),
            None
        );
        let mut delays = AdoptionDelays::default();
        assert_eq!(delays.quantile(0.99), None);
        for d in 1..=100 {
            delays.push(d);
        }
        assert_eq!(delays.quantile(0.5), Some(50));
        assert_eq!(delays.quantile(0.99), Some(99));
        assert_eq!(delays.quantile(1.0), Some(100));
        assert_eq!(delays.count, 100);
    }

    fn shell(script: &'static str) -> SupervisorConfig {
        SupervisorConfig {
            count: 2,
            worker_command: Arc::new(move |i, _| {
                (
                    "/bin/sh".into(),
                    vec!["-c".into(), script.replace("IDX", &i.to_string())],
                )
            }),
            first_episode: 0,
            hang_timeout: Duration::from_millis(400),
            grace: Duration::from_millis(500),
            backoff_initial: Duration::from_millis(20),
            backoff_max: Duration::from_millis(100),
            healthy_after: Duration::from_secs(30),
        }
    }

    /// Supervises `config` for `time`, then shuts it down: what the supervisor did.
    async fn supervise_for(config: SupervisorConfig, time: Duration) -> Arc<SupervisorStats> {
        let (shutdown, stats) = (
            CancellationToken::new(),
            Arc::new(SupervisorStats::default()),
        );
        let task = tokio::spawn(supervise(config, shutdown.clone(), stats.clone()));
        tokio::time::sleep(time).await;
        shutdown.cancel();
        task.await.unwrap();
        stats
    }

    #[tokio::test]
    async fn workers_that_exit_are_restarted() {
        let config = shell("echo pedreg-actor-heartbeat 5 0 0 0 0 0; exit 3");
        let stats = supervise_for(config, Duration::from_millis(800)).await;
        assert!(
            stats.restarts.load(Ordering::Relaxed) >= 4,
            "two slots restarted repeatedly"
        );
        assert!(stats.transitions.load(Ordering::Relaxed) >= 10);
    }

    #[tokio::test]
    async fn a_restarted_worker_goes_on_after_its_last_episode() {
        // Each process reports the episode it started at and dies; from episode 12 on it dies
        // before any heartbeat, so it is started at 12 again.
        let starts = Arc::new(std::sync::Mutex::new(Vec::new()));
        let seen = starts.clone();
        let mut config = shell("");
        config.count = 1;
        config.first_episode = 10;
        config.worker_command = Arc::new(move |i, e| {
            seen.lock().unwrap().push((i, e));
            let say = if e < 12 {
                format!("echo {HEARTBEAT} 1 {e} 0 0 0 0;")
            } else {
                String::new()
            };
            ("/bin/sh".into(), vec!["-c".into(), format!("{say} exit 3")])
        });
        supervise_for(config, Duration::from_millis(800)).await;
        let starts = starts.lock().unwrap().clone();
        assert!(starts.len() >= 4, "{starts:?}");
        assert_eq!(starts[..4], [(0, 10), (0, 11), (0, 12), (0, 12)]);
    }

    #[tokio::test]
    async fn workers_that_finish_are_not_restarted() {
        let config = shell("echo pedreg-actor-heartbeat 5 0 0 0 0 0; exit 0");
        let stats = Arc::new(SupervisorStats::default());
        tokio::time::timeout(
            Duration::from_secs(5),
            supervise(config, CancellationToken::new(), stats.clone()),
        )
        .await
        .expect("the supervisor returns once every worker has finished");
        assert_eq!(stats.restarts.load(Ordering::Relaxed), 0);
        assert_eq!(stats.transitions.load(Ordering::Relaxed), 10);
    }

    #[tokio::test]
    async fn silent_workers_are_killed_as_hung() {
        let config = shell("sleep 30");
        let (shutdown, stats) = (
            CancellationToken::new(),
            Arc::new(SupervisorStats::default()),
        );
        let task = tokio::spawn(supervise(config, shutdown.clone(), stats.clone()));
        tokio::time::sleep(Duration::from_millis(1100)).await;
        shutdown.cancel();
        tokio::time::timeout(Duration::from_secs(3), task)
            .await
            .expect("shutdown is prompt")
            .unwrap();
        assert!(stats.restarts.load(Ordering::Relaxed) >= 2);
    }

    #[tokio::test]
    async fn shutdown_stops_healthy_workers_with_sigterm() {
        // Heartbeats keep it alive; SIGTERM ends it (sh's default action).
        let config =
            shell("while true; do echo pedreg-actor-heartbeat 1 0 0 0 0 0; sleep 0.05; done");
        let (shutdown, stats) = (
            CancellationToken::new(),
            Arc::new(SupervisorStats::default()),
        );
        let task = tokio::spawn(supervise(config, shutdown.clone(), stats.clone()));
        tokio::time::sleep(Duration::from_millis(600)).await;
        assert_eq!(
            stats.restarts.load(Ordering::Relaxed),
            0,
            "healthy workers are left alone"
        );
        shutdown.cancel();
        tokio::time::timeout(Duration::from_secs(2), task)
            .await
            .expect("stops within the grace")
            .unwrap();
    }
}
