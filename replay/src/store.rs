//! The replay store: frames stored once and lz4-compressed, transitions referencing them, FIFO
//! eviction under a cap in transitions and in bytes, uniform or proportional prioritized
//! sampling, and a samples-per-insert rate limiter with finite timeouts.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use pedreg_proto::v1::{ActorStats, EpisodeReport, Frame, ReplayStats, Transition};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::sumtree::SumTree;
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
/// How far past a transition the sampler looks for the next one of its episode: the slots
/// between them are the other environments' steps of the same seconds, about one per
/// environment in the fleet. A successor farther away ends the return there (a shorter n).
const SUCCESSOR_SCAN: usize = 4096;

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

/// Bookkeeping bytes charged per stored frame (map entry, reference count, `Arc` header).
pub(crate) const FRAME_OVERHEAD: u64 = 64;
/// Bookkeeping bytes charged per stored transition (the slot plus its priority leaves).
pub(crate) const SLOT_OVERHEAD: u64 = std::mem::size_of::<Slot>() as u64 + 32;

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

/// One stored, compressed frame.
#[derive(Debug, Clone)]
pub(crate) struct StoredFrame {
    pub(crate) data: Arc<[u8]>,
    /// Slots and episode cursors that reference this frame.
    pub(crate) refs: u32,
}

/// One stored transition; frames by id.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Slot {
    pub(crate) key: u64,
    pub(crate) obs: u64,
    pub(crate) next: u64,
    pub(crate) weights_version: u64,
    pub(crate) episode: u64,
    pub(crate) actor_id: u32,
    pub(crate) env_id: u32,
    pub(crate) step: u32,
    pub(crate) reward: f32,
    pub(crate) action: u8,
    pub(crate) done: bool,
}

/// Where an environment's current episode stands: the frame its next transition starts from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Cursor {
    pub(crate) episode: u64,
    pub(crate) next_step: u32,
    pub(crate) last_frame: u64,
}

#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct Counters {
    pub(crate) inserted_total: u64,
    pub(crate) sampled_total: u64,
    pub(crate) evicted_total: u64,
    pub(crate) episodes_total: u64,
    pub(crate) reports_dropped: u64,
    pub(crate) insert_blocked: Duration,
    pub(crate) sample_blocked: Duration,
}

#[derive(Debug)]
struct Rates {
    at: Instant,
    inserted: u64,
    sampled: u64,
    insert_rate: f64,
    sample_rate: f64,
}

/// Everything behind the lock.
#[derive(Debug)]
pub(crate) struct Inner {
    pub(crate) config: ReplayConfig,
    pub(crate) frames: HashMap<u64, StoredFrame>,
    pub(crate) next_frame_id: u64,
    pub(crate) slots: VecDeque<Slot>,
    /// Key the next inserted transition gets; the oldest stored key is `next_key - slots.len()`.
    pub(crate) next_key: u64,
    pub(crate) cursors: HashMap<(u32, u32), Cursor>,
    /// Compressed bytes of all stored frames.
    pub(crate) frame_bytes: u64,
    /// Priorities (already raised to alpha) by `key % capacity`; `None` for uniform sampling.
    pub(crate) tree: Option<SumTree>,
    pub(crate) max_priority: f64,
    /// Rate limiter state: `samples_per_insert` per insert minus one per sampled transition.
    pub(crate) limiter_diff: f64,
    pub(crate) counters: Counters,
    pub(crate) actors: BTreeMap<u32, ActorStats>,
    pub(crate) reports: VecDeque<EpisodeReport>,
    pub(crate) rng: ChaCha8Rng,
    rates: Rates,
}

/// The replay store. `Send + Sync`, internally synchronised; its calls block (async callers use
/// `spawn_blocking`).
#[derive(Debug)]
pub struct ReplayStore {
    pub(crate) inner: Mutex<Inner>,
    insert_cv: Condvar,
    sample_cv: Condvar,
    pub(crate) rejected: AtomicU64,
}

/// A validated, compressed transition ready to be linked into the store.
pub(crate) struct Prepared {
    t: Transition,
    obs: Option<Arc<[u8]>>,
    next: Arc<[u8]>,
}

impl Inner {
    pub(crate) fn new(config: ReplayConfig, seed: u64) -> Self {
        let tree = config.prioritized.map(|_| SumTree::new(config.capacity));
        Self {
            frames: HashMap::new(),
            next_frame_id: 0,
            slots: VecDeque::new(),
            next_key: 0,
            cursors: HashMap::new(),
            frame_bytes: 0,
            tree,
            max_priority: 1.0,
            limiter_diff: 0.0,
            counters: Counters::default(),
            actors: BTreeMap::new(),
            reports: VecDeque::new(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            rates: Rates {
                at: Instant::now(),
                inserted: 0,
                sampled: 0,
                insert_rate: 0.0,
                sample_rate: 0.0,
            },
            config,
        }
    }

    pub(crate) fn bytes(&self) -> u64 {
        self.frame_bytes
            + FRAME_OVERHEAD * self.frames.len() as u64
            + SLOT_OVERHEAD * self.slots.len() as u64
    }

    pub(crate) fn front_key(&self) -> u64 {
        self.next_key - self.slots.len() as u64
    }

    fn slot_index(&self, key: u64) -> Option<usize> {
        let front = self.front_key();
        (key >= front && key < self.next_key).then(|| (key - front) as usize)
    }

    /// The stored key that lives in priority leaf `leaf`, if any.
    fn key_of_leaf(&self, leaf: usize) -> Option<u64> {
        let cap = self.config.capacity as u64;
        let front = self.front_key();
        let key = front + ((leaf as u64 + cap - front % cap) % cap);
        (key < self.next_key).then_some(key)
    }

    fn limiter_center(&self) -> f64 {
        self.config
            .samples_per_insert
            .map_or(0.0, |spi| spi * self.config.min_size_to_sample as f64)
    }

    fn insert_allowed(&self) -> bool {
        match self.config.samples_per_insert {
            None => true,
            Some(_) => {
                self.slots.len() < self.config.min_size_to_sample
                    || self.limiter_diff <= self.limiter_center() + self.config.spi_tolerance
            }
        }
    }

    fn sample_allowed(&self) -> bool {
        if self.slots.len() < self.config.min_size_to_sample.max(1) {
            return false;
        }
        match self.config.samples_per_insert {
            None => true,
            Some(_) => self.limiter_diff >= self.limiter_center() - self.config.spi_tolerance,
        }
    }

    fn limiter_detail(&self) -> String {
        match self.config.samples_per_insert {
            None => format!(
                "{} stored, {} needed before sampling",
                self.slots.len(),
                self.config.min_size_to_sample
            ),
            Some(spi) => format!(
                "{} stored (min {} to sample), samples_per_insert {spi}, diff {:.1} allowed {:.1} ..= {:.1}",
                self.slots.len(),
                self.config.min_size_to_sample,
                self.limiter_diff,
                self.limiter_center() - self.config.spi_tolerance,
                self.limiter_center() + self.config.spi_tolerance
            ),
        }
    }

    fn release_frame(&mut self, id: u64) {
        if let Some(f) = self.frames.get_mut(&id) {
            f.refs -= 1;
            if f.refs == 0 {
                let len = f.data.len() as u64;
                self.frames.remove(&id);
                self.frame_bytes -= len;
            }
        }
    }

    fn acquire_frame(&mut self, id: u64) {
        if let Some(f) = self.frames.get_mut(&id) {
            f.refs += 1;
        }
    }

    fn add_frame(&mut self, data: Arc<[u8]>) -> u64 {
        let id = self.next_frame_id;
        self.next_frame_id += 1;
        self.frame_bytes += data.len() as u64;
        self.frames.insert(id, StoredFrame { data, refs: 0 });
        id
    }

    /// Evicts the oldest transition; false when empty.
    pub(crate) fn evict_one(&mut self) -> bool {
        let Some(slot) = self.slots.pop_front() else {
            return false;
        };
        self.release_frame(slot.obs);
        self.release_frame(slot.next);
        let cap = self.config.capacity as u64;
        if let Some(tree) = self.tree.as_mut() {
            tree.set((slot.key % cap) as usize, None);
        }
        self.counters.evicted_total += 1;
        true
    }

    /// Links a validated transition: checks that its previous frame arrived, evicts to make room,
    /// stores. Nothing is changed when it fails.
    fn link(&mut self, p: Prepared) -> Result<(), ReplayError> {
        let t = &p.t;
        let env = (t.actor_id, t.env_id);
        let cursor = self.cursors.get(&env).copied();
        if t.step > 0 {
            match cursor {
                Some(c) if c.episode == t.episode && c.next_step == t.step => {}
                Some(c) => {
                    return Err(ReplayError::invalid(
                        "step",
                        format!(
                            "step {} of episode {} of actor {} env {} has no preceding step {}: \
                             the last frame received for this environment is step {} of episode {}",
                            t.step,
                            t.episode,
                            t.actor_id,
                            t.env_id,
                            t.step - 1,
                            c.next_step.saturating_sub(1),
                            c.episode
                        ),
                    ));
                }
                None => {
                    return Err(ReplayError::invalid(
                        "step",
                        format!(
                            "step {} of episode {} of actor {} env {} has no preceding step {}: \
                             no episode of this environment is open (send step 0 with `observation` first)",
                            t.step,
                            t.episode,
                            t.actor_id,
                            t.env_id,
                            t.step - 1
                        ),
                    ));
                }
            }
        }
        let incoming = p.next.len() as u64
            + p.obs.as_ref().map_or(0, |o| o.len() as u64)
            + 2 * FRAME_OVERHEAD
            + SLOT_OVERHEAD;
        while self.slots.len() >= self.config.capacity
            || (self.bytes() + incoming > self.config.max_bytes && !self.slots.is_empty())
        {
            self.evict_one();
        }

        let obs = match (p.obs, cursor) {
            (Some(data), prev) => {
                // A new episode: the previous one's cursor (if it never sent `done`) is closed.
                if let Some(prev) = prev {
                    self.release_frame(prev.last_frame);
                    self.cursors.remove(&env);
                }
                self.add_frame(data)
            }
            (None, Some(c)) => c.last_frame,
            (None, None) => unreachable!("checked above: step > 0 has a cursor"),
        };
        let next = self.add_frame(p.next);
        self.acquire_frame(obs);
        self.acquire_frame(next);
        // The cursor moves to the new frame (and holds it) unless the episode ended.
        if let Some(c) = self.cursors.remove(&env) {
            self.release_frame(c.last_frame);
        }
        if !t.done {
            self.acquire_frame(next);
            self.cursors.insert(
                env,
                Cursor {
                    episode: t.episode,
                    next_step: t.step + 1,
                    last_frame: next,
                },
            );
        }

        let key = self.next_key;
        self.next_key += 1;
        let cap = self.config.capacity as u64;
        if let (Some(tree), Some(pr)) = (self.tree.as_mut(), self.config.prioritized) {
            tree.set(
                (key % cap) as usize,
                Some(self.max_priority.powf(f64::from(pr.alpha))),
            );
        }
        self.slots.push_back(Slot {
            key,
            obs,
            next,
            weights_version: t.weights_version,
            episode: t.episode,
            actor_id: t.actor_id,
            env_id: t.env_id,
            step: t.step,
            reward: t.reward,
            action: t.action as u8,
            done: t.done,
        });
        self.counters.inserted_total += 1;
        if let Some(spi) = self.config.samples_per_insert {
            self.limiter_diff += spi;
        }
        let a = self.actors.entry(t.actor_id).or_insert_with(|| ActorStats {
            actor_id: t.actor_id,
            ..Default::default()
        });
        a.transitions += 1;
        a.last_weights_version = a.last_weights_version.max(t.weights_version);
        Ok(())
    }
}

/// Checks everything about a transition that does not depend on the store's state.
fn validate(
    t: &Transition,
    obs: Option<FrameRef<'_>>,
    next: Option<FrameRef<'_>>,
    config: &ReplayConfig,
) -> Result<(), ReplayError> {
    if t.actor_id >= config.max_actors {
        return Err(ReplayError::invalid(
            "actor_id",
            format!(
                "{} is not a known actor: valid ids are 0 ..= {}",
                t.actor_id,
                config.max_actors - 1
            ),
        ));
    }
    if t.env_id >= config.max_envs_per_actor {
        return Err(ReplayError::invalid(
            "env_id",
            format!(
                "{} is not a known environment id: valid ids are 0 ..= {}",
                t.env_id,
                config.max_envs_per_actor - 1
            ),
        ));
    }
    if t.action >= NUM_ACTIONS {
        return Err(ReplayError::invalid(
            "action",
            format!(
                "{} is out of range: valid actions are 0 ..= {} (up, down, left, right)",
                t.action,
                NUM_ACTIONS - 1
            ),
        ));
    }
    if !t.reward.is_finite() {
        return Err(ReplayError::invalid(
            "reward",
            format!("{} is not finite", t.reward),
        ));
    }
    if !(t.epsilon.is_finite() && (0.0..=1.0).contains(&t.epsilon)) {
        return Err(ReplayError::invalid(
            "epsilon",
            format!("{} is outside 0 ..= 1", t.epsilon),
        ));
    }
    let shape = config.frame;
    let check = |field: &'static str, f: FrameRef<'_>| {
        f.check_shape(shape.channels, shape.size)
            .map_err(|reason| ReplayError::invalid(field, reason))
    };
    match (obs, t.step) {
        (Some(o), 0) => check("observation", o)?,
        (None, 0) => {
            return Err(ReplayError::invalid(
                "observation",
                "missing: the first transition of an episode (step 0) must carry x_0",
            ));
        }
        (Some(_), step) => {
            return Err(ReplayError::invalid(
                "observation",
                format!(
                    "present at step {step}: only step 0 carries it, later steps reuse the previous next_observation"
                ),
            ));
        }
        (None, _) => {}
    }
    match next {
        Some(n) => check("next_observation", n)?,
        None => {
            return Err(ReplayError::invalid(
                "next_observation",
                "missing: every transition carries x_{t+1}",
            ));
        }
    }
    Ok(())
}

/// A borrowed frame (shape and CHW bytes), e.g. straight out of shared memory.
#[derive(Debug, Clone, Copy)]
pub struct FrameRef<'a> {
    pub channels: u32,
    pub height: u32,
    pub width: u32,
    pub data: &'a [u8],
}

impl<'a> From<&'a Frame> for FrameRef<'a> {
    fn from(f: &'a Frame) -> Self {
        Self {
            channels: f.channels,
            height: f.height,
            width: f.width,
            data: &f.data,
        }
    }
}

impl FrameRef<'_> {
    fn check_shape(&self, channels: u32, size: u32) -> Result<(), String> {
        if self.channels != channels || self.height != size || self.width != size {
            return Err(format!(
                "frame is {}x{}x{} (CxHxW) but {}x{}x{} was expected",
                self.channels, self.height, self.width, channels, size, size
            ));
        }
        let expected = channels as usize * size as usize * size as usize;
        if self.data.len() != expected {
            return Err(format!(
                "frame data holds {} bytes but {}x{}x{} needs {expected}",
                self.data.len(),
                channels,
                size,
                size
            ));
        }
        Ok(())
    }
}

/// How long a commit may wait on the rate limiter.
#[derive(Clone, Copy)]
pub(crate) enum Wait<'a> {
    /// Up to the configured `insert_timeout`, then [`ReplayError::Timeout`].
    Timeout,
    /// Until allowed or until the flag is set (then a timeout error).
    UntilStopped(&'a std::sync::atomic::AtomicBool),
}

pub(crate) fn compress(data: &[u8]) -> Arc<[u8]> {
    Arc::from(crate::codec::encode(data))
}

fn decompress_into(data: &[u8], out: &mut [u8]) -> Result<(), ReplayError> {
    crate::codec::decode(data, out)
}

fn lock(m: &Mutex<Inner>) -> MutexGuard<'_, Inner> {
    // A panic while holding the lock leaves the store consistent at the level of whole
    // operations (each either links completely or returns before changing anything).
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// What the sampler copies out under the lock; decompressed after it is released.
struct Picked {
    key: u64,
    obs: Arc<[u8]>,
    next: Arc<[u8]>,
    action: u8,
    reward: f32,
    done: bool,
    steps: u32,
    weight: f32,
    weights_version: u64,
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

    pub(crate) fn from_inner(inner: Inner, rejected: u64) -> Self {
        Self {
            inner: Mutex::new(inner),
            insert_cv: Condvar::new(),
            sample_cv: Condvar::new(),
            rejected: AtomicU64::new(rejected),
        }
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

    /// Validates, compresses and stores one transition. Blocks while the rate limiter holds
    /// inserts back, up to `insert_timeout`. A malformed transition is counted and refused with
    /// [`ReplayError::Invalid`]; nothing of it is stored.
    pub fn insert(&self, mut t: Transition) -> Result<(), ReplayError> {
        let obs = t.observation.take();
        let next = t.next_observation.take();
        let p = self.prepare(
            t,
            obs.as_ref().map(FrameRef::from),
            next.as_ref().map(FrameRef::from),
        )?;
        self.commit(p, Wait::Timeout)
    }

    /// [`ReplayStore::insert`] with the frames borrowed (the transition's own frame fields are
    /// ignored): what the shared-memory ingest uses to compress straight from shared memory.
    pub fn insert_borrowed(
        &self,
        t: Transition,
        obs: Option<FrameRef<'_>>,
        next: Option<FrameRef<'_>>,
    ) -> Result<(), ReplayError> {
        let p = self.prepare(t, obs, next)?;
        self.commit(p, Wait::Timeout)
    }

    /// Validates and compresses, without the lock.
    pub(crate) fn prepare(
        &self,
        mut t: Transition,
        obs: Option<FrameRef<'_>>,
        next: Option<FrameRef<'_>>,
    ) -> Result<Prepared, ReplayError> {
        let cfg = lock(&self.inner).config.clone();
        if let Err(e) = validate(&t, obs, next, &cfg) {
            self.count_rejected(&e);
            return Err(e);
        }
        // Compress outside the lock so that inserts from several transports run in parallel.
        let obs = obs.map(|o| compress(o.data));
        let next = compress(next.map_or(&[][..], |n| n.data));
        t.observation = None;
        t.next_observation = None;
        Ok(Prepared { t, obs, next })
    }

    /// Waits for the rate limiter, links and stores.
    pub(crate) fn commit(&self, prepared: Prepared, wait: Wait<'_>) -> Result<(), ReplayError> {
        let mut g = lock(&self.inner);
        if !g.insert_allowed() {
            let timeout = g.config.insert_timeout;
            let start = Instant::now();
            let mut round = Instant::now();
            while !g.insert_allowed() {
                let waited = round.elapsed();
                if waited >= timeout {
                    match wait {
                        Wait::UntilStopped(stop) if !stop.load(Ordering::Relaxed) => {
                            round = Instant::now();
                            continue;
                        }
                        _ => {
                            g.counters.insert_blocked += start.elapsed();
                            return Err(ReplayError::Timeout {
                                what: "insert",
                                waited: start.elapsed(),
                                detail: g.limiter_detail(),
                            });
                        }
                    }
                }
                let chunk = match wait {
                    Wait::Timeout => timeout - waited,
                    Wait::UntilStopped(_) => (timeout - waited).min(Duration::from_millis(100)),
                };
                g = self
                    .insert_cv
                    .wait_timeout(g, chunk)
                    .unwrap_or_else(|e| e.into_inner())
                    .0;
                if let Wait::UntilStopped(stop) = wait
                    && stop.load(Ordering::Relaxed)
                {
                    g.counters.insert_blocked += start.elapsed();
                    return Err(ReplayError::Timeout {
                        what: "insert",
                        waited: start.elapsed(),
                        detail: "the ingest is stopping".into(),
                    });
                }
            }
            g.counters.insert_blocked += start.elapsed();
        }
        match g.link(prepared) {
            Ok(()) => {
                drop(g);
                self.sample_cv.notify_all();
                Ok(())
            }
            Err(e) => {
                drop(g);
                self.count_rejected(&e);
                Err(e)
            }
        }
    }

    fn count_rejected(&self, e: &ReplayError) {
        if let ReplayError::Invalid { field, reason } = e {
            self.record_rejected(field, reason);
        }
    }

    /// Records an episode report (for the training curve) and the actor's statistics.
    pub fn report_episode(&self, e: EpisodeReport) -> Result<(), ReplayError> {
        let mut g = lock(&self.inner);
        let invalid = if e.actor_id >= g.config.max_actors {
            Some(ReplayError::invalid(
                "actor_id",
                format!(
                    "{} is not a known actor: valid ids are 0 ..= {}",
                    e.actor_id,
                    g.config.max_actors - 1
                ),
            ))
        } else if e.env_id >= g.config.max_envs_per_actor {
            Some(ReplayError::invalid(
                "env_id",
                format!(
                    "{} is not a known environment id: valid ids are 0 ..= {}",
                    e.env_id,
                    g.config.max_envs_per_actor - 1
                ),
            ))
        } else if !e.accumulated_outflow.is_finite() {
            Some(ReplayError::invalid(
                "accumulated_outflow",
                format!("{} is not finite", e.accumulated_outflow),
            ))
        } else {
            None
        };
        if let Some(err) = invalid {
            drop(g);
            self.count_rejected(&err);
            return Err(err);
        }
        g.counters.episodes_total += 1;
        let a = g.actors.entry(e.actor_id).or_insert_with(|| ActorStats {
            actor_id: e.actor_id,
            ..Default::default()
        });
        a.episodes += 1;
        a.last_accumulated_outflow = e.accumulated_outflow;
        a.last_weights_version = a.last_weights_version.max(e.weights_version);
        if g.reports.len() >= MAX_EPISODE_REPORTS {
            g.reports.pop_front();
            g.counters.reports_dropped += 1;
            tracing::warn!(
                dropped = g.counters.reports_dropped,
                "episode report buffer full: drain_episode_reports is not being called"
            );
        }
        g.reports.push_back(e);
        Ok(())
    }

    /// The episode reports received since the last call, oldest first.
    pub fn drain_episode_reports(&self) -> Vec<EpisodeReport> {
        lock(&self.inner).reports.drain(..).collect()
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
        returns.validate()?;
        if batch_size == 0 || batch_size > MAX_BATCH {
            return Err(ReplayError::BadRequest(format!(
                "batch_size {batch_size} is outside 1 ..= {MAX_BATCH}"
            )));
        }
        let mut g = lock(&self.inner);
        if !g.sample_allowed() {
            let timeout = g.config.sample_timeout;
            let start = Instant::now();
            while !g.sample_allowed() {
                let waited = start.elapsed();
                if waited >= timeout {
                    g.counters.sample_blocked += waited;
                    return Err(ReplayError::Timeout {
                        what: "sample",
                        waited,
                        detail: g.limiter_detail(),
                    });
                }
                g = self
                    .sample_cv
                    .wait_timeout(g, timeout - waited)
                    .unwrap_or_else(|e| e.into_inner())
                    .0;
            }
            g.counters.sample_blocked += start.elapsed();
        }
        let picked = g.pick(batch_size, returns)?;
        g.counters.sampled_total += batch_size as u64;
        if g.config.samples_per_insert.is_some() {
            g.limiter_diff -= batch_size as f64;
        }
        let shape = g.config.frame;
        drop(g);
        self.insert_cv.notify_all();
        decode(picked, shape)
    }

    /// One stored transition by key, without touching the rate limiter or counters.
    pub fn get(&self, key: u64) -> Option<Batch> {
        let g = lock(&self.inner);
        let i = g.slot_index(key)?;
        let picked = g.picked(i, 1.0, Returns::ONE_STEP)?;
        let shape = g.config.frame;
        drop(g);
        decode(vec![picked], shape).ok()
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
        let cap = g.config.capacity as u64;
        let mut updated = 0;
        for (&key, &p) in keys.iter().zip(priorities) {
            if g.slot_index(key).is_none() {
                continue;
            }
            let p = f64::from(p) + f64::from(pr.eps);
            g.max_priority = g.max_priority.max(p);
            if let Some(tree) = g.tree.as_mut() {
                tree.set((key % cap) as usize, Some(p.powf(f64::from(pr.alpha))));
            }
            updated += 1;
        }
        Ok(updated)
    }

    /// Counts, rates and memory of the store.
    pub fn stats(&self) -> ReplayStats {
        let mut g = lock(&self.inner);
        let now = Instant::now();
        let dt = now.duration_since(g.rates.at).as_secs_f64();
        if dt >= 1.0 {
            let (ins, smp) = (g.counters.inserted_total, g.counters.sampled_total);
            g.rates.insert_rate = (ins - g.rates.inserted) as f64 / dt;
            g.rates.sample_rate = (smp - g.rates.sampled) as f64 / dt;
            g.rates.at = now;
            g.rates.inserted = ins;
            g.rates.sampled = smp;
        }
        let size = g.slots.len() as u64;
        let bytes = g.bytes();
        ReplayStats {
            size,
            capacity: g.config.capacity as u64,
            bytes,
            byte_capacity: g.config.max_bytes,
            inserted_total: g.counters.inserted_total,
            sampled_total: g.counters.sampled_total,
            evicted_total: g.counters.evicted_total,
            rejected_total: self.rejected.load(Ordering::Relaxed),
            insert_rate: g.rates.insert_rate,
            sample_rate: g.rates.sample_rate,
            insert_blocked_seconds: g.counters.insert_blocked.as_secs_f64(),
            sample_blocked_seconds: g.counters.sample_blocked.as_secs_f64(),
            actors: g.actors.values().cloned().collect(),
            episodes_total: g.counters.episodes_total,
            mean_bytes_per_transition: if size == 0 {
                0.0
            } else {
                bytes as f64 / size as f64
            },
        }
    }

    /// Number of distinct frames held (each transition references two; consecutive transitions
    /// share one).
    pub fn frames_stored(&self) -> usize {
        lock(&self.inner).frames.len()
    }

    /// Checks the internal invariants (reference counts, byte totals, caps); for tests and for
    /// the service after a producer died. Returns a description of the first violation.
    pub fn check_consistency(&self) -> Result<(), String> {
        let g = lock(&self.inner);
        let mut refs: HashMap<u64, u32> = HashMap::new();
        for (i, s) in g.slots.iter().enumerate() {
            if s.key != g.front_key() + i as u64 {
                return Err(format!("slot {i} has key {} out of order", s.key));
            }
            *refs.entry(s.obs).or_default() += 1;
            *refs.entry(s.next).or_default() += 1;
        }
        for c in g.cursors.values() {
            *refs.entry(c.last_frame).or_default() += 1;
        }
        if refs.len() != g.frames.len() {
            return Err(format!(
                "{} frames referenced but {} stored",
                refs.len(),
                g.frames.len()
            ));
        }
        let mut bytes = 0;
        for (id, n) in &refs {
            let Some(f) = g.frames.get(id) else {
                return Err(format!("frame {id} referenced but missing"));
            };
            if f.refs != *n {
                return Err(format!("frame {id} counts {} refs but has {n}", f.refs));
            }
            bytes += f.data.len() as u64;
        }
        if bytes != g.frame_bytes {
            return Err(format!(
                "frame bytes {bytes} but {} accounted",
                g.frame_bytes
            ));
        }
        if g.slots.len() > g.config.capacity {
            return Err(format!(
                "{} slots over capacity {}",
                g.slots.len(),
                g.config.capacity
            ));
        }
        if g.slots.len() > 1 && g.bytes() > g.config.max_bytes {
            return Err(format!(
                "{} bytes over the cap {}",
                g.bytes(),
                g.config.max_bytes
            ));
        }
        Ok(())
    }
}

impl Inner {
    fn picked(&self, i: usize, weight: f32, returns: Returns) -> Option<Picked> {
        let first = self.slots.get(i)?;
        let (mut last, mut at) = (first, i);
        let (mut reward, mut discount, mut steps) = (first.reward, 1.0f32, 1);
        while steps < returns.steps && !last.done {
            let Some(next) = self.successor(at) else {
                break;
            };
            discount *= returns.gamma;
            reward += discount * self.slots[next].reward;
            (last, at, steps) = (&self.slots[next], next, steps + 1);
        }
        Some(Picked {
            key: first.key,
            obs: self.frames.get(&first.obs)?.data.clone(),
            next: self.frames.get(&last.next)?.data.clone(),
            action: first.action,
            reward,
            done: last.done,
            steps,
            weight,
            weights_version: first.weights_version,
        })
    }

    /// The slot of the step after slot `i` in its episode, if it has arrived: the next slot of
    /// the same environment (each environment's transitions are linked in order), when it
    /// continues the same episode.
    fn successor(&self, i: usize) -> Option<usize> {
        let s = self.slots.get(i)?;
        let end = self.slots.len().min(i + 1 + SUCCESSOR_SCAN);
        let next = (i + 1..end).find(|&j| {
            let o = &self.slots[j];
            o.actor_id == s.actor_id && o.env_id == s.env_id
        })?;
        let o = &self.slots[next];
        (o.episode == s.episode && o.step == s.step + 1).then_some(next)
    }

    fn pick(&mut self, batch: usize, returns: Returns) -> Result<Vec<Picked>, ReplayError> {
        let n = self.slots.len();
        let mut out = Vec::with_capacity(batch);
        match (self.config.prioritized, self.tree.as_ref()) {
            (Some(pr), Some(tree)) => {
                let total = tree.total();
                let min = tree.min();
                let seg = total / batch as f64;
                let mut leaves = Vec::with_capacity(batch);
                for b in 0..batch {
                    let u = (b as f64 + self.rng.random::<f64>()) * seg;
                    leaves.push(tree.find(u));
                }
                for leaf in leaves {
                    let tree = self.tree.as_ref().expect("prioritized store has a tree");
                    let p = tree.get(leaf);
                    // w_i / max_j w_j = (p_i / p_min)^-beta; 1 when all priorities are equal.
                    let weight = (p / min).powf(-f64::from(pr.beta)) as f32;
                    let key = self.key_of_leaf(leaf).ok_or_else(|| {
                        ReplayError::Corrupt(format!("priority leaf {leaf} holds no transition"))
                    })?;
                    let i = self
                        .slot_index(key)
                        .expect("key_of_leaf returns stored keys");
                    out.push(self.picked(i, weight, returns).ok_or_else(|| {
                        ReplayError::Corrupt(format!("transition {key} lost a frame"))
                    })?);
                }
            }
            _ => {
                for _ in 0..batch {
                    let i = self.rng.random_range(0..n);
                    out.push(self.picked(i, 1.0, returns).ok_or_else(|| {
                        ReplayError::Corrupt(format!("transition at {i} lost a frame"))
                    })?);
                }
            }
        }
        Ok(out)
    }
}

fn decode(picked: Vec<Picked>, shape: FrameShape) -> Result<Batch, ReplayError> {
    let fb = shape.bytes();
    let n = picked.len();
    let mut batch = Batch {
        keys: Vec::with_capacity(n),
        observations: vec![0; n * fb],
        next_observations: vec![0; n * fb],
        actions: Vec::with_capacity(n),
        rewards: Vec::with_capacity(n),
        dones: Vec::with_capacity(n),
        steps: Vec::with_capacity(n),
        weights: Vec::with_capacity(n),
        weights_versions: Vec::with_capacity(n),
        shape,
    };
    for (i, p) in picked.into_iter().enumerate() {
        decompress_into(&p.obs, &mut batch.observations[i * fb..(i + 1) * fb])?;
        decompress_into(&p.next, &mut batch.next_observations[i * fb..(i + 1) * fb])?;
        batch.keys.push(p.key);
        batch.actions.push(u32::from(p.action));
        batch.rewards.push(p.reward);
        batch.dones.push(p.done);
        batch.steps.push(p.steps);
        batch.weights.push(p.weight);
        batch.weights_versions.push(p.weights_version);
    }
    Ok(batch)
}
