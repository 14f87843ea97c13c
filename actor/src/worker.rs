//! One actor process: K simulator environments, ε-greedy actions from the newest main weights,
//! every transition streamed to the replay, every finished episode reported.
//!
//! The simulation loop never waits for weights: a background task follows the learner's weights
//! subscription and hands each new network over through a slot the loop checks once per decision.

use crate::schedule::{EpsilonSchedule, episode_seed};
use crate::supervisor::{HEARTBEAT, Heartbeat};
use anyhow::{Context, bail};
use pedreg_proto::v1::{
    EpisodeReport, Frame, InsertRequest, Transition, WeightsKind, insert_request::Item,
};
use pedreg_qnet::QNet;
use pedreg_sim::{Action, Env, Ratio, RobotMode, Scenario, SimConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Which transport carries transitions to the replay.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Transport {
    /// iceoryx2 shared memory: the learner is on this host.
    Shm,
    /// gRPC client streaming: the learner is anywhere.
    Grpc,
}

/// Everything one worker needs; built and validated by the binary.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// The actor id: `first_index` + this process's place on its host.
    pub index: u32,
    /// The host's first actor id (`actor --first-index`); ε uses `index - first_index` of `count`.
    pub first_index: u32,
    pub count: u32,
    pub learner: String,
    pub token: Option<String>,
    /// PEM CA certificate of a TLS learner (`--tls-ca`).
    pub tls_ca: Option<Vec<u8>>,
    pub transport: Transport,
    pub shm_service: String,
    pub envs: u32,
    pub run_seed: u64,
    pub seconds: u32,
    /// The simulator's parameters, by name.
    pub calibration: pedreg_sim::Calibration,
    pub schedule: EpsilonSchedule,
    /// Stop after this many episodes per environment (0: run until stopped).
    pub max_episodes: u64,
}

/// Where the time of a worker goes, summed since start.
#[derive(Debug, Default, Clone, Copy)]
pub struct StageTimes {
    /// `Env::step`: the physics and the rendering of the next observation.
    pub step: Duration,
    /// The rendering part of `step`, estimated by timing a re-render every
    /// [`RENDER_SAMPLE_EVERY`] steps (the simulator is pure and keeps no timers).
    pub render: Duration,
    pub infer: Duration,
    pub send: Duration,
    pub steps: u64,
}

/// One step in this many has its rendering timed; the cost of the extra render is 1/16 of
/// rendering, itself a small share of a step.
pub const RENDER_SAMPLE_EVERY: u64 = 16;

impl StageTimes {
    /// Shares of (simulation, rendering, inference, sending) in the time of these four.
    pub fn shares(&self) -> [f64; 4] {
        let simulate = self.step.saturating_sub(self.render);
        let parts = [simulate, self.render, self.infer, self.send].map(|d| d.as_secs_f64());
        let total = parts.iter().sum::<f64>().max(1e-12);
        parts.map(|p| p / total)
    }
}

/// The newest network from the subscription, waiting to be picked up by the loop.
/// A newer network waiting for the loop: its version, when the learner published it (Unix ms,
/// 0 if unknown), and the network.
type Slot = Arc<Mutex<Option<(u64, u64, QNet)>>>;

/// Runs until `stop` is set (after finishing the in-flight transition) or `max_episodes` ran.
pub fn run(config: WorkerConfig, stop: Arc<AtomicBool>) -> anyhow::Result<StageTimes> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .context("cannot start the actor's I/O runtime")?;
    // Many actor processes share the cores: one intra-op thread each avoids oversubscription.
    tch::set_num_threads(1);
    let seed = crate::schedule::actor_seed(config.run_seed, config.index);
    tracing::info!(
        actor = config.index,
        seed,
        run_seed = config.run_seed,
        calibration = %config.calibration,
        "actor seed"
    );

    let (version, net) = runtime.block_on(first_weights(&config, &stop))?;
    let Some(mut net) = net else {
        return Ok(StageTimes::default());
    };
    let mut version = version;
    let resolution = net.config().input_size;
    let slot: Slot = Arc::new(Mutex::new(None));
    runtime.spawn(follow_weights(
        config.clone(),
        version,
        slot.clone(),
        stop.clone(),
    ));

    let mut sink = runtime.block_on(Sink::connect(&config, &stop))?;
    let mut envs = (0..config.envs)
        .map(|_| {
            Env::new(SimConfig {
                params: config.calibration.params(),
                resolution,
            })
        })
        .collect::<Result<Vec<_>, _>>()
        .context("cannot build the simulator")?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut times = StageTimes::default();
    let mut sent = 0u64;
    let mut last_beat = Instant::now() - Duration::from_secs(1);
    let frame_bytes = (3 * resolution * resolution) as usize;
    let mut batch = vec![0u8; frame_bytes * envs.len()];
    let mut render_scratch = vec![0u8; frame_bytes];

    'episodes: for episode in 0.. {
        if config.max_episodes > 0 && episode >= config.max_episodes {
            break;
        }
        // ε by the process's place on this host (0 .. count), ids and seeds by the actor id.
        let local = config.index - config.first_index;
        let epoch = episode * u64::from(config.count) + u64::from(local);
        let epsilon = config.schedule.epsilon(local, config.count, epoch) as f32;
        let mut starts = Vec::with_capacity(envs.len());
        for (env_id, env) in envs.iter_mut().enumerate() {
            let env_seed = episode_seed(seed, env_id as u32, episode);
            let mut scenario_rng = ChaCha8Rng::seed_from_u64(env_seed);
            let ratio = Ratio::TRAINING[scenario_rng.random_range(0..Ratio::TRAINING.len())];
            let x = scenario_rng.random_range(0..=20u32) as f32 * 0.2;
            let y = scenario_rng.random_range(0..=40u32) as f32 * 0.2;
            let scenario = Scenario::with_ratio(ratio)
                .robot(RobotMode::Controlled { x, y })
                .seconds(config.seconds);
            let first = env.reset(env_seed, &scenario).context("simulator reset")?;
            batch[env_id * frame_bytes..(env_id + 1) * frame_bytes].copy_from_slice(first);
            starts.push((ratio, env_seed));
        }
        let mut acted = vec![version; envs.len()];
        for step in 0..config.seconds {
            if stop.load(Ordering::Relaxed) {
                break 'episodes;
            }
            if let Some((new_version, published_ms, new_net)) =
                slot.lock().expect("slot lock").take()
            {
                tracing::debug!(
                    actor = config.index,
                    version = new_version,
                    "switched to new weights"
                );
                version = new_version;
                net = new_net;
                if published_ms > 0 {
                    heartbeat_adopted(version, unix_ms().saturating_sub(published_ms));
                }
            }
            let started = Instant::now();
            let q = net.q_values(&batch, envs.len());
            times.infer += started.elapsed();
            for (env_id, env) in envs.iter_mut().enumerate() {
                let action = if rng.random::<f32>() < epsilon {
                    Action::ALL[rng.random_range(0..4)]
                } else {
                    greedy(&q[env_id * 4..env_id * 4 + 4])
                };
                let observation = (step == 0).then(|| {
                    frame(
                        &batch[env_id * frame_bytes..(env_id + 1) * frame_bytes],
                        resolution,
                    )
                });
                let started = Instant::now();
                let outcome = env.step(action);
                times.step += started.elapsed();
                batch[env_id * frame_bytes..(env_id + 1) * frame_bytes]
                    .copy_from_slice(outcome.observation);
                let (reward, outcome_done, info) = (outcome.reward, outcome.done, outcome.info);
                if times.steps % RENDER_SAMPLE_EVERY == 0 {
                    let started = Instant::now();
                    pedreg_sim::render_into(&env.frame(), resolution, &mut render_scratch)
                        .context("re-render for timing")?;
                    times.render += started.elapsed() * RENDER_SAMPLE_EVERY as u32;
                }
                acted[env_id] = acted[env_id].max(version);
                let transition = Transition {
                    actor_id: config.index,
                    env_id: env_id as u32,
                    episode,
                    step,
                    observation,
                    action: action.index(),
                    reward,
                    next_observation: Some(frame(
                        &batch[env_id * frame_bytes..(env_id + 1) * frame_bytes],
                        resolution,
                    )),
                    done: outcome_done || step + 1 == config.seconds,
                    weights_version: version,
                    epsilon,
                };
                let done = transition.done;
                let started = Instant::now();
                let delivered = runtime.block_on(sink.send(InsertRequest {
                    item: Some(Item::Transition(transition)),
                }));
                times.send += started.elapsed();
                if let Err(error) = delivered {
                    // The replay went away (a learner restart): its episode state is gone, so
                    // reconnect and start fresh episodes rather than send orphaned steps.
                    tracing::warn!(actor = config.index, %error, "lost the replay; reconnecting");
                    sink = runtime.block_on(Sink::connect(&config, &stop))?;
                    continue 'episodes;
                }
                times.steps += 1;
                sent += 1;
                if done {
                    let (ratio, env_seed) = starts[env_id];
                    let report = EpisodeReport {
                        actor_id: config.index,
                        env_id: env_id as u32,
                        episode,
                        ratio_a: ratio.a,
                        ratio_b: ratio.b,
                        accumulated_outflow: info.accumulated_outflow,
                        raw_exits: info.raw_exits_total,
                        steps: step + 1,
                        epsilon,
                        weights_version: acted[env_id],
                        seed: env_seed,
                    };
                    tracing::info!(
                        actor = config.index,
                        env = env_id,
                        episode,
                        ratio = %ratio,
                        accumulated_outflow = info.accumulated_outflow,
                        raw_exits = info.raw_exits_total,
                        epsilon,
                        "episode done"
                    );
                    if let Err(error) = runtime.block_on(sink.send(InsertRequest {
                        item: Some(Item::Episode(report)),
                    })) {
                        tracing::warn!(actor = config.index, %error, "lost the replay; reconnecting");
                        sink = runtime.block_on(Sink::connect(&config, &stop))?;
                        continue 'episodes;
                    }
                }
            }
            if last_beat.elapsed() >= Duration::from_millis(200) {
                heartbeat(sent, &times);
                last_beat = Instant::now();
            }
        }
        log_times(config.index, &times);
    }
    heartbeat(sent, &times);
    runtime.block_on(sink.finish());
    Ok(times)
}

fn greedy(q: &[f32]) -> Action {
    let best = q
        .iter()
        .enumerate()
        .fold((0, f32::NEG_INFINITY), |best, (i, &v)| {
            if v > best.1 { (i, v) } else { best }
        });
    Action::ALL[best.0]
}

fn frame(data: &[u8], resolution: u32) -> Frame {
    Frame {
        channels: 3,
        height: resolution,
        width: resolution,
        data: data.to_vec(),
    }
}

fn heartbeat(sent: u64, t: &StageTimes) {
    let ns = |d: Duration| d.as_nanos() as u64;
    let beat = Heartbeat {
        transitions: sent,
        step_ns: ns(t.step),
        render_ns: ns(t.render),
        infer_ns: ns(t.infer),
        send_ns: ns(t.send),
    };
    let mut out = std::io::stdout().lock();
    // A closed stdout means the supervisor is gone; the worker carries on regardless.
    let _ = writeln!(out, "{}", beat.line());
    let _ = out.flush();
}

fn log_times(index: u32, t: &StageTimes) {
    let [simulate, render, infer, send] = t.shares();
    tracing::info!(
        actor = index,
        steps = t.steps,
        simulate_share = simulate,
        render_share = render,
        infer_share = infer,
        send_share = send,
        "actor time split"
    );
}

/// Retries with exponential backoff, saying so once per `interval`, until `stop`.
struct Retry {
    delay: Duration,
    last_said: Option<Instant>,
}

impl Retry {
    const MAX: Duration = Duration::from_secs(2);
    const INTERVAL: Duration = Duration::from_secs(10);

    fn new() -> Self {
        Self {
            delay: Duration::from_millis(100),
            last_said: None,
        }
    }

    async fn wait(&mut self, index: u32, what: &str, error: impl std::fmt::Display) {
        let error = error.to_string();
        if self.last_said.is_none_or(|t| t.elapsed() >= Self::INTERVAL) {
            tracing::warn!(actor = index, %error, retry_in = ?self.delay, "{what}; retrying");
            self.last_said = Some(Instant::now());
        }
        // Waiting is not hanging: keep the supervisor's hang detector quiet.
        heartbeat_waiting();
        tokio::time::sleep(self.delay).await;
        self.delay = (self.delay * 2).min(Self::MAX);
    }
}

/// Tells the supervisor the loop now acts with `version`, `delay_ms` after the learner published
/// it (the policy lag in time; see [`crate::supervisor::Heartbeat::parse_adopted`]).
fn heartbeat_adopted(version: u64, delay_ms: u64) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{HEARTBEAT} adopted {version} {delay_ms}");
    let _ = out.flush();
}

/// Milliseconds since the Unix epoch (0 if the clock is before it).
fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

fn heartbeat_waiting() {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{HEARTBEAT} waiting");
    let _ = out.flush();
}

async fn fetch(config: &WorkerConfig, min_version: u64) -> anyhow::Result<(u64, QNet)> {
    let channel =
        pedreg_proto::client::connect_with_ca(&config.learner, config.tls_ca.as_deref()).await?;
    let mut client = pedreg_proto::client::learner_client(channel);
    let (info, blob) = pedreg_proto::client::fetch_weights(
        &mut client,
        WeightsKind::WeightsMain,
        min_version,
        config.token.as_deref(),
    )
    .await?;
    let net = QNet::from_safetensors(&blob, tch::Device::Cpu)?;
    Ok((info.version, net))
}

/// The first weights, retried until the learner answers; `None` if stopped before.
async fn first_weights(
    config: &WorkerConfig,
    stop: &AtomicBool,
) -> anyhow::Result<(u64, Option<QNet>)> {
    let mut retry = Retry::new();
    loop {
        if stop.load(Ordering::Relaxed) {
            return Ok((0, None));
        }
        match fetch(config, 0).await {
            Ok((version, net)) => {
                tracing::info!(actor = config.index, version, learner = %config.learner, "got weights");
                return Ok((version, Some(net)));
            }
            Err(error) => {
                retry
                    .wait(config.index, "learner unreachable", &error)
                    .await
            }
        }
    }
}

/// Follows the weights subscription forever, reconnecting after errors.
async fn follow_weights(config: WorkerConfig, mut version: u64, slot: Slot, stop: Arc<AtomicBool>) {
    use tokio_stream::StreamExt;
    let mut retry = Retry::new();
    while !stop.load(Ordering::Relaxed) {
        let stream = async {
            let channel =
                pedreg_proto::client::connect_with_ca(&config.learner, config.tls_ca.as_deref())
                    .await?;
            let client = pedreg_proto::client::learner_client(channel);
            anyhow::Ok(pedreg_proto::client::subscribe_weights(
                client,
                WeightsKind::WeightsMain,
                version,
                config.token.clone(),
            ))
        }
        .await;
        let mut stream = match stream {
            Ok(stream) => stream,
            Err(error) => {
                retry
                    .wait(config.index, "weights subscription failed", &error)
                    .await;
                continue;
            }
        };
        while let Some(item) = stream.next().await {
            match item.map_err(anyhow::Error::from).and_then(|(info, blob)| {
                Ok((
                    info.version,
                    info.published_unix_ms,
                    QNet::from_safetensors(&blob, tch::Device::Cpu)?,
                ))
            }) {
                Ok((new_version, published_ms, net)) if new_version > version => {
                    version = new_version;
                    *slot.lock().expect("slot lock") = Some((new_version, published_ms, net));
                    retry = Retry::new();
                }
                Ok(_) => {}
                Err(error) => {
                    retry
                        .wait(config.index, "weights subscription broke", &error)
                        .await;
                    break;
                }
            }
        }
    }
}

/// The replay connection of the chosen transport.
enum Sink {
    Shm(Box<pedreg_replay::ShmSink>),
    Grpc(pedreg_replay::GrpcSink),
}

impl Sink {
    async fn connect(config: &WorkerConfig, stop: &AtomicBool) -> anyhow::Result<Self> {
        let mut retry = Retry::new();
        loop {
            if stop.load(Ordering::Relaxed) {
                bail!("stopped before the replay was reachable");
            }
            let sink = match config.transport {
                Transport::Shm => {
                    pedreg_replay::ShmSink::connect(&config.shm_service, config.index)
                        .map(|sink| Sink::Shm(Box::new(sink)))
                }
                Transport::Grpc => pedreg_replay::GrpcSink::connect(
                    &config.learner,
                    config.token.clone(),
                    config.tls_ca.as_deref(),
                )
                .await
                .map(Sink::Grpc),
            };
            match sink {
                Ok(sink) => return Ok(sink),
                Err(error) => retry.wait(config.index, "replay unreachable", error).await,
            }
        }
    }

    async fn send(&mut self, item: InsertRequest) -> anyhow::Result<()> {
        let result = match self {
            Sink::Shm(sink) => sink.send(item),
            Sink::Grpc(sink) => sink.send(item).await,
        };
        result.map_err(anyhow::Error::from)
    }

    async fn finish(self) {
        if let Sink::Grpc(sink) = self
            && let Err(error) = sink.finish().await
        {
            tracing::warn!(%error, "closing the insert stream");
        }
    }
}
