//! One TOML file with every hyper-parameter and its default; presets; validation before any
//! work starts.

#![allow(clippy::neg_cmp_op_on_partial_ord)] // `!(x > 0.0)` also refuses NaN, on purpose.

use std::net::SocketAddr;
use std::path::PathBuf;

use pedreg_qnet::NetConfig;
use serde::{Deserialize, Serialize};

use crate::LearnerError;
use crate::evaluation::EvaluationConfig;
pub use pilot::PilotConfig;

mod pilot;

/// Loss on the TD error.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Loss {
    /// The paper's mean squared error.
    Mse,
    /// Huber (smooth L1) with `huber_delta`.
    Huber,
}

/// Where the networks run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// CUDA when libtorch sees a GPU, else the CPU.
    Auto,
    Cpu,
    Cuda,
}

impl DeviceChoice {
    pub fn device(self) -> Result<tch::Device, LearnerError> {
        match self {
            DeviceChoice::Auto => Ok(tch::Device::cuda_if_available()),
            DeviceChoice::Cpu => Ok(tch::Device::Cpu),
            DeviceChoice::Cuda if tch::Cuda::is_available() => Ok(tch::Device::Cuda(0)),
            DeviceChoice::Cuda => Err(LearnerError::Config(
                "train.device = \"cuda\" but libtorch sees no GPU (CPU-only install?); use \"auto\" or \"cpu\"".into(),
            )),
        }
    }
}

/// The double-DQN update and its loop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Discount γ of the double-DQN target (the paper uses 1; SPEC §4 default 0.99). [0, 1].
    pub gamma: f64,
    /// The TD target uses (q − reward_offset) · reward_scale instead of the raw outflow q
    /// (paper: 0 and 1). The greedy policy is the same as long as episodes end at a fixed time,
    /// which they do; centring on the typical outflow keeps Q near 0, so the positions'
    /// differences are not lost under the hundreds of target copies Q = q / (1 − γ) needs.
    /// Q-values (and the `mean_q` metric) are in these units. Finite.
    pub reward_offset: f64,
    /// See `reward_offset`. > 0, finite.
    pub reward_scale: f64,
    /// n of n-step returns: the target sums the rewards of up to n decisions (fewer where the
    /// episode ends or its later steps have not reached the replay) and bootstraps from the
    /// state after them with γ^n. The exploring actors' later choices are not corrected for
    /// (as in Ape-X and Rainbow). 1 is the one-step target (the paper).
    /// 1 ..= 64 (`pedreg_replay::MAX_RETURN_STEPS`).
    pub return_steps: u32,
    /// Bootstrap at an episode's end as at every other step (partial-episode bootstrapping,
    /// Pardo et al. 2018, "Time limits in reinforcement learning"). Every episode here ends at
    /// its time limit (the simulator has no other end) and the image does not show the time
    /// left, so a target that stops there asks the same-looking crowd for about 1/(1 − γ)
    /// rewards mid-episode and for a few near the end: values the network cannot tell apart.
    /// On, the last transition bootstraps from the final state (n-step returns still stop at
    /// the episode's end), as the paper's Algorithm 1 does, which has no (1 − done) term. Off
    /// (the default; on in the cpu preset): the end is terminal. Needs γ < 1.
    pub bootstrap_at_time_limit: bool,
    /// α of the advantage-learning target (Bellemare et al. 2016): each action's target is
    /// lowered by α times its gap to the best action under θ̄. 0 is plain double DQN (the
    /// paper). In [0, 1).
    pub advantage_learning: f64,
    /// α of the Munchausen target (Vieillard et al. 2020): the policy is softmax(Q(·; θ̄)/τ), the
    /// target adds α · clip(τ log π(u|x), munchausen_clip, 0) to the reward and bootstraps from
    /// the soft value Σ_b π(b|x') (Q(x', b; θ̄) − τ log π(b|x')) instead of double DQN's. It
    /// widens the gaps between actions, as advantage learning does; the two are exclusive.
    /// 0 turns it off (the paper); the paper's value is 0.9. In [0, 1].
    pub munchausen: f64,
    /// τ of the Munchausen policy, in Q's units (the paper: 0.03 with rewards in [−1, 1]). > 0.
    pub munchausen_tau: f64,
    /// The lower clip l0 of the Munchausen term τ log π, so that actions the policy all but
    /// excludes do not drive the target to −∞ (the paper: −1). < 0.
    pub munchausen_clip: f64,
    /// λ of DQfD's large-margin loss (Hester et al. 2018) on the pilot's demonstrations: a
    /// transition whose action u the pilot chose adds
    /// λ · (max_a [Q(x, a; θ) + demonstration_margin · 1(a ≠ u)] − Q(x, u; θ)) to its loss, so
    /// the network ranks the pilot's move above every other by the margin, which the TD error
    /// alone does not ask of it (with one-second decisions the actions' values differ little).
    /// 0 turns it off; it needs demonstrations (`pilot.share` > 0). ≥ 0, finite.
    pub demonstration_loss: f64,
    /// The margin of `demonstration_loss`, in Q's units (the TD target's: centred and scaled).
    /// 0.05 by default: with the cpu preset's Munchausen τ of 0.03, a lead of 0.05 makes its
    /// softmax policy prefer the pilot's move e^(0.05/0.03) ≈ 5 to 1 over each other. > 0, finite.
    pub demonstration_margin: f64,
    /// Adam learning rate (paper: 1e-4). > 0.
    pub learning_rate: f64,
    /// The learning rate falls linearly from `learning_rate` at the first update to
    /// `learning_rate_final` at this update, and stays there: the late falls of the in-training
    /// scores (`docs/training/cpu-dueling-30min/`) come with steps as large at the end as at the
    /// start. 0 keeps the rate constant (the paper).
    pub learning_rate_decay_updates: u64,
    /// Where the decay ends. In (0, learning_rate].
    pub learning_rate_final: f64,
    /// From this update on, keep a running uniform mean of θ (stochastic weight averaging,
    /// [`crate::average`]), sampled every `average_every` updates; the evaluations play it and
    /// the final weights are it. On the plateau θ wanders between policies ~10 points of the
    /// oracle apart; their mean is steadier. 0 turns it off (the paper).
    pub average_from: u64,
    /// Updates between two samples of θ's average. >= 1.
    pub average_every: u64,
    /// Adam β1, β2 in [0, 1), ε > 0.
    pub adam_beta1: f64,
    pub adam_beta2: f64,
    pub adam_eps: f64,
    /// Transitions per update (paper: 32). 1 ..= 4096.
    pub batch_size: usize,
    /// S: the target network is copied from the main one every S updates. >= 1.
    pub target_sync_every: u64,
    /// "mse" (paper) or "huber".
    pub loss: Loss,
    /// Huber's δ (only with loss = "huber"). > 0.
    pub huber_delta: f64,
    /// Clip the global gradient norm to this value; 0 turns clipping off. >= 0.
    pub grad_clip_norm: f64,
    /// Updates start once the replay holds this many transitions. >= batch_size.
    pub min_replay: u64,
    /// Batches sampled ahead of the update (the prefetch queue). 1 ..= 64.
    pub prefetch: usize,
    /// Stop after this many updates; 0 runs until shutdown.
    pub max_updates: u64,
    /// Stop after this many seconds from the learner's start (each start: a resumed run counts
    /// afresh); 0 runs until shutdown. The actors stop first, then the final weights are
    /// evaluated like the in-training evaluations (`evaluation.every_s` > 0), so the last
    /// minutes of training can be the run's best, then the last checkpoint is written.
    pub max_seconds: u64,
    /// Added to |TD error| to make a priority (prioritized replay only). > 0.
    pub priority_eps: f64,
    /// Seed of the network initialisation (libtorch's generator), and the run seed of the
    /// actors `spawn_actors` starts.
    pub seed: u64,
    /// Start θ and θ̄ from these weights instead of a random initialisation: a safetensors file
    /// as `deploy` loads (`models/pedreg-cpu-84px.safetensors`, a checkpoint's
    /// `main.safetensors`), holding the same network as `[network]`. Adam and the counters start
    /// fresh. Empty: random. Unused when `--resume` finds a checkpoint.
    pub init_weights: String,
    /// "auto", "cpu" or "cuda".
    pub device: DeviceChoice,
    /// libtorch intra-op threads; 0 keeps libtorch's default (one per core).
    pub threads: u32,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            gamma: 0.99,
            reward_offset: 0.0,
            reward_scale: 1.0,
            return_steps: 1,
            bootstrap_at_time_limit: false,
            advantage_learning: 0.0,
            munchausen: 0.0,
            munchausen_tau: 0.03,
            munchausen_clip: -1.0,
            demonstration_loss: 0.0,
            demonstration_margin: 0.05,
            learning_rate: 1e-4,
            learning_rate_decay_updates: 0,
            learning_rate_final: 1e-5,
            average_from: 0,
            average_every: 1000,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_eps: 1e-8,
            batch_size: 32,
            target_sync_every: 1000,
            loss: Loss::Mse,
            huber_delta: 1.0,
            grad_clip_norm: 0.0,
            min_replay: 1000,
            prefetch: 4,
            max_updates: 0,
            max_seconds: 0,
            priority_eps: 1e-6,
            seed: 0,
            init_weights: String::new(),
            device: DeviceChoice::Auto,
            threads: 0,
        }
    }
}

/// Where the gRPC server listens and who may use it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// Address of the one gRPC port (Learner, Replay and health services).
    pub listen: String,
    /// Bearer token of actors (read and write). Prefer the PEDREG_ACTOR_TOKEN variable.
    pub actor_token: String,
    /// Bearer token of robots (read only). Prefer the PEDREG_ROBOT_TOKEN variable.
    pub robot_token: String,
    /// Turn token checks off; refused unless `listen` is a loopback address.
    pub insecure_no_auth: bool,
    /// PEM certificate chain and key: TLS (rustls) when both are set.
    pub tls_cert: String,
    pub tls_key: String,
    /// Updates between two publications of the main weights. >= 1.
    pub publish_every: u64,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:50051".into(),
            actor_token: String::new(),
            robot_token: String::new(),
            insecure_no_auth: false,
            tls_cert: String::new(),
            tls_key: String::new(),
            publish_every: 100,
        }
    }
}

/// Checkpoints, metrics and the training curve.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OutputConfig {
    /// Directory of checkpoints/, metrics.jsonl and training-curve.png.
    pub dir: PathBuf,
    /// Seconds between checkpoints (one is also written on shutdown); 0: only on shutdown.
    pub checkpoint_every_s: u64,
    /// Checkpoints kept; older ones are removed. >= 1.
    pub checkpoints_kept: usize,
    /// Updates between two metrics records (tracing log and JSON line). >= 1.
    pub log_every: u64,
    /// Prometheus text endpoint (`GET /metrics`); empty turns it off.
    pub prometheus_listen: String,
    /// Seconds between redraws of the training curve PNG. >= 1.
    pub curve_every_s: u64,
    /// Seconds between two summary lines when stderr is not a terminal (a terminal gets the live
    /// view instead); none is written when nothing happened. >= 1.
    pub summary_every_s: u64,
}

impl Default for OutputConfig {
    fn default() -> Self {
        Self {
            dir: PathBuf::from("pedreg-run"),
            checkpoint_every_s: 600,
            checkpoints_kept: 3,
            log_every: 100,
            prometheus_listen: "127.0.0.1:9464".into(),
            curve_every_s: 60,
            summary_every_s: 30,
        }
    }
}

/// Where batches come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReplaySourceConfig {
    /// Address of an external `replay serve` (host:port or http://host:port, e.g.
    /// "10.0.0.2:50052"); empty embeds the replay store in the learner. With one, the learner
    /// samples over its `Sample` stream (and sends priorities back when that replay is
    /// prioritized), `[replay]` is unused except `replay.frame`, which must still match the
    /// network, checkpoints hold no replay (that replay snapshots itself), and the learner's own
    /// Replay service forwards inserts and status to it, so actors keep one address.
    pub external: String,
    /// Token for the external replay (PEDREG_REPLAY_TOKEN); the actor token when empty.
    pub external_token: String,
    /// CA certificate (PEM file) that signed the external replay's TLS certificate (`replay
    /// serve --tls-cert`); with it the learner connects over TLS (a bare host:port means https).
    /// Empty: plain text.
    pub external_ca: String,
    /// Shared-memory (iceoryx2) ingest into the embedded replay (off with an external replay,
    /// whose own ingest same-host actors use).
    pub shm: bool,
    /// iceoryx2 service name of that ingest; actors pass the same with `--shm-service`.
    pub shm_service: String,
}

impl Default for ReplaySourceConfig {
    fn default() -> Self {
        Self {
            external: String::new(),
            external_token: String::new(),
            external_ca: String::new(),
            shm: true,
            shm_service: pedreg_replay::DEFAULT_SHM_SERVICE.to_string(),
        }
    }
}

/// Every hyper-parameter of `learner serve`. `Default` is the paper preset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerConfig {
    /// The Q-network's shape (paper: 3 × 200 × 200 input).
    pub network: NetConfig,
    pub train: TrainConfig,
    pub server: ServerConfig,
    pub output: OutputConfig,
    pub replay_source: ReplaySourceConfig,
    /// The embedded replay store (its frame must match the network input).
    pub replay: pedreg_replay::ReplayConfig,
    /// Actors `learner serve` starts itself (`actor --count N`); 0 starts none.
    pub spawn_actors: u32,
    /// The simulator's named calibration, passed to the actors it starts (a name of
    /// `pedreg_sim::Calibration`; actors started by hand take `actor --calibration`).
    pub calibration: String,
    /// Share of the started actors' episodes (0..=1) whose ratio switches once, case 3's way
    /// (`actor --switch-share`); 0: every episode keeps its ratio.
    pub switch_share: f64,
    /// Share of the started actors' episodes (0..=1) that start within 0.4 m of one of the
    /// paper's two starts (`actor --paper-start-share`), the routes the evaluation asks for;
    /// 0: every start uniform over the robot grid.
    pub paper_start_share: f64,
    pub evaluation: EvaluationConfig,
    pub pilot: PilotConfig,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self::paper()
    }
}

/// Preset names accepted by [`LearnerConfig::preset`].
pub const PRESETS: [&str; 2] = ["paper", "cpu"];

impl LearnerConfig {
    /// The paper's setting: 200 px, batch 32, Adam 1e-4 (for a GPU).
    pub fn paper() -> Self {
        Self {
            network: NetConfig::paper(200),
            train: TrainConfig::default(),
            server: ServerConfig::default(),
            output: OutputConfig::default(),
            replay_source: ReplaySourceConfig::default(),
            replay: pedreg_replay::ReplayConfig {
                frame: pedreg_replay::FrameShape {
                    channels: 3,
                    size: 200,
                },
                // DQN's replay ratio (Mnih et al. 2015: a batch of 32 every 4 steps), within
                // 100 batches either way: the learner cannot run far ahead of its data, and on
                // two shared cores the actors leave it CPU (BENCHMARKS.md, "Replay").
                samples_per_insert: Some(8.0),
                spi_tolerance: 3200.0,
                ..pedreg_replay::ReplayConfig::default()
            },
            spawn_actors: 0,
            calibration: pedreg_sim::Calibration::default().name().to_string(),
            switch_share: 0.0,
            paper_start_share: 0.0,
            evaluation: EvaluationConfig::default(),
            pilot: PilotConfig::default(),
        }
    }

    /// The same network at 84 px, for training on a few CPU cores. One libtorch thread: the
    /// actors share these cores, and two OpenMP threads under load spend most of their time
    /// waiting for each other (BENCHMARKS.md, "Learner": 4-20x slower than one thread).
    /// Rewards centred on a typical outflow and scaled by 0.2 (with the raw outflow a 24-minute
    /// run stayed flat: docs/training/short-run); the centre follows the default calibration:
    /// closed-v2's no-robot outflow is 14.0-14.6 persons/s at the training ratios
    /// (docs/hri/*/map.csv). γ 0.99 with 5-step returns, the Munchausen target (α 0.9) and a
    /// target copy every 1000 updates: over 3 seeds x 30 minutes this got 75.3% of the oracle's
    /// gain pooled over the cases and starts, against 65.1% for γ 0.95, one-step returns and a
    /// copy every 250 updates, the difference's 95% interval [+0.7, +19.0]
    /// (docs/training/cpu-m09-g99-n5-t1000-30min). The pilot drives half the spawned actors'
    /// episodes: a quarter gained +3.4 points pooled on held-out crowds over none, interval
    /// [+0.3, +6.3], most of it in case 2 and from the far start (docs/training/cpu-pilot25-30min);
    /// half was level with a quarter pooled (+1.0 [-2.2, +5.4]) but put 8 of the 9 cells at 90%
    /// or more against 5, and every seed there within 15 minutes
    /// (docs/training/cpu-swa40k-pilot50-30min); three quarters for 2:1 and 1:3, the ratios of
    /// cases 2 and 1, lifted their far starts (+4.7 [+1.2, +9.3] and +6.4 [+0.9, +11.6]) where
    /// three quarters for every ratio cost case 3, pooled level (+0.5 [-2.1, +3.0]), 8 of the 9
    /// cells at 90% (docs/training/cpu-swa40k-pilot-case-ratios75-30min). The episode's end
    /// is bootstrapped (partial-episode bootstrapping): +8.9 points pooled on held-out crowds,
    /// interval [+4.8, +13.6], the TD loss a quarter of what it was (docs/training/cpu-peb-30min).
    /// From 40 000 updates the evaluations play, and the run ships, θ's running mean (weight
    /// averaging, sampled every 1 000 updates): 93.1% pooled on held-out crowds, the seeds'
    /// final θ far under it on the same crowds (docs/training/cpu-swa40k-30min).
    pub fn cpu() -> Self {
        let mut config = Self::paper();
        config.network = NetConfig::paper(84);
        config.replay.frame.size = 84;
        config.train.threads = 1;
        config.train.reward_offset = 14.0;
        config.train.reward_scale = 0.2;
        config.train.gamma = 0.99;
        config.train.return_steps = 5;
        config.train.bootstrap_at_time_limit = true;
        config.train.munchausen = 0.9;
        config.train.target_sync_every = 1000;
        config.train.average_from = 40_000;
        config.evaluation.every_s = 300;
        config.pilot.share = 0.5;
        config.pilot.ratio_shares = vec!["2:1=0.75".into(), "1:3=0.75".into()];
        config
    }

    /// What the replay is asked for: `train.return_steps`-step returns discounted by γ.
    pub fn returns(&self) -> pedreg_replay::Returns {
        pedreg_replay::Returns {
            steps: self.train.return_steps,
            gamma: self.train.gamma as f32,
        }
    }

    pub fn preset(name: &str) -> Result<Self, LearnerError> {
        match name {
            "paper" => Ok(Self::paper()),
            "cpu" => Ok(Self::cpu()),
            other => Err(LearnerError::Config(format!(
                "unknown preset `{other}`; valid presets: {}",
                PRESETS.join(", ")
            ))),
        }
    }

    /// A preset overlaid with a TOML document (keys absent from it keep the preset's value).
    pub fn from_toml(preset: &str, text: &str) -> Result<Self, LearnerError> {
        let base =
            toml::Table::try_from(Self::preset(preset)?).map_err(LearnerError::ConfigSerialize)?;
        let overlay: toml::Table = text.parse().map_err(|error| LearnerError::ConfigToml {
            context: "config file",
            error,
        })?;
        let merged = merge(base, overlay);
        toml::Value::Table(merged)
            .try_into()
            .map_err(|error| LearnerError::ConfigToml {
                context: "config",
                error,
            })
    }

    /// Applies `section.key=value` overrides (value in TOML syntax, bare strings allowed).
    pub fn with_overrides(self, overrides: &[String]) -> Result<Self, LearnerError> {
        if overrides.is_empty() {
            return Ok(self);
        }
        let mut table = toml::Table::try_from(&self).map_err(LearnerError::ConfigSerialize)?;
        for item in overrides {
            let (path, raw) = item.split_once('=').ok_or_else(|| {
                LearnerError::Config(format!(
                    "override `{item}` is not `section.key=value` (e.g. train.gamma=1.0)"
                ))
            })?;
            let value: toml::Value = format!("v = {raw}")
                .parse::<toml::Table>()
                .ok()
                .and_then(|mut t| t.remove("v"))
                .unwrap_or_else(|| toml::Value::String(raw.to_owned()));
            let mut slot = &mut table;
            let parts: Vec<&str> = path.trim().split('.').collect();
            let (last, sections) = parts.split_last().expect("split yields one part");
            for section in sections {
                slot = slot
                    .get_mut(*section)
                    .and_then(toml::Value::as_table_mut)
                    .ok_or_else(|| {
                        LearnerError::Config(format!("override `{item}`: no section `{section}`"))
                    })?;
            }
            // A key that is absent may be an optional one that is unset (e.g.
            // replay.samples_per_insert); a misspelt one is refused below by the config's
            // deny_unknown_fields, with the valid keys in its message.
            slot.insert((*last).to_owned(), value);
        }
        toml::Value::Table(table)
            .try_into()
            .map_err(|error| LearnerError::ConfigToml {
                context: "override",
                error,
            })
    }

    /// The whole configuration as TOML (what `--help` and `--print-config` show).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("the config serialises")
    }

    /// Refuses values outside their range, naming the key, the value and the range; what passes
    /// is a [`ValidConfig`], the only kind [`crate::serve`] takes.
    pub fn validate(self) -> Result<ValidConfig, LearnerError> {
        self.network.map_sizes().map_err(LearnerError::Network)?;
        self.calibration
            .parse::<pedreg_sim::Calibration>()
            .map_err(LearnerError::Calibration)?;
        for (key, share) in [
            ("switch_share", self.switch_share),
            ("paper_start_share", self.paper_start_share),
        ] {
            if !(0.0..=1.0).contains(&share) {
                bad(key, share, "in 0..=1")?;
            }
        }
        self.train.validate()?;
        self.server.validate()?;
        self.replay_source.validate()?;
        let frame = self.replay.frame;
        if frame.channels != self.network.input_channels || frame.size != self.network.input_size {
            return Err(LearnerError::Config(format!(
                "replay.frame is {}x{}x{} but the network takes {}x{}x{}; set both to the same resolution",
                frame.channels,
                frame.size,
                frame.size,
                self.network.input_channels,
                self.network.input_size,
                self.network.input_size
            )));
        }
        self.replay.validate().map_err(LearnerError::ReplayConfig)?;
        self.output.validate()?;
        self.evaluation.validate()?;
        self.pilot.validate()?;
        if self.pilot.shaping > 0.0 && !self.train.bootstrap_at_time_limit {
            // A terminal end would drop γ Φ of the last cell, which does not telescope.
            bad(
                "pilot.shaping",
                self.pilot.shaping,
                "0 unless train.bootstrap_at_time_limit is on",
            )?;
        }
        Ok(ValidConfig(self))
    }
}

/// A [`LearnerConfig`] that passed [`LearnerConfig::validate`] (read it through `Deref`).
#[derive(Debug, Clone, PartialEq)]
pub struct ValidConfig(LearnerConfig);

impl std::ops::Deref for ValidConfig {
    type Target = LearnerConfig;

    fn deref(&self) -> &LearnerConfig {
        &self.0
    }
}

impl ValidConfig {
    pub fn into_inner(self) -> LearnerConfig {
        self.0
    }
}

/// The error for `key = value` outside `range`.
pub(crate) fn bad(
    key: &str,
    value: impl std::fmt::Display,
    range: &str,
) -> Result<(), LearnerError> {
    Err(LearnerError::Config(format!(
        "{key} = {value} is invalid; it must be {range}"
    )))
}

impl TrainConfig {
    fn validate(&self) -> Result<(), LearnerError> {
        let t = self;
        if !(0.0..=1.0).contains(&t.gamma) {
            return bad("train.gamma", t.gamma, "in [0, 1]");
        }
        if t.bootstrap_at_time_limit && t.gamma >= 1.0 {
            return bad(
                "train.gamma",
                t.gamma,
                "below 1 while train.bootstrap_at_time_limit is on (an endless episode's undiscounted value is unbounded); for γ 1 also set train.bootstrap_at_time_limit=false",
            );
        }
        if !t.reward_offset.is_finite() {
            return bad("train.reward_offset", t.reward_offset, "finite");
        }
        if !(t.reward_scale > 0.0 && t.reward_scale.is_finite()) {
            return bad("train.reward_scale", t.reward_scale, "> 0 and finite");
        }
        if !(1..=pedreg_replay::MAX_RETURN_STEPS).contains(&t.return_steps) {
            return bad(
                "train.return_steps",
                t.return_steps,
                &format!("in 1 ..= {}", pedreg_replay::MAX_RETURN_STEPS),
            );
        }
        if !(0.0..1.0).contains(&t.advantage_learning) {
            return bad(
                "train.advantage_learning",
                t.advantage_learning,
                "in [0, 1) (0 turns it off)",
            );
        }
        if !(0.0..=1.0).contains(&t.munchausen) {
            return bad(
                "train.munchausen",
                t.munchausen,
                "in [0, 1] (0 turns it off)",
            );
        }
        if !(t.munchausen_tau > 0.0 && t.munchausen_tau.is_finite()) {
            return bad("train.munchausen_tau", t.munchausen_tau, "> 0 and finite");
        }
        if !(t.munchausen_clip < 0.0 && t.munchausen_clip.is_finite()) {
            return bad("train.munchausen_clip", t.munchausen_clip, "< 0 and finite");
        }
        if t.munchausen > 0.0 && t.advantage_learning > 0.0 {
            return bad(
                "train.munchausen",
                t.munchausen,
                "0 while train.advantage_learning > 0 (both widen the action gaps: choose one; the cpu preset has Munchausen on, --set train.munchausen=0 turns it off)",
            );
        }
        if !(t.demonstration_loss >= 0.0 && t.demonstration_loss.is_finite()) {
            return bad(
                "train.demonstration_loss",
                t.demonstration_loss,
                ">= 0 and finite (0 turns it off)",
            );
        }
        if !(t.demonstration_margin > 0.0 && t.demonstration_margin.is_finite()) {
            return bad(
                "train.demonstration_margin",
                t.demonstration_margin,
                "> 0 and finite",
            );
        }
        if !(t.learning_rate > 0.0 && t.learning_rate.is_finite()) {
            return bad("train.learning_rate", t.learning_rate, "> 0");
        }
        if t.learning_rate_decay_updates > 0
            && !(t.learning_rate_final > 0.0 && t.learning_rate_final <= t.learning_rate)
        {
            return bad(
                "train.learning_rate_final",
                t.learning_rate_final,
                "in (0, train.learning_rate] while train.learning_rate_decay_updates > 0",
            );
        }
        if t.average_from > 0 && t.average_every == 0 {
            return bad(
                "train.average_every",
                0,
                ">= 1 while train.average_from > 0 (or train.average_from=0 to turn averaging off)",
            );
        }
        for (key, v) in [
            ("train.adam_beta1", t.adam_beta1),
            ("train.adam_beta2", t.adam_beta2),
        ] {
            if !(0.0..1.0).contains(&v) {
                return bad(key, v, "in [0, 1)");
            }
        }
        if !(t.adam_eps > 0.0) {
            return bad("train.adam_eps", t.adam_eps, "> 0");
        }
        if !(1..=4096).contains(&t.batch_size) {
            return bad("train.batch_size", t.batch_size, "in 1 ..= 4096");
        }
        if t.target_sync_every == 0 {
            return bad("train.target_sync_every", 0, ">= 1");
        }
        if !(t.huber_delta > 0.0) {
            return bad("train.huber_delta", t.huber_delta, "> 0");
        }
        if !(t.grad_clip_norm >= 0.0 && t.grad_clip_norm.is_finite()) {
            return bad(
                "train.grad_clip_norm",
                t.grad_clip_norm,
                ">= 0 (0 turns clipping off)",
            );
        }
        if t.min_replay < t.batch_size as u64 {
            return bad(
                "train.min_replay",
                t.min_replay,
                &format!(">= train.batch_size ({})", t.batch_size),
            );
        }
        if !(1..=64).contains(&t.prefetch) {
            return bad("train.prefetch", t.prefetch, "in 1 ..= 64");
        }
        if !(t.priority_eps > 0.0) {
            return bad("train.priority_eps", t.priority_eps, "> 0");
        }
        Ok(())
    }
}

impl ServerConfig {
    fn validate(&self) -> Result<(), LearnerError> {
        let listen: SocketAddr = self.listen.parse().map_err(|_| {
            LearnerError::Config(format!(
                "server.listen = {:?} is not an address like 127.0.0.1:50051",
                self.listen
            ))
        })?;
        if self.insecure_no_auth && !listen.ip().is_loopback() {
            return Err(LearnerError::Config(format!(
                "server.insecure_no_auth is only allowed on a loopback address, not {listen}; set tokens instead"
            )));
        }
        if !self.insecure_no_auth {
            pedreg_proto::auth::Tokens::new(self.actor_token.clone(), self.robot_token.clone())
                .map_err(|e| {
                    LearnerError::Config(format!(
                        "{e} (set PEDREG_ACTOR_TOKEN and PEDREG_ROBOT_TOKEN, or --insecure-no-auth on loopback)"
                    ))
                })?;
        }
        if self.tls_cert.is_empty() != self.tls_key.is_empty() {
            return Err(LearnerError::Config(
                "server.tls_cert and server.tls_key must be given together".into(),
            ));
        }
        if self.publish_every == 0 {
            return bad("server.publish_every", 0, ">= 1");
        }
        Ok(())
    }
}

impl ReplaySourceConfig {
    fn validate(&self) -> Result<(), LearnerError> {
        if !self.external.is_empty() {
            crate::remote::replay_uri(&self.external, !self.external_ca.is_empty())?;
        } else if !self.external_ca.is_empty() {
            return Err(LearnerError::Config(
                "replay_source.external_ca is set but replay_source.external is empty; set the external replay's address too, or drop the CA".into(),
            ));
        }
        if !self.external_token.is_empty()
            && !self.external_token.bytes().all(|b| b.is_ascii_graphic())
        {
            return Err(LearnerError::Config(
                "replay_source.external_token must be printable ASCII without spaces (it travels in a header)".into(),
            ));
        }
        Ok(())
    }
}

impl OutputConfig {
    fn validate(&self) -> Result<(), LearnerError> {
        if self.checkpoints_kept == 0 {
            return bad("output.checkpoints_kept", 0, ">= 1");
        }
        if self.log_every == 0 {
            return bad("output.log_every", 0, ">= 1");
        }
        if self.curve_every_s == 0 {
            return bad("output.curve_every_s", 0, ">= 1");
        }
        if self.summary_every_s == 0 {
            return bad("output.summary_every_s", 0, ">= 1");
        }
        if !self.prometheus_listen.is_empty()
            && self.prometheus_listen.parse::<SocketAddr>().is_err()
        {
            return bad(
                "output.prometheus_listen",
                format!("{:?}", self.prometheus_listen),
                "an address like 127.0.0.1:9464, or empty to turn it off",
            );
        }
        Ok(())
    }
}

fn merge(mut base: toml::Table, overlay: toml::Table) -> toml::Table {
    for (key, value) in overlay {
        match (base.remove(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => {
                base.insert(key, toml::Value::Table(merge(b, o)));
            }
            (_, v) => {
                base.insert(key, v);
            }
        }
    }
    base
}

#[cfg(test)]
mod tests;
