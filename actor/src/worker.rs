//! One actor process: K simulator environments, ε-greedy actions from the newest main weights,
//! every transition streamed to the replay, every finished episode reported.
//!
//! The simulation loop never waits for weights: a background task follows the learner's weights
//! subscription and hands each new network over through a handoff the loop checks once per
//! decision.

use crate::ActorError;
use crate::demonstrations::Demonstrations;
use crate::schedule::{EpsilonSchedule, episode_seed, select_action};
use crate::shaping::Shaping;
use crate::starts::draw_start;
use crate::supervisor::Heartbeat;
use crate::switching::draw_switch;
use pedreg_proto::v1::{
    EpisodeReport, Frame, InsertRequest, Position, WeightsKind, insert_request::Item,
};
use pedreg_qnet::QNet;
use pedreg_replay::{FrameRef, ReplayError, TransitionMeta};
use pedreg_sim::{Env, Ratio, RobotMode, Scenario, SimConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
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
    /// Stop before this episode number (0: run until stopped).
    pub max_episodes: u64,
    /// The first episode's number (`--first-episode`).
    pub first_episode: u64,
    /// Episodes the HRI map's pilot drives instead of the network (`--pilot-share`).
    pub demonstrations: Option<Arc<Demonstrations>>,
    /// Share of the episodes whose ratio switches once (`--switch-share`).
    pub switch_share: f64,
    /// Share of the episodes that start near one of the paper's starts (`--paper-start-share`).
    pub paper_start_share: f64,
    /// The reward shaping by the maps (`--shaping`); `None`: the rewards are the outflow.
    pub shaping: Option<Arc<Shaping>>,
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
/// How often a send blocked on a full queue looks at the stop flag.
const STOP_POLL: Duration = Duration::from_millis(100);

impl StageTimes {
    /// Shares of (simulation, rendering, inference, sending) in the time of these four.
    pub fn shares(&self) -> [f64; 4] {
        let simulate = self.step.saturating_sub(self.render);
        let parts = [simulate, self.render, self.infer, self.send].map(|d| d.as_secs_f64());
        let total = parts.iter().sum::<f64>().max(1e-12);
        parts.map(|p| p / total)
    }
}

/// A newer network waiting for the loop: its version, when the learner published it (Unix ms,
/// 0 if unknown), and the network. The subscription task fills it; the loop empties it.
type WeightsHandoff = Arc<Mutex<Option<(u64, u64, QNet)>>>;

/// Runs until `stop` is set (after finishing the in-flight transition) or `max_episodes` ran.
pub fn run(config: WorkerConfig, stop: Arc<AtomicBool>) -> Result<StageTimes, ActorError> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(ActorError::Runtime)?;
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

    let (version, net) = runtime.block_on(first_weights(&config, &stop));
    let Some(net) = net else {
        return Ok(StageTimes::default());
    };
    let handoff: WeightsHandoff = Arc::new(Mutex::new(None));
    runtime.spawn(follow_weights(
        config.clone(),
        version,
        handoff.clone(),
        stop.clone(),
    ));
    let sink = runtime.block_on(Sink::connect(&config, &stop))?;
    let mut worker = Worker::new(config, runtime, stop, seed, (version, net), handoff, sink)?;

    for episode in worker.config.first_episode.. {
        if worker.config.max_episodes > 0 && episode >= worker.config.max_episodes {
            break;
        }
        match worker.run_episode(episode)? {
            EpisodeEnd::Finished => log_times(worker.config.index, &worker.times),
            EpisodeEnd::Stopped => break,
            EpisodeEnd::ReplayLost => worker.reconnect()?,
        }
    }
    Ok(worker.finish())
}

/// How [`Worker::run_episode`] ended.
enum EpisodeEnd {
    /// Every environment ran its episode.
    Finished,
    /// `stop` was set.
    Stopped,
    /// A send failed: the replay refused the stream (after a learner restart, say, it lost the
    /// episodes' earlier steps), so the worker reconnects and starts fresh episodes rather than
    /// send orphaned steps. A merely broken stream does not end here: the gRPC sink resends.
    ReplayLost,
}

/// The current frame of every environment, end to end: the batched-inference input.
struct Frames {
    bytes: Vec<u8>,
    frame_bytes: usize,
}

impl Frames {
    fn new(envs: usize, resolution: u32) -> Self {
        let frame_bytes = (3 * resolution * resolution) as usize;
        Self {
            bytes: vec![0; frame_bytes * envs],
            frame_bytes,
        }
    }

    fn of(&self, env_id: usize) -> &[u8] {
        &self.bytes[env_id * self.frame_bytes..(env_id + 1) * self.frame_bytes]
    }

    fn of_mut(&mut self, env_id: usize) -> &mut [u8] {
        &mut self.bytes[env_id * self.frame_bytes..(env_id + 1) * self.frame_bytes]
    }
}

/// One actor process's state between steps.
struct Worker {
    config: WorkerConfig,
    runtime: tokio::runtime::Runtime,
    stop: Arc<AtomicBool>,
    seed: u64,
    /// The weights acting now and their version.
    version: u64,
    net: QNet,
    handoff: WeightsHandoff,
    sink: Sink,
    resolution: u32,
    envs: Vec<Env>,
    frames: Frames,
    render_scratch: Vec<u8>,
    /// The action draws: one stream per actor, from its seed.
    rng: ChaCha8Rng,
    times: StageTimes,
    sent: u64,
    /// The episode in progress, for the heartbeat.
    episode: u64,
    last_beat: Instant,
}

/// The episode every environment is in.
struct Episode {
    number: u64,
    epsilon: f32,
    /// Where each environment's episode started, for its report.
    starts: Vec<EpisodeStart>,
    /// The newest weights version that acted in each environment's episode.
    acted: Vec<u64>,
}

/// Where an environment's episode started, for its report.
#[derive(Clone, Copy)]
struct EpisodeStart {
    /// The episode's ratio and its switch, if any.
    scenario: Scenario,
    seed: u64,
    /// The pilot drives this episode.
    piloted: bool,
}

impl EpisodeStart {
    /// Where the robot began, for the report (`None` for an episode without a robot).
    fn robot_start(&self) -> Option<Position> {
        match self.scenario.robot {
            RobotMode::Controlled { x, y } | RobotMode::Fixed { x, y } => Some(Position { x, y }),
            RobotMode::Absent => None,
        }
    }
}

impl Worker {
    fn new(
        config: WorkerConfig,
        runtime: tokio::runtime::Runtime,
        stop: Arc<AtomicBool>,
        seed: u64,
        (version, net): (u64, QNet),
        handoff: WeightsHandoff,
        sink: Sink,
    ) -> Result<Self, ActorError> {
        let resolution = net.config().input_size;
        let envs = (0..config.envs)
            .map(|_| {
                Env::new(SimConfig {
                    params: config.calibration.params(),
                    resolution,
                })
            })
            .collect::<Result<Vec<_>, _>>()
            .map_err(ActorError::sim("cannot build the simulator"))?;
        let frames = Frames::new(envs.len(), resolution);
        let render_scratch = vec![0u8; frames.frame_bytes];
        let first_episode = config.first_episode;
        Ok(Self {
            config,
            runtime,
            stop,
            seed,
            version,
            net,
            handoff,
            sink,
            resolution,
            envs,
            frames,
            render_scratch,
            rng: ChaCha8Rng::seed_from_u64(seed),
            times: StageTimes::default(),
            sent: 0,
            episode: first_episode,
            last_beat: Instant::now() - Duration::from_secs(1),
        })
    }

    /// One episode of every environment, a decision of all of them per simulated second.
    fn run_episode(&mut self, number: u64) -> Result<EpisodeEnd, ActorError> {
        self.episode = number;
        let mut episode = Episode {
            number,
            epsilon: self.epsilon(number),
            starts: self.reset_envs(number)?,
            acted: vec![self.version; self.envs.len()],
        };
        for step in 0..self.config.seconds {
            if self.stop.load(Ordering::Relaxed) {
                return Ok(EpisodeEnd::Stopped);
            }
            self.adopt_newer_weights();
            let started = Instant::now();
            let q = self.net.q_values(&self.frames.bytes, self.envs.len());
            self.times.infer += started.elapsed();
            for env_id in 0..self.envs.len() {
                episode.acted[env_id] = episode.acted[env_id].max(self.version);
                let q = &q[env_id * 4..env_id * 4 + 4];
                if let Some(end) = self.step_env(&episode, env_id, step, q)? {
                    return Ok(end);
                }
            }
            if self.last_beat.elapsed() >= Duration::from_millis(200) {
                heartbeat(self.sent, number, &self.times);
                self.last_beat = Instant::now();
            }
        }
        Ok(EpisodeEnd::Finished)
    }

    /// ε by the process's place on this host (0 .. count); ids and seeds go by the actor id.
    fn epsilon(&self, episode: u64) -> f32 {
        let c = &self.config;
        let local = c.index - c.first_index;
        let epoch = episode * u64::from(c.count) + u64::from(local);
        c.schedule.epsilon(local, c.count, epoch) as f32
    }

    /// Starts every environment's episode `episode` on a scenario drawn from its seed.
    fn reset_envs(&mut self, episode: u64) -> Result<Vec<EpisodeStart>, ActorError> {
        let mut starts = Vec::with_capacity(self.envs.len());
        for (env_id, env) in self.envs.iter_mut().enumerate() {
            let env_seed = episode_seed(self.seed, env_id as u32, episode);
            let mut scenario_rng = ChaCha8Rng::seed_from_u64(env_seed);
            let ratio = Ratio::TRAINING[scenario_rng.random_range(0..Ratio::TRAINING.len())];
            let (x, y) = draw_start(self.config.paper_start_share, &mut scenario_rng);
            let piloted = self
                .config
                .demonstrations
                .as_ref()
                .is_some_and(|d| d.draw(ratio, &mut scenario_rng));
            let switch = draw_switch(
                self.config.switch_share,
                self.config.seconds,
                ratio,
                &mut scenario_rng,
            );
            let scenario = Scenario {
                switch,
                ..Scenario::with_ratio(ratio)
                    .robot(RobotMode::Controlled { x, y })
                    .seconds(self.config.seconds)
            };
            let first = env
                .reset(env_seed, &scenario)
                .map_err(ActorError::sim("simulator reset"))?;
            self.frames.of_mut(env_id).copy_from_slice(first);
            starts.push(EpisodeStart {
                scenario,
                seed: env_seed,
                piloted,
            });
        }
        Ok(starts)
    }

    /// Switches to the newest network the subscription handed over, if any.
    fn adopt_newer_weights(&mut self) {
        let newer = self.handoff.lock().expect("weights handoff lock").take();
        if let Some((version, published_ms, net)) = newer {
            tracing::debug!(
                actor = self.config.index,
                version,
                "switched to new weights"
            );
            self.version = version;
            self.net = net;
            if published_ms > 0 {
                // The policy lag in time, for the supervisor's percentiles.
                let delay_ms = unix_ms().saturating_sub(published_ms);
                Heartbeat::tell(&Heartbeat::adopted_line(version, delay_ms));
            }
        }
    }

    /// One decision of environment `env_id`: acts, steps, sends the transition (and the episode
    /// report if it ended). `Some` when the episode ends here: the replay lost, or stopped.
    fn step_env(
        &mut self,
        episode: &Episode,
        env_id: usize,
        step: u32,
        q: &[f32],
    ) -> Result<Option<EpisodeEnd>, ActorError> {
        let Episode {
            number: episode_number,
            epsilon,
            ..
        } = *episode;
        let (start, acted) = (episode.starts[env_id], episode.acted[env_id]);
        let env = &mut self.envs[env_id];
        let at = env.info().robot.unwrap_or_default();
        let (action, demonstration, epsilon) = match &self.config.demonstrations {
            Some(demos) if start.piloted => {
                let epsilon = demos.epsilon(epsilon);
                let (action, piloted) =
                    demos.action(&start.scenario, step, at, epsilon, &mut self.rng);
                (action, piloted, epsilon)
            }
            _ => (select_action(q, epsilon, &mut self.rng), false, epsilon),
        };
        // x_0 is kept aside at step 0: from here on the buffer holds x_{t+1}.
        let first = (step == 0).then(|| self.frames.of(env_id).to_vec());
        let started = Instant::now();
        let outcome = env.step(action);
        self.times.step += started.elapsed();
        self.frames
            .of_mut(env_id)
            .copy_from_slice(outcome.observation);
        let (mut reward, outcome_done, info) = (outcome.reward, outcome.done, outcome.info);
        if let Some(shaping) = &self.config.shaping {
            reward += shaping.term(&start.scenario, step, at, info.robot.unwrap_or(at));
        }
        if self.times.steps.is_multiple_of(RENDER_SAMPLE_EVERY) {
            let started = Instant::now();
            pedreg_sim::render_into(&env.scene(), self.resolution, &mut self.render_scratch)
                .map_err(ActorError::sim("re-render for timing"))?;
            self.times.render += started.elapsed() * RENDER_SAMPLE_EVERY as u32;
        }
        let transition = TransitionMeta {
            actor_id: self.config.index,
            env_id: env_id as u32,
            episode: episode_number,
            step,
            action: action.index(),
            reward,
            done: outcome_done || step + 1 == self.config.seconds,
            weights_version: self.version,
            epsilon,
            demonstration,
        };
        let started = Instant::now();
        let send = self.sink.send_transition(
            &transition,
            first.as_deref(),
            self.frames.of(env_id),
            self.resolution,
        );
        let sent = unless_stopped(&self.runtime, &self.stop, send);
        self.times.send += started.elapsed();
        if let Some(end) = self.undelivered(sent) {
            return Ok(Some(end));
        }
        self.times.steps += 1;
        self.sent += 1;
        if transition.done {
            let switch = start.scenario.switch;
            let report = EpisodeReport {
                actor_id: self.config.index,
                env_id: env_id as u32,
                episode: episode_number,
                ratio_a: start.scenario.ratio.a,
                ratio_b: start.scenario.ratio.b,
                accumulated_outflow: info.accumulated_outflow,
                raw_exits: info.raw_exits_total,
                steps: step + 1,
                epsilon,
                weights_version: acted,
                seed: start.seed,
                piloted: start.piloted,
                switch_at: switch.map_or(0, |(at, _)| at),
                switch_a: switch.map_or(0, |(_, r)| r.a),
                switch_b: switch.map_or(0, |(_, r)| r.b),
                robot_start: start.robot_start(),
            };
            tracing::debug!(
                actor = self.config.index,
                env = env_id,
                episode = episode_number,
                ratio = %start.scenario.ratio_label(),
                accumulated_outflow = format!("{:.1}", info.accumulated_outflow),
                raw_exits = info.raw_exits_total,
                epsilon = format!("{epsilon:.2e}"),
                "episode done"
            );
            let request = InsertRequest {
                item: Some(Item::Episode(report)),
            };
            let sent = unless_stopped(&self.runtime, &self.stop, self.sink.send(request));
            return Ok(self.undelivered(sent));
        }
        Ok(None)
    }

    /// How the episode ends when a send did not go through (`None`: it did): stopped while
    /// waiting, or the replay gone, with a warning.
    fn undelivered(&self, sent: Option<Result<(), ReplayError>>) -> Option<EpisodeEnd> {
        match sent {
            None => Some(EpisodeEnd::Stopped),
            Some(Ok(())) => None,
            Some(Err(error)) => {
                tracing::warn!(actor = self.config.index, %error, "lost the replay; reconnecting");
                Some(EpisodeEnd::ReplayLost)
            }
        }
    }

    fn reconnect(&mut self) -> Result<(), ActorError> {
        self.sink = self
            .runtime
            .block_on(Sink::connect(&self.config, &self.stop))?;
        Ok(())
    }

    /// The last heartbeat, the insert stream closed; where the time went.
    fn finish(self) -> StageTimes {
        heartbeat(self.sent, self.episode, &self.times);
        self.runtime.block_on(self.sink.finish());
        self.times
    }
}

/// Runs a send on `runtime` unless `stop` is set first (`None`): a send waits while the sink's
/// queue is full, and it stays full while the replay is unreachable, so a worker stopped then
/// (its supervisor gone, say) would otherwise wait for a replay that may never come back.
fn unless_stopped(
    runtime: &tokio::runtime::Runtime,
    stop: &AtomicBool,
    send: impl std::future::Future<Output = Result<(), ReplayError>>,
) -> Option<Result<(), ReplayError>> {
    runtime.block_on(async {
        tokio::select! {
            sent = send => Some(sent),
            () = async {
                while !stop.load(Ordering::Relaxed) {
                    tokio::time::sleep(STOP_POLL).await;
                }
            } => None,
        }
    })
}

/// A square RGB frame of the actor's resolution, borrowed.
fn frame_ref(data: &[u8], resolution: u32) -> FrameRef<'_> {
    FrameRef {
        channels: 3,
        height: resolution,
        width: resolution,
        data,
    }
}

fn frame(data: &[u8], resolution: u32) -> Frame {
    Frame {
        channels: 3,
        height: resolution,
        width: resolution,
        data: data.to_vec(),
    }
}

fn heartbeat(sent: u64, episode: u64, t: &StageTimes) {
    let ns = |d: Duration| d.as_nanos() as u64;
    let beat = Heartbeat {
        transitions: sent,
        episode,
        step_ns: ns(t.step),
        render_ns: ns(t.render),
        infer_ns: ns(t.infer),
        send_ns: ns(t.send),
    };
    Heartbeat::tell(&beat.line());
}

fn log_times(index: u32, t: &StageTimes) {
    let [simulate, render, infer, send] = t.shares();
    tracing::debug!(
        actor = index,
        steps = t.steps,
        simulate_share = format!("{simulate:.3}"),
        render_share = format!("{render:.3}"),
        infer_share = format!("{infer:.3}"),
        send_share = format!("{send:.3}"),
        "actor time split"
    );
}

/// Retries with exponential backoff, saying so once per `interval`, until `stop`.
struct Retry {
    backoff: pedreg_proto::client::Backoff,
    last_said: Option<Instant>,
}

impl Retry {
    const MAX: Duration = Duration::from_secs(2);
    const INTERVAL: Duration = Duration::from_secs(10);

    fn new() -> Self {
        Self {
            backoff: pedreg_proto::client::Backoff::new(Duration::from_millis(100), Self::MAX),
            last_said: None,
        }
    }

    async fn wait(&mut self, index: u32, what: &str, error: impl std::fmt::Display) {
        let error = error.to_string();
        let delay = self.backoff.failed();
        if self.last_said.is_none_or(|t| t.elapsed() >= Self::INTERVAL) {
            tracing::warn!(actor = index, %error, retry_in = ?delay, "{what}; retrying");
            self.last_said = Some(Instant::now());
        }
        // Waiting is not hanging: keep the supervisor's hang detector quiet.
        Heartbeat::tell(&Heartbeat::waiting_line());
        tokio::time::sleep(delay).await;
    }
}

/// Milliseconds since the Unix epoch (0 if the clock is before it).
fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

async fn fetch(config: &WorkerConfig, min_version: u64) -> Result<(u64, QNet), ActorError> {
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
async fn first_weights(config: &WorkerConfig, stop: &AtomicBool) -> (u64, Option<QNet>) {
    let mut retry = Retry::new();
    loop {
        if stop.load(Ordering::Relaxed) {
            return (0, None);
        }
        match fetch(config, 0).await {
            Ok((version, net)) => {
                tracing::info!(actor = config.index, version, learner = %config.learner, "got weights");
                return (version, Some(net));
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
async fn follow_weights(
    config: WorkerConfig,
    mut version: u64,
    handoff: WeightsHandoff,
    stop: Arc<AtomicBool>,
) {
    use tokio_stream::StreamExt;
    let mut retry = Retry::new();
    while !stop.load(Ordering::Relaxed) {
        let stream = async {
            let channel =
                pedreg_proto::client::connect_with_ca(&config.learner, config.tls_ca.as_deref())
                    .await?;
            let client = pedreg_proto::client::learner_client(channel);
            Ok::<_, ActorError>(pedreg_proto::client::subscribe_weights(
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
            match item.map_err(ActorError::from).and_then(|(info, blob)| {
                Ok((
                    info.version,
                    info.published_unix_ms,
                    QNet::from_safetensors(&blob, tch::Device::Cpu)?,
                ))
            }) {
                Ok((new_version, published_ms, net)) if new_version > version => {
                    version = new_version;
                    *handoff.lock().expect("weights handoff lock") =
                        Some((new_version, published_ms, net));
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
    async fn connect(config: &WorkerConfig, stop: &AtomicBool) -> Result<Self, ActorError> {
        let mut retry = Retry::new();
        loop {
            if stop.load(Ordering::Relaxed) {
                return Err(ActorError::Stopped);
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

    /// A transition with its frames (x_0 at step 0, then x_{t+1}) borrowed from the actor's
    /// buffer: written straight into shared memory, or wrapped into the wire message for gRPC.
    async fn send_transition(
        &mut self,
        transition: &TransitionMeta,
        first: Option<&[u8]>,
        next: &[u8],
        resolution: u32,
    ) -> Result<(), ReplayError> {
        match self {
            Sink::Shm(sink) => sink.send_transition(
                transition,
                first.map(|f| frame_ref(f, resolution)),
                Some(frame_ref(next, resolution)),
            ),
            Sink::Grpc(sink) => {
                let t = transition.into_proto(
                    first.map(|f| frame(f, resolution)),
                    Some(frame(next, resolution)),
                );
                sink.send(InsertRequest {
                    item: Some(Item::Transition(t)),
                })
                .await
            }
        }
    }

    async fn send(&mut self, item: InsertRequest) -> Result<(), ReplayError> {
        match self {
            Sink::Shm(sink) => sink.send(item),
            Sink::Grpc(sink) => sink.send(item).await,
        }
    }

    async fn finish(self) {
        if let Sink::Grpc(sink) = self
            && let Err(error) = sink.finish().await
        {
            tracing::warn!(%error, "lost the replay while closing the insert stream");
        }
    }
}
