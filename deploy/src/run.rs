//! `deploy run`: the online planner's loop. One image in from the simulator or a PNG source,
//! one decision out per period, with the weights replaced whenever the learner publishes newer
//! ones (and the last good ones kept when it cannot be reached).

use crate::{
    BackendKind, DeployError, FeedConfig, FeedStatus, FrameSource, Planner, PngDir, PngStream,
    RemotePlanner, WeightsFeed,
};
use pedreg_sim::{Calibration, Env, Ratio, RobotMode, Scenario, SimConfig};
use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Where the decisions come from.
#[derive(Debug, Clone)]
pub enum Brain {
    /// The network here, from a safetensors file.
    File { backend: BackendKind, path: PathBuf },
    /// The network here, with the learner's weights (get, then subscribe). `wait` bounds the
    /// wait for the first weights (`None`: forever).
    Learner {
        backend: BackendKind,
        feed: FeedConfig,
        wait: Option<Duration>,
    },
    /// The learner's planner RPC, one call per decision.
    Remote(FeedConfig),
}

/// The episode `deploy run` drives when it plans on the simulator's frames.
#[derive(Debug, Clone, Copy)]
pub struct SimSource {
    pub ratio: Ratio,
    /// The robot's start in metres, on the 0.2 m grid.
    pub start: (f32, f32),
    pub seed: u64,
    pub calibration: Calibration,
    pub seconds: u32,
}

/// Where the images come from.
#[derive(Debug, Clone)]
pub enum ImageSource {
    Sim(SimSource),
    /// PNG files in name order; `follow` keeps watching for new ones.
    PngDir {
        dir: PathBuf,
        follow: bool,
    },
    /// PNG files on standard input.
    PngStream,
}

/// Everything `deploy run` needs, checked before anything starts.
#[derive(Debug, Clone)]
pub struct RunConfig {
    pub brain: Brain,
    pub source: ImageSource,
    /// Image side for the remote planner (a local one takes its network's input size).
    pub resolution: u32,
    /// Time between decisions (zero: as fast as possible).
    pub period: Duration,
    /// Stop after this many decisions (0: when the source ends).
    pub steps: u64,
    /// One JSON object per decision instead of a text line.
    pub json: bool,
}

enum Source {
    Sim { env: Box<Env>, steps_left: u32 },
    Frames(Box<dyn FrameSource>),
}

enum Decider {
    Local(Planner),
    Remote(Box<RemotePlanner>),
}

/// Plans until the source ends or `steps` decisions are made: decisions go to `out`, notices
/// (refused frames, an unreachable learner, the episode's end) to `notes`.
pub fn run(
    config: &RunConfig,
    out: &mut dyn Write,
    notes: &mut dyn Write,
) -> Result<(), DeployError> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(DeployError::Runtime)?;
    let mut feed = None;
    let mut decider = match &config.brain {
        Brain::Remote(feed_config) => {
            let _guard = runtime.enter();
            Decider::Remote(Box::new(RemotePlanner::new(
                feed_config.clone(),
                Duration::from_secs(2),
            )?))
        }
        Brain::File { backend, path } => Decider::Local(Planner::from_file(*backend, path)?),
        Brain::Learner {
            backend,
            feed: feed_config,
            wait,
        } => {
            let addr = feed_config.addr.clone();
            let mut f = {
                let _guard = runtime.enter();
                WeightsFeed::spawn(feed_config.clone())
            };
            tracing::info!(%addr, "waiting for the first weights from the learner");
            let first = runtime.block_on(async {
                let fut = f.wait_for_version(0);
                match wait {
                    None => Ok(fut.await),
                    Some(wait) => tokio::time::timeout(*wait, fut).await,
                }
            });
            let first = first.map_err(|_| DeployError::NoWeights {
                addr: addr.clone(),
                seconds: wait.unwrap_or_default().as_secs(),
                feed: format!("{:?}", f.status()),
            })?;
            let planner = Planner::from_safetensors(
                *backend,
                &first.blob,
                first.network.as_ref(),
                first.version,
            )?;
            tracing::info!(version = first.version, backend = %backend, "planning with the learner's weights");
            feed = Some(f);
            Decider::Local(planner)
        }
    };
    let size = match &decider {
        Decider::Local(p) => p.config().input_size,
        Decider::Remote(_) => config.resolution,
    };
    let mut source = match &config.source {
        ImageSource::Sim(sim) => {
            let (x, y) = sim.start;
            let scenario = Scenario::with_ratio(sim.ratio)
                .robot(RobotMode::Controlled { x, y })
                .seconds(sim.seconds);
            let mut env = Env::new(SimConfig {
                params: sim.calibration.params(),
                resolution: size,
            })?;
            env.reset(sim.seed, &scenario)?;
            Source::Sim {
                env: Box::new(env),
                steps_left: sim.seconds,
            }
        }
        ImageSource::PngDir { dir, follow } => {
            let mut d = PngDir::open(dir, size)?;
            if *follow {
                d = d.follow(Duration::from_millis(100));
            }
            Source::Frames(Box::new(d))
        }
        ImageSource::PngStream => Source::Frames(Box::new(PngStream::new(std::io::stdin(), size))),
    };
    let write = |result: std::io::Result<()>| result.map_err(DeployError::Output);
    let mut next_tick = Instant::now();
    let mut t = 0u64;
    let mut last_status = None;
    loop {
        if config.steps > 0 && t >= config.steps {
            break;
        }
        // Newer weights from the learner replace the planner's; bad ones are refused.
        if let (Some(f), Decider::Local(planner)) = (&feed, &mut decider) {
            if let Some(r) = f.latest()
                && r.version > planner.version()
            {
                match planner.replace(&r.blob, r.network.as_ref(), r.version) {
                    Ok(()) => tracing::info!(version = r.version, "planning with new weights"),
                    Err(e) => {
                        tracing::error!(version = r.version, error = %e, "new weights refused; keeping the last good ones")
                    }
                }
            }
            let status = f.status();
            if last_status.as_ref() != Some(&status) {
                if let FeedStatus::Unreachable {
                    last_version,
                    error,
                    ..
                } = &status
                {
                    write(writeln!(
                        notes,
                        "learner unreachable ({error}); planning on the last good weights v{}",
                        last_version.unwrap_or(planner.version())
                    ))?;
                }
                last_status = Some(status);
            }
        }
        let (name, image) = match &mut source {
            Source::Sim { env, steps_left } => {
                if *steps_left == 0 {
                    break;
                }
                (format!("sim t={t}"), env.observation().to_vec())
            }
            Source::Frames(frames) => match frames.next_frame() {
                None => break,
                Some(Ok(f)) => (f.name, f.data),
                Some(Err(e)) => {
                    write(writeln!(notes, "refused: {e}"))?;
                    continue;
                }
            },
        };
        let started = Instant::now();
        let decision = match &mut decider {
            Decider::Local(p) => p.decide(&image),
            Decider::Remote(r) => runtime.block_on(r.plan(&image, size)),
        };
        let latency = started.elapsed();
        let stale = matches!(last_status, Some(FeedStatus::Unreachable { .. }));
        match &decision {
            Ok(d) if config.json => write(writeln!(
                out,
                "{}",
                serde_json::json!({
                    "t": t, "frame": name, "action": d.action_name(), "q_values": d.q_values,
                    "weights_version": d.weights_version, "latency_ms": latency.as_secs_f64() * 1e3,
                    "learner_unreachable": stale,
                })
            ))?,
            Ok(d) => write(writeln!(
                out,
                "t={t} frame={name} action={} q=[{}] weights=v{} latency={:.2}ms{}",
                d.action_name(),
                d.q_values
                    .iter()
                    .map(|q| format!("{q:.4}"))
                    .collect::<Vec<_>>()
                    .join(", "),
                d.weights_version,
                latency.as_secs_f64() * 1e3,
                if stale {
                    " (learner unreachable: last good weights)"
                } else {
                    ""
                }
            ))?,
            Err(e) => write(writeln!(notes, "t={t} frame={name}: no decision: {e}"))?,
        }
        if let Source::Sim { env, steps_left } = &mut source {
            // The simulator's own frames always fit the network; a failure here is a bug.
            let d = decision?;
            let action = pedreg_sim::Action::from_index(d.action as u32)
                .expect("the planner decides one of the four actions");
            let step = env.step(action);
            *steps_left -= 1;
            if step.done {
                write(writeln!(
                    notes,
                    "episode done: accumulated outflow {:.1}, raw exits {}",
                    step.info.accumulated_outflow, step.info.raw_exits_total
                ))?;
                *steps_left = 0;
            }
        }
        t += 1;
        if !config.period.is_zero() {
            next_tick += config.period;
            let now = Instant::now();
            if next_tick > now {
                std::thread::sleep(next_tick - now);
            } else {
                next_tick = now;
            }
        }
    }
    drop(feed);
    Ok(())
}
