//! The replay store: frames stored once and lz4-compressed, transitions referencing them, FIFO
//! eviction under a cap in transitions and in bytes, uniform or proportional prioritized
//! sampling, and a samples-per-insert rate limiter with finite timeouts.
//!
//! `ring` holds the state behind the lock and links and evicts, `limiter` decides when inserts
//! and samples may go, `sample` picks and decodes, `validate` checks what arrives.

mod limiter;
mod ring;
mod sample;
mod validate;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Duration;

use pedreg_proto::v1::{EpisodeReport, Frame, ReplayStats, Transition};

pub(crate) use limiter::Wait;
pub use ring::Inserted;
pub(crate) use ring::{Counters, Cursor, Image, Slot, StoredFrame};
pub use validate::FrameRef;

use ring::Inner;
use validate::{validate_report, validate_transition};

use crate::{FrameShape, ReplayConfig, ReplayError};

/// Number of actions of the paper's robot (up, down, left, right).
pub const NUM_ACTIONS: u32 = 4;
/// Most episode reports held for [`ReplayStore::drain_episode_reports`]; older ones are dropped
/// (and counted) if nobody drains them.
pub const MAX_EPISODE_REPORTS: usize = 4096;
/// Largest batch one sample call may ask for.
pub const MAX_BATCH: usize = 4096;
/// Most steps an n-step return may sum ([`Returns::steps`]).
pub const MAX_RETURN_STEPS: u32 = 64;

/// What one sampled transition's reward covers: `steps` = 1 is the transition as stored; n > 1
/// gives the n-step return Σ_{j<k} γ^j q_{t+j} up to x_{t+k}, k = n or fewer where the episode
/// ends or its later steps have not arrived yet (each batch says k in [`Batch::steps`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Returns {
    pub steps: u32,
    pub gamma: f32,
}

impl Returns {
    /// The stored one-step transitions.
    pub const ONE_STEP: Returns = Returns {
        steps: 1,
        gamma: 1.0,
    };

    /// Steps in 1 ..= [`MAX_RETURN_STEPS`] and a finite γ in [0, 1].
    pub fn validate(&self) -> Result<(), ReplayError> {
        if !(1..=MAX_RETURN_STEPS).contains(&self.steps) {
            return Err(ReplayError::BadRequest(format!(
                "return_steps {} is outside 1 ..= {MAX_RETURN_STEPS}",
                self.steps
            )));
        }
        if !(0.0..=1.0).contains(&self.gamma) {
            return Err(ReplayError::BadRequest(format!(
                "gamma {} is outside 0 ..= 1",
                self.gamma
            )));
        }
        Ok(())
    }
}

/// A batch of sampled transitions, decoded to u8 CHW arrays ready to become tensors.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// Stable ids, for [`ReplayStore::update_priorities`].
    pub keys: Vec<u64>,
    /// `batch * C * H * W` u8 values, x_t.
    pub observations: Vec<u8>,
    /// `batch * C * H * W` u8 values, x_{t+k}.
    pub next_observations: Vec<u8>,
    pub actions: Vec<u32>,
    /// q_t, or the discounted k-step return (see [`Returns`]).
    pub rewards: Vec<f32>,
    /// Whether the episode ended at x_{t+k}.
    pub dones: Vec<bool>,
    /// k: the steps each reward sums (1 for one-step sampling).
    pub steps: Vec<u32>,
    /// Importance-sampling weights (all 1 for uniform sampling).
    pub weights: Vec<f32>,
    /// Version of the weights that acted, for policy lag.
    pub weights_versions: Vec<u64>,
    /// Whether the pilot chose x_t's action (see [`TransitionMeta::demonstration`]).
    pub demonstrations: Vec<bool>,
    pub shape: FrameShape,
}

impl Batch {
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// x_t as f32 in [0, 1] (value / 255), the network's input layout.
    pub fn observations_f32(&self) -> Vec<f32> {
        to_f32(&self.observations)
    }

    /// x_{t+1} as f32 in [0, 1].
    pub fn next_observations_f32(&self) -> Vec<f32> {
        to_f32(&self.next_observations)
    }
}

fn to_f32(bytes: &[u8]) -> Vec<f32> {
    const SCALE: f32 = 1.0 / 255.0;
    bytes.iter().map(|&b| f32::from(b) * SCALE).collect()
}

/// A transition without its frames: what the store keeps besides them and what the
/// shared-memory header carries, so that the same-host path never builds a protobuf message.
/// The frames travel beside it as [`FrameRef`]s.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TransitionMeta {
    pub actor_id: u32,
    pub env_id: u32,
    pub episode: u64,
    pub step: u32,
    pub action: u32,
    pub reward: f32,
    pub done: bool,
    pub weights_version: u64,
    pub epsilon: f32,
    /// The pilot chose the action (a demonstration, for the learner's margin loss).
    pub demonstration: bool,
}

impl From<&Transition> for TransitionMeta {
    fn from(t: &Transition) -> Self {
        Self {
            actor_id: t.actor_id,
            env_id: t.env_id,
            episode: t.episode,
            step: t.step,
            action: t.action,
            reward: t.reward,
            done: t.done,
            weights_version: t.weights_version,
            epsilon: t.epsilon,
            demonstration: t.demonstration,
        }
    }
}

impl TransitionMeta {
    /// The wire message of this transition with its frames (the gRPC path).
    pub fn into_proto(
        self,
        observation: Option<Frame>,
        next_observation: Option<Frame>,
    ) -> Transition {
        Transition {
            actor_id: self.actor_id,
            env_id: self.env_id,
            episode: self.episode,
            step: self.step,
            observation,
            action: self.action,
            reward: self.reward,
            next_observation,
            done: self.done,
            weights_version: self.weights_version,
            epsilon: self.epsilon,
            demonstration: self.demonstration,
        }
    }
}

/// The replay store. `Send + Sync`, internally synchronised; its calls block (async callers use
/// `spawn_blocking`).
#[derive(Debug)]
pub struct ReplayStore {
    inner: Mutex<Inner>,
    insert_cv: Condvar,
    sample_cv: Condvar,
    rejected: AtomicU64,
}

/// A validated, compressed transition ready to be linked into the store.
pub(crate) struct Prepared {
    meta: TransitionMeta,
    /// The sending session, within which a resend of a stored transition is dropped.
    session: Option<u64>,
    obs: Option<Arc<[u8]>>,
    next: Arc<[u8]>,
}

fn compress(data: &[u8]) -> Arc<[u8]> {
    Arc::from(crate::codec::encode(data))
}

fn lock(m: &Mutex<Inner>) -> MutexGuard<'_, Inner> {
    // A panic while holding the lock leaves the store consistent at the level of whole
    // operations (each either links completely or returns before changing anything).
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl ReplayStore {
    /// An empty store; sampling seeded from the clock.
    pub fn new(config: ReplayConfig) -> Result<Self, ReplayError> {
        let seed = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        Self::with_seed(config, seed)
    }

    /// An empty store whose sampling is reproducible from `seed`.
    pub fn with_seed(config: ReplayConfig, seed: u64) -> Result<Self, ReplayError> {
        config.validate()?;
        Ok(Self::from_inner(Inner::new(config, seed), 0))
    }

    fn from_inner(inner: Inner, rejected: u64) -> Self {
        Self {
            inner: Mutex::new(inner),
            insert_cv: Condvar::new(),
            sample_cv: Condvar::new(),
            rejected: AtomicU64::new(rejected),
        }
    }

    /// A copy of the state a snapshot holds (frames shared, not copied), taken under the lock
    /// and sorted after it is released, so that inserts and samples go on meanwhile.
    pub(crate) fn image(&self) -> Image {
        let rejected = self.rejected.load(Ordering::Relaxed);
        let mut image = lock(&self.inner).image(rejected);
        image.frames.sort_unstable_by_key(|f| f.0);
        image.cursors.sort_unstable_by_key(|c| c.0);
        image
    }

    /// The store a snapshot's image holds, under `config` (see [`Inner::restore`]); checked for
    /// consistency.
    pub(crate) fn from_image(image: Image, config: ReplayConfig) -> Result<Self, ReplayError> {
        let rejected = image.rejected;
        let store = Self::from_inner(Inner::restore(image, config)?, rejected);
        store
            .check_consistency()
            .map_err(|e| ReplayError::Corrupt(format!("restored store is inconsistent: {e}")))?;
        Ok(store)
    }

    /// The configuration in force.
    pub fn config(&self) -> ReplayConfig {
        lock(&self.inner).config.clone()
    }

    /// Counts an item refused by a transport before it reached [`ReplayStore::insert`] (for
    /// example a shared-memory message whose layout is inconsistent).
    pub fn record_rejected(&self, field: &'static str, reason: &str) {
        self.rejected.fetch_add(1, Ordering::Relaxed);
        tracing::warn!(field, reason, "replay rejected an item");
    }

    fn count_rejected(&self, e: &ReplayError) {
        if let ReplayError::Invalid { field, reason } = e {
            self.record_rejected(field, reason);
        }
    }

    /// Validates, compresses and stores one transition. Blocks while the rate limiter holds
    /// inserts back, up to `insert_timeout`. A malformed transition is counted and refused with
    /// [`ReplayError::Invalid`]; nothing of it is stored.
    pub fn insert(&self, t: Transition) -> Result<(), ReplayError> {
        self.insert_in(None, t).map(|_| ())
    }

    /// [`ReplayStore::insert`] from a sender that may resend (the gRPC path after a reconnect):
    /// a transition of `session` at or before the newest one that session stored for its
    /// (actor, env) is a duplicate, counted and dropped.
    pub fn insert_in(&self, session: Option<u64>, t: Transition) -> Result<Inserted, ReplayError> {
        let mut p = self.prepare(
            TransitionMeta::from(&t),
            t.observation.as_ref().map(FrameRef::from),
            t.next_observation.as_ref().map(FrameRef::from),
        )?;
        p.session = session;
        self.commit(p, Wait::Timeout)
    }

    /// [`ReplayStore::insert`] with the frames borrowed, e.g. straight out of shared memory.
    pub fn insert_borrowed(
        &self,
        meta: TransitionMeta,
        obs: Option<FrameRef<'_>>,
        next: Option<FrameRef<'_>>,
    ) -> Result<(), ReplayError> {
        let p = self.prepare(meta, obs, next)?;
        self.commit(p, Wait::Timeout).map(|_| ())
    }

    /// Validates and compresses, without the lock.
    pub(crate) fn prepare(
        &self,
        meta: TransitionMeta,
        obs: Option<FrameRef<'_>>,
        next: Option<FrameRef<'_>>,
    ) -> Result<Prepared, ReplayError> {
        let cfg = self.config();
        if let Err(e) = validate_transition(&meta, obs, next, &cfg) {
            self.count_rejected(&e);
            return Err(e);
        }
        // Compress outside the lock so that inserts from several transports run in parallel.
        let obs = obs.map(|o| compress(o.data));
        let next = compress(next.map_or(&[][..], |n| n.data));
        Ok(Prepared {
            meta,
            session: None,
            obs,
            next,
        })
    }

    /// Waits for the rate limiter, links and stores.
    pub(crate) fn commit(
        &self,
        prepared: Prepared,
        wait: Wait<'_>,
    ) -> Result<Inserted, ReplayError> {
        let mut g = self.wait_to_insert(lock(&self.inner), wait)?;
        match g.link(prepared) {
            Ok(inserted) => {
                drop(g);
                self.sample_cv.notify_all();
                Ok(inserted)
            }
            Err(e) => {
                drop(g);
                self.count_rejected(&e);
                Err(e)
            }
        }
    }

    /// Records an episode report (for the training curve) and the actor's statistics.
    pub fn report_episode(&self, e: EpisodeReport) -> Result<(), ReplayError> {
        self.report_episode_in(None, e).map(|_| ())
    }

    /// [`ReplayStore::report_episode`] from a sender that may resend: a report of `session` at
    /// or before the newest episode that session reported for its (actor, env) is a duplicate.
    pub fn report_episode_in(
        &self,
        session: Option<u64>,
        e: EpisodeReport,
    ) -> Result<Inserted, ReplayError> {
        let mut g = lock(&self.inner);
        if let Err(err) = validate_report(&e, &g.config) {
            drop(g);
            self.count_rejected(&err);
            return Err(err);
        }
        Ok(g.record_episode(e, session))
    }

    /// The episode reports received since the last call, oldest first.
    pub fn drain_episode_reports(&self) -> Vec<EpisodeReport> {
        lock(&self.inner).drain_reports()
    }

    /// Samples `batch_size` transitions (with replacement): uniformly, or in proportion to
    /// priority when configured. Blocks until the store holds `min_size_to_sample` transitions
    /// and the rate limiter allows, up to `sample_timeout`.
    pub fn sample(&self, batch_size: usize) -> Result<Batch, ReplayError> {
        self.sample_returns(batch_size, Returns::ONE_STEP)
    }

    /// [`ReplayStore::sample`] with each reward the n-step return of `returns`.
    pub fn sample_returns(
        &self,
        batch_size: usize,
        returns: Returns,
    ) -> Result<Batch, ReplayError> {
        self.sample_waiting(batch_size, returns, None)
    }

    /// [`ReplayStore::sample_returns`] that waits at most `wait` for the store or the rate
    /// limiter (then [`ReplayError::Timeout`]): for a caller that must notice a stop request,
    /// such as the learner's prefetch thread when the actors have gone.
    pub fn sample_returns_within(
        &self,
        batch_size: usize,
        returns: Returns,
        wait: Duration,
    ) -> Result<Batch, ReplayError> {
        self.sample_waiting(batch_size, returns, Some(wait))
    }

    fn sample_waiting(
        &self,
        batch_size: usize,
        returns: Returns,
        wait: Option<Duration>,
    ) -> Result<Batch, ReplayError> {
        returns.validate()?;
        if batch_size == 0 || batch_size > MAX_BATCH {
            return Err(ReplayError::BadRequest(format!(
                "batch_size {batch_size} is outside 1 ..= {MAX_BATCH}"
            )));
        }
        let mut g = self.wait_to_sample(lock(&self.inner), wait)?;
        let picked = g.pick(batch_size, returns)?;
        g.counters.sampled_total += batch_size as u64;
        g.limiter.sampled(batch_size);
        let shape = g.config.frame;
        drop(g);
        self.insert_cv.notify_all();
        sample::decode(picked, shape)
    }

    /// One stored transition by key, without touching the rate limiter or counters.
    pub fn get(&self, key: u64) -> Option<Batch> {
        let g = lock(&self.inner);
        let i = g.slot_index(key)?;
        let picked = g.picked(i, 1.0, Returns::ONE_STEP)?;
        let shape = g.config.frame;
        drop(g);
        sample::decode(vec![picked], shape).ok()
    }

    /// Sets new priorities (finite, >= 0) for sampled keys; keys evicted since are skipped.
    /// Returns how many were updated.
    pub fn update_priorities(
        &self,
        keys: &[u64],
        priorities: &[f32],
    ) -> Result<usize, ReplayError> {
        if keys.len() != priorities.len() {
            return Err(ReplayError::invalid(
                "priorities",
                format!(
                    "{} priorities for {} keys: one per key is needed",
                    priorities.len(),
                    keys.len()
                ),
            ));
        }
        if let Some((i, p)) = priorities
            .iter()
            .enumerate()
            .find(|(_, p)| !(p.is_finite() && **p >= 0.0))
        {
            return Err(ReplayError::invalid(
                "priorities",
                format!("priority {i} is {p}: priorities must be finite and >= 0"),
            ));
        }
        let mut g = lock(&self.inner);
        let Some(pr) = g.config.prioritized else {
            return Err(ReplayError::BadRequest(
                "prioritized replay is off (set `prioritized` in the replay config)".into(),
            ));
        };
        Ok(g.set_priorities(pr, keys, priorities))
    }

    /// Counts, rates and memory of the store.
    pub fn stats(&self) -> ReplayStats {
        let rejected = self.rejected.load(Ordering::Relaxed);
        lock(&self.inner).stats(rejected)
    }

    /// Number of distinct frames held (each transition references two; consecutive transitions
    /// share one).
    pub fn frames_stored(&self) -> usize {
        lock(&self.inner).frames_stored()
    }

    /// Checks the internal invariants (reference counts, byte totals, caps); for tests and for
    /// the service after a producer died. Returns a description of the first violation.
    pub fn check_consistency(&self) -> Result<(), String> {
        lock(&self.inner).check_consistency()
    }
}
