//! Metrics outputs: JSON lines, the Prometheus text format, and the training curve PNG
//! (accumulated outflow per epoch, like the paper's Fig. 7).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use pedreg_proto::v1::{EpisodeReport, ReplayStats};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

use crate::LearnerError;
use crate::board::{Board, LiveMetrics};
use crate::service::ReplayStatsFn;

/// Appends JSON objects, one a line.
pub struct JsonLines {
    file: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
}

impl JsonLines {
    pub fn open(path: &Path) -> Result<Self, LearnerError> {
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)
                .map_err(LearnerError::io(format!("creating {}", parent.display())))?;
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(LearnerError::io(format!("opening {}", path.display())))?;
        Ok(Self {
            file: std::io::BufWriter::new(file),
            path: path.to_owned(),
        })
    }

    pub fn write(&mut self, value: &serde_json::Value) -> Result<(), LearnerError> {
        let context = || format!("writing {}", self.path.display());
        serde_json::to_writer(&mut self.file, value).map_err(|e| LearnerError::Io {
            context: context(),
            source: e.into(),
        })?;
        self.file
            .write_all(b"\n")
            .map_err(LearnerError::io(context()))?;
        self.file.flush().map_err(LearnerError::io(context()))
    }
}

/// One JSON record of an update window.
pub fn update_record(m: &LiveMetrics, replay: Option<&ReplayStats>) -> serde_json::Value {
    let mut v = serde_json::json!({
        "event": "update",
        "unix_s": unix_seconds(),
        "updates": m.updates,
        "loss": m.last_loss,
        "mean_q": m.mean_q,
        "updates_per_second": m.updates_per_second,
        "data_wait_fraction": m.data_wait_fraction,
        "main_version": m.main_version,
        "target_version": m.target_version,
        "policy_lag_mean": m.policy_lag_mean,
        "episodes": m.episodes,
    });
    if let Some(r) = replay {
        v["replay_size"] = r.size.into();
        v["replay_insert_rate"] = r.insert_rate.into();
        v["replay_sample_rate"] = r.sample_rate.into();
        v["replay_insert_blocked_seconds"] = r.insert_blocked_seconds.into();
        v["replay_sample_blocked_seconds"] = r.sample_blocked_seconds.into();
    }
    v
}

/// One JSON record of an episode report.
pub fn episode_record(e: &EpisodeReport) -> serde_json::Value {
    serde_json::json!({
        "event": "episode",
        "unix_s": unix_seconds(),
        "actor_id": e.actor_id,
        "env_id": e.env_id,
        "episode": e.episode,
        "ratio": format!("{}:{}", e.ratio_a, e.ratio_b),
        "accumulated_outflow": e.accumulated_outflow,
        "raw_exits": e.raw_exits,
        "steps": e.steps,
        "epsilon": e.epsilon,
        "weights_version": e.weights_version,
        "seed": e.seed,
    })
}

fn unix_seconds() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// The Prometheus text exposition of the learner's and replay's figures.
pub fn prometheus_text(m: &LiveMetrics, replay: Option<&ReplayStats>) -> String {
    let mut out = String::new();
    let mut metric = |name: &str, kind: &str, help: &str, value: f64| {
        out.push_str(&format!(
            "# HELP pedreg_{name} {help}\n# TYPE pedreg_{name} {kind}\npedreg_{name} {value}\n"
        ));
    };
    metric(
        "learner_updates_total",
        "counter",
        "Double-DQN updates done.",
        m.updates as f64,
    );
    metric(
        "learner_loss",
        "gauge",
        "Loss of the last update.",
        m.last_loss,
    );
    metric(
        "learner_mean_q",
        "gauge",
        "Mean Q(x,u) of the last batch.",
        m.mean_q,
    );
    metric(
        "learner_updates_per_second",
        "gauge",
        "Updates per second over the last window.",
        m.updates_per_second,
    );
    metric(
        "learner_data_wait_fraction",
        "gauge",
        "Share of learner time spent waiting for batches.",
        m.data_wait_fraction,
    );
    metric(
        "learner_data_wait_seconds_total",
        "counter",
        "Seconds the learner waited for batches.",
        m.data_wait_seconds,
    );
    metric(
        "learner_main_version",
        "gauge",
        "Newest published main-weights version.",
        m.main_version as f64,
    );
    metric(
        "learner_target_version",
        "gauge",
        "Newest target-weights version.",
        m.target_version as f64,
    );
    metric(
        "learner_policy_lag_mean",
        "gauge",
        "Learner version minus the version that acted, batch mean.",
        m.policy_lag_mean,
    );
    metric(
        "learner_episodes_total",
        "counter",
        "Episode reports received from actors.",
        m.episodes as f64,
    );
    metric(
        "learner_recent_accumulated_outflow",
        "gauge",
        "Mean accumulated outflow of recent episodes.",
        m.recent_accumulated_outflow,
    );
    if let Some(r) = replay {
        metric("replay_size", "gauge", "Transitions stored.", r.size as f64);
        metric(
            "replay_bytes",
            "gauge",
            "Bytes held by the replay.",
            r.bytes as f64,
        );
        metric(
            "replay_inserted_total",
            "counter",
            "Transitions accepted.",
            r.inserted_total as f64,
        );
        metric(
            "replay_sampled_total",
            "counter",
            "Transitions sampled.",
            r.sampled_total as f64,
        );
        metric(
            "replay_rejected_total",
            "counter",
            "Malformed items refused.",
            r.rejected_total as f64,
        );
        metric(
            "replay_duplicates_total",
            "counter",
            "Resent items dropped because the store held them already.",
            r.duplicates_total as f64,
        );
        metric(
            "replay_insert_rate",
            "gauge",
            "Transitions inserted per second.",
            r.insert_rate,
        );
        metric(
            "replay_sample_rate",
            "gauge",
            "Transitions sampled per second.",
            r.sample_rate,
        );
        metric(
            "replay_insert_blocked_seconds_total",
            "counter",
            "Seconds inserts waited on the rate limiter.",
            r.insert_blocked_seconds,
        );
        metric(
            "replay_sample_blocked_seconds_total",
            "counter",
            "Seconds samples waited on the rate limiter.",
            r.sample_blocked_seconds,
        );
    }
    if !m.evaluation.is_empty() {
        use std::fmt::Write as _;
        let name = "pedreg_learner_eval_percent_of_oracle";
        let _ = writeln!(
            out,
            "# HELP {name} The latest in-training evaluation: the policy's gain as % of the oracle's, per case and start.\n# TYPE {name} gauge"
        );
        for (case, start, percent) in &m.evaluation {
            let start = start.replace('\\', "\\\\").replace('"', "\\\"");
            let _ = writeln!(out, "{name}{{case=\"{case}\",start=\"{start}\"}} {percent}");
        }
    }
    out
}

/// Serves the Prometheus text at `listen` until `cancel` (nothing when `listen` is empty).
pub(crate) async fn start_prometheus(
    listen: &str,
    board: Arc<Board>,
    replay_stats: ReplayStatsFn,
    cancel: CancellationToken,
) -> Result<Option<tokio::task::JoinHandle<()>>, LearnerError> {
    if listen.is_empty() {
        return Ok(None);
    }
    let listen: std::net::SocketAddr = listen.parse().expect("validated");
    let listener = TcpListener::bind(listen)
        .await
        .map_err(LearnerError::io(format!(
            "binding the Prometheus endpoint {listen} (output.prometheus_listen: pass --prometheus ADDR to move it, --prometheus \"\" to turn it off)"
        )))?;
    tracing::info!(addr = %listener.local_addr().map_err(LearnerError::io("prometheus address"))?, "Prometheus text at /metrics");
    Ok(Some(tokio::spawn(serve_prometheus(
        listener,
        board,
        replay_stats,
        cancel,
    ))))
}

/// A minimal HTTP/1.1 responder: `GET /metrics` gets the Prometheus text, anything else 404.
async fn serve_prometheus(
    listener: TcpListener,
    board: Arc<Board>,
    replay_stats: ReplayStatsFn,
    cancel: CancellationToken,
) {
    loop {
        let accepted = tokio::select! {
            a = listener.accept() => a,
            () = cancel.cancelled() => return,
        };
        let Ok((mut stream, _)) = accepted else {
            continue;
        };
        let (board, replay_stats) = (board.clone(), replay_stats.clone());
        tokio::spawn(async move {
            let mut buf = [0u8; 2048];
            let Ok(Ok(n)) =
                tokio::time::timeout(Duration::from_secs(5), stream.read(&mut buf)).await
            else {
                return;
            };
            let request = String::from_utf8_lossy(&buf[..n]);
            let (status, body) = if request.starts_with("GET /metrics") {
                let stats = replay_stats();
                ("200 OK", prometheus_text(&board.metrics(), stats.as_ref()))
            } else {
                ("404 Not Found", "try GET /metrics\n".to_owned())
            };
            let response = format!(
                "HTTP/1.1 {status}\r\nContent-Type: text/plain; version=0.0.4\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                body.len()
            );
            let _ = stream.write_all(response.as_bytes()).await;
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outputs_are_well_formed() {
        let m = LiveMetrics {
            updates: 5,
            last_loss: 0.25,
            ..Default::default()
        };
        let text = prometheus_text(
            &m,
            Some(&ReplayStats {
                size: 9,
                ..Default::default()
            }),
        );
        assert!(text.contains("pedreg_learner_updates_total 5\n"));
        assert!(text.contains("pedreg_replay_size 9\n"));
        let dir = tempfile::tempdir().unwrap();
        let mut lines = JsonLines::open(&dir.path().join("m.jsonl")).unwrap();
        lines.write(&update_record(&m, None)).unwrap();
        lines
            .write(&episode_record(&EpisodeReport::default()))
            .unwrap();
        let text = std::fs::read_to_string(dir.path().join("m.jsonl")).unwrap();
        let parsed: Vec<serde_json::Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(parsed[0]["updates"], 5);
        assert_eq!(parsed[1]["event"], "episode");
    }
}
