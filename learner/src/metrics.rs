//! Metrics outputs: JSON lines and the Prometheus endpoint (`prometheus-client`'s text format
//! served by axum).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use pedreg_proto::v1::{EpisodeReport, ReplayStats};

use axum::http::{StatusCode, header};
use prometheus_client::encoding::prometheus_text::{CONTENT_TYPE, encode};
use prometheus_client::encoding::{EncodeCounterValue, EncodeGaugeValue, EncodeLabelSet};
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::{ConstGauge, Gauge};
use prometheus_client::registry::Registry;
use std::sync::atomic::AtomicU64;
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
        "learning_rate": m.learning_rate,
        "demonstration_share": m.demonstration_share,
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
        "piloted": e.piloted,
        // null: one ratio throughout.
        "switch": e.switch().map(|(at, (a, b))| format!("{a}:{b} at {at} s")),
        // [x, y] in metres to the millimetre (0.4 as an f32 would print as 0.4000000059604645);
        // null from actors that do not report it.
        "robot_start": e.robot_start.map(|p| [p.x, p.y].map(|v| decimals(f64::from(v), 3))),
    })
}

/// `value` rounded to `places` decimal places, for a JSON record a person reads.
pub(crate) fn decimals(value: f64, places: i32) -> f64 {
    let scale = 10f64.powi(places);
    (value * scale).round() / scale
}

fn unix_seconds() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// The Prometheus text exposition (format 0.0.4, through `prometheus-client`) of the learner's
/// and replay's figures, as they are now.
pub fn prometheus_text(m: &LiveMetrics, replay: Option<&ReplayStats>) -> String {
    let mut r = Registry::with_prefix("pedreg");
    // Counters get their `_total` suffix from the encoder; counts stay integers.
    fn counter<N>(r: &mut Registry, name: &str, help: &str, value: N)
    where
        N: EncodeCounterValue + Send + Sync + std::fmt::Debug + 'static,
    {
        r.register(name, help, ConstCounter::new(value));
    }
    fn gauge<N>(r: &mut Registry, name: &str, help: &str, value: N)
    where
        N: EncodeGaugeValue + Send + Sync + std::fmt::Debug + 'static,
    {
        r.register(name, help, ConstGauge::new(value));
    }
    counter(
        &mut r,
        "learner_updates",
        "Double-DQN updates done",
        m.updates,
    );
    gauge(
        &mut r,
        "learner_loss",
        "Loss of the last update",
        m.last_loss,
    );
    gauge(
        &mut r,
        "learner_mean_q",
        "Mean Q(x,u) of the last batch",
        m.mean_q,
    );
    gauge(
        &mut r,
        "learner_learning_rate",
        "Adam learning rate of the last update",
        m.learning_rate,
    );
    gauge(
        &mut r,
        "learner_demonstration_share",
        "Share of the last batch whose action the pilot chose",
        m.demonstration_share,
    );
    gauge(
        &mut r,
        "learner_updates_per_second",
        "Updates per second over the last window",
        m.updates_per_second,
    );
    gauge(
        &mut r,
        "learner_data_wait_fraction",
        "Share of learner time spent waiting for batches",
        m.data_wait_fraction,
    );
    counter(
        &mut r,
        "learner_data_wait_seconds",
        "Seconds the learner waited for batches",
        m.data_wait_seconds,
    );
    gauge(
        &mut r,
        "learner_main_version",
        "Newest published main-weights version",
        m.main_version,
    );
    gauge(
        &mut r,
        "learner_target_version",
        "Newest target-weights version",
        m.target_version,
    );
    gauge(
        &mut r,
        "learner_policy_lag_mean",
        "Learner version minus the version that acted, batch mean",
        m.policy_lag_mean,
    );
    counter(
        &mut r,
        "learner_episodes",
        "Episode reports received from actors",
        m.episodes,
    );
    gauge(
        &mut r,
        "learner_recent_accumulated_outflow",
        "Mean accumulated outflow of recent episodes",
        m.recent_accumulated_outflow,
    );
    if let Some(s) = replay {
        gauge(&mut r, "replay_size", "Transitions stored", s.size);
        gauge(&mut r, "replay_bytes", "Bytes held by the replay", s.bytes);
        counter(
            &mut r,
            "replay_inserted",
            "Transitions accepted",
            s.inserted_total,
        );
        counter(
            &mut r,
            "replay_sampled",
            "Transitions sampled",
            s.sampled_total,
        );
        counter(
            &mut r,
            "replay_rejected",
            "Malformed items refused",
            s.rejected_total,
        );
        counter(
            &mut r,
            "replay_duplicates",
            "Resent items dropped because the store held them already",
            s.duplicates_total,
        );
        gauge(
            &mut r,
            "replay_insert_rate",
            "Transitions inserted per second",
            s.insert_rate,
        );
        gauge(
            &mut r,
            "replay_sample_rate",
            "Transitions sampled per second",
            s.sample_rate,
        );
        counter(
            &mut r,
            "replay_insert_blocked_seconds",
            "Seconds inserts waited on the rate limiter",
            s.insert_blocked_seconds,
        );
        counter(
            &mut r,
            "replay_sample_blocked_seconds",
            "Seconds samples waited on the rate limiter",
            s.sample_blocked_seconds,
        );
    }
    if !m.evaluation.is_empty() {
        let family = Family::<EvalLabels, Gauge<f64, AtomicU64>>::default();
        for (case, start, percent) in &m.evaluation {
            let labels = EvalLabels {
                case: *case,
                start: start.clone(),
            };
            family.get_or_create(&labels).set(*percent);
        }
        r.register(
            "learner_eval_percent_of_oracle",
            "The latest in-training evaluation: the policy's gain as % of the oracle's, per case and start",
            family,
        );
    }
    let mut out = String::new();
    encode(&mut out, &r).expect("writing into a String cannot fail");
    out
}

/// `GET /metrics`: the Prometheus text of the figures at the time of the request; anything
/// else 404.
fn prometheus_app(board: Arc<Board>, replay_stats: ReplayStatsFn) -> axum::Router {
    let scrape = move || {
        let body = prometheus_text(&board.metrics(), replay_stats().as_ref());
        async move { ([(header::CONTENT_TYPE, CONTENT_TYPE)], body) }
    };
    axum::Router::new()
        .route("/metrics", axum::routing::get(scrape))
        .fallback(|| async { (StatusCode::NOT_FOUND, "try GET /metrics\n") })
}

/// The labels of one in-training evaluation figure.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct EvalLabels {
    case: u32,
    start: String,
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
    let app = prometheus_app(board, replay_stats);
    Ok(Some(tokio::spawn(async move {
        let served = axum::serve(listener, app)
            .with_graceful_shutdown(cancel.cancelled_owned())
            .await;
        if let Err(error) = served {
            tracing::warn!(%error, "the Prometheus endpoint stopped");
        }
    })))
}

#[cfg(test)]
mod tests {
    use super::*;
    use pedreg_proto::v1::Position;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    /// One HTTP/1.1 request to `addr`; the whole response.
    async fn http_get(addr: std::net::SocketAddr, path: &str) -> String {
        let mut stream = tokio::net::TcpStream::connect(addr).await.unwrap();
        let request = format!("GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n");
        stream.write_all(request.as_bytes()).await.unwrap();
        let mut response = String::new();
        stream.read_to_string(&mut response).await.unwrap();
        response
    }

    #[tokio::test]
    async fn the_endpoint_serves_the_text_at_metrics_only() {
        let board = Board::new(pedreg_proto::NetConfig::paper(36));
        let stats: ReplayStatsFn = Arc::new(|| {
            Some(ReplayStats {
                inserted_total: 42,
                ..Default::default()
            })
        });
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let cancel = CancellationToken::new();
        let server = tokio::spawn(
            axum::serve(listener, prometheus_app(board, stats))
                .with_graceful_shutdown(cancel.clone().cancelled_owned())
                .into_future(),
        );
        let ok = http_get(addr, "/metrics").await;
        assert!(ok.starts_with("HTTP/1.1 200 OK"), "{ok}");
        assert!(ok.contains("text/plain; version=0.0.4"), "{ok}");
        assert!(ok.contains("pedreg_replay_inserted_total 42\n"), "{ok}");
        let missing = http_get(addr, "/other").await;
        assert!(missing.starts_with("HTTP/1.1 404"), "{missing}");
        cancel.cancel();
        server.await.unwrap().unwrap();
    }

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
        assert!(
            text.contains("# TYPE pedreg_learner_updates_total counter\n"),
            "{text}"
        );
        assert!(text.contains("pedreg_learner_updates_total 5\n"), "{text}");
        assert!(
            text.contains("# HELP pedreg_learner_loss Loss of the last update.\n"),
            "{text}"
        );
        assert!(text.contains("pedreg_replay_size 9\n"), "{text}");
        let evaluated = LiveMetrics {
            evaluation: vec![(2, "[0.4, 2]".into(), 87.5)],
            ..Default::default()
        };
        let text = prometheus_text(&evaluated, None);
        assert!(
            text.contains(
                "pedreg_learner_eval_percent_of_oracle{case=\"2\",start=\"[0.4, 2]\"} 87.5\n"
            ),
            "{text}"
        );
        let dir = tempfile::tempdir().unwrap();
        let mut lines = JsonLines::open(&dir.path().join("m.jsonl")).unwrap();
        lines.write(&update_record(&m, None)).unwrap();
        lines
            .write(&episode_record(&EpisodeReport::default()))
            .unwrap();
        let started = EpisodeReport {
            robot_start: Some(Position { x: 0.4, y: 7.4 }),
            ..Default::default()
        };
        lines.write(&episode_record(&started)).unwrap();
        let text = std::fs::read_to_string(dir.path().join("m.jsonl")).unwrap();
        let parsed: Vec<serde_json::Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(parsed[0]["updates"], 5);
        assert_eq!(parsed[1]["event"], "episode");
        assert!(parsed[1]["robot_start"].is_null(), "{}", parsed[1]);
        assert_eq!(parsed[2]["robot_start"], serde_json::json!([0.4, 7.4]));
    }
}
