//! The ring of stored transitions behind the store's lock: frames kept once with reference
//! counts, each environment's open episode, linking a new transition and FIFO eviction.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::Arc;
use std::time::{Duration, Instant};

use pedreg_proto::v1::{ActorStats, EpisodeReport, ReplayStats};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::limiter::Limiter;
use super::{MAX_EPISODE_REPORTS, Prepared};
use crate::sumtree::SumTree;
use crate::{Prioritized, ReplayConfig, ReplayError, Resends};

/// Bookkeeping bytes charged per stored frame (map entry, reference count, `Arc` header).
const FRAME_OVERHEAD: u64 = 64;
/// Bookkeeping bytes charged per stored transition (the slot plus its priority leaves).
const SLOT_OVERHEAD: u64 = std::mem::size_of::<Slot>() as u64 + 32;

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
    pub(crate) demonstration: bool,
}

/// Where an environment's current episode stands: the frame its next transition starts from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Cursor {
    pub(crate) episode: u64,
    pub(crate) next_step: u32,
    pub(crate) last_frame: u64,
}

/// What one insert did: stored, or recognised as a resend of an item its session stored before.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Inserted {
    Stored,
    Duplicate,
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

/// The insert and sample rates of [`ReplayStats`], measured over at least a second.
#[derive(Debug)]
struct Rates {
    at: Instant,
    inserted: u64,
    sampled: u64,
    insert_rate: f64,
    sample_rate: f64,
}

/// The part of the store a snapshot holds: what [`Inner::image`] copies under the lock and
/// [`Inner::restore`] rebuilds a store from.
pub(crate) struct Image {
    pub(crate) config: ReplayConfig,
    pub(crate) counters: Counters,
    pub(crate) rejected: u64,
    pub(crate) limiter_diff: f64,
    pub(crate) max_priority: f64,
    pub(crate) next_key: u64,
    pub(crate) next_frame_id: u64,
    pub(crate) rng: ChaCha8Rng,
    /// Sorted by id, so that the file is canonical.
    pub(crate) frames: Vec<(u64, StoredFrame)>,
    pub(crate) slots: VecDeque<Slot>,
    /// Sorted by environment.
    pub(crate) cursors: Vec<((u32, u32), Cursor)>,
    /// Priority leaf of each slot, in slot order (empty for uniform sampling).
    pub(crate) priorities: Vec<f64>,
    pub(crate) actors: Vec<ActorStats>,
    pub(crate) reports: Vec<EpisodeReport>,
}

/// Everything behind the store's lock. The fields are private to the store's modules.
#[derive(Debug)]
pub(crate) struct Inner {
    pub(super) config: ReplayConfig,
    pub(super) frames: HashMap<u64, StoredFrame>,
    next_frame_id: u64,
    pub(super) slots: VecDeque<Slot>,
    /// Key the next inserted transition gets; the oldest stored key is `next_key - slots.len()`.
    next_key: u64,
    cursors: HashMap<(u32, u32), Cursor>,
    /// Per (actor, env), what its sending session stored last (duplicate detection). Not in
    /// snapshots: a restored store accepts the first resends again, or refuses them as orphans
    /// when their episode's frames were not saved.
    resends: Resends,
    /// Resent items dropped as duplicates since start.
    duplicates: u64,
    /// Compressed bytes of all stored frames.
    frame_bytes: u64,
    /// Priorities (already raised to alpha) by `key % capacity`; `None` for uniform sampling.
    pub(super) tree: Option<SumTree>,
    max_priority: f64,
    pub(super) limiter: Limiter,
    pub(super) counters: Counters,
    actors: BTreeMap<u32, ActorStats>,
    reports: VecDeque<EpisodeReport>,
    pub(super) rng: ChaCha8Rng,
    rates: Rates,
}

impl Inner {
    pub(super) fn new(config: ReplayConfig, seed: u64) -> Self {
        let tree = config.prioritized.map(|_| SumTree::new(config.capacity));
        Self {
            frames: HashMap::new(),
            next_frame_id: 0,
            slots: VecDeque::new(),
            next_key: 0,
            cursors: HashMap::new(),
            resends: Resends::default(),
            duplicates: 0,
            frame_bytes: 0,
            tree,
            max_priority: 1.0,
            limiter: Limiter::new(&config),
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

    /// Copies the index for a snapshot (frames are shared, not copied); unsorted, so that the
    /// caller can sort after releasing the lock.
    pub(super) fn image(&self, rejected: u64) -> Image {
        let cap = self.config.capacity as u64;
        let priorities = self.tree.as_ref().map_or_else(Vec::new, |t| {
            self.slots
                .iter()
                .map(|s| t.get((s.key % cap) as usize))
                .collect()
        });
        Image {
            config: self.config.clone(),
            counters: self.counters.clone(),
            rejected,
            limiter_diff: self.limiter.diff(),
            max_priority: self.max_priority,
            next_key: self.next_key,
            next_frame_id: self.next_frame_id,
            rng: self.rng.clone(),
            frames: self.frames.iter().map(|(k, v)| (*k, v.clone())).collect(),
            slots: self.slots.clone(),
            cursors: self.cursors.iter().map(|(k, v)| (*k, *v)).collect(),
            priorities,
            actors: self.actors.values().cloned().collect(),
            reports: self.reports.iter().cloned().collect(),
        }
    }

    /// Rebuilds the store a snapshot holds under `config`, which may differ from the one it was
    /// written under: the oldest are evicted to fit a smaller capacity or byte cap, priorities
    /// are converted to a new alpha, and the rate limiter is re-centred to new settings.
    pub(super) fn restore(image: Image, config: ReplayConfig) -> Result<Self, ReplayError> {
        let saved = image.config;
        let mut inner = Inner::new(config.clone(), 0);
        inner.frames = image.frames.into_iter().collect::<HashMap<_, _>>();
        inner.frame_bytes = inner.frames.values().map(|f| f.data.len() as u64).sum();
        inner.next_frame_id = image.next_frame_id;
        inner.next_key = image.next_key;
        inner.cursors = image.cursors.into_iter().collect();
        inner.counters = image.counters;
        inner.max_priority = image.max_priority;
        inner.limiter = Limiter::restored(&config, &saved, image.limiter_diff);
        inner.actors = image.actors.into_iter().map(|a| (a.actor_id, a)).collect();
        inner.reports = image.reports.into_iter().collect();
        inner.rng = image.rng;
        if let Some(first) = image.slots.front()
            && first.key + image.slots.len() as u64 != image.next_key
        {
            return Err(ReplayError::Corrupt(
                "transition keys are not contiguous".into(),
            ));
        }
        inner.slots = image.slots;
        for s in &inner.slots {
            if !inner.frames.contains_key(&s.obs) || !inner.frames.contains_key(&s.next) {
                return Err(ReplayError::Corrupt(format!(
                    "transition {} references a missing frame",
                    s.key
                )));
            }
        }

        // Priorities: the saved leaves are p^alpha_saved in slot order. Under the same alpha they
        // are kept bit for bit; a new alpha converts them through the raw priority p.
        let new_alpha = config.prioritized.map(|p| f64::from(p.alpha));
        let leaves: Vec<f64> = (0..inner.slots.len())
            .map(
                |i| match (saved.prioritized, image.priorities.get(i), new_alpha) {
                    (Some(old), Some(&leaf), Some(a)) if f64::from(old.alpha) == a => leaf,
                    (Some(old), Some(&leaf), Some(a)) if old.alpha > 0.0 && leaf > 0.0 => {
                        leaf.powf(1.0 / f64::from(old.alpha)).powf(a)
                    }
                    (_, _, a) => inner.max_priority.powf(a.unwrap_or(1.0)),
                },
            )
            .collect();
        // A smaller capacity or byte cap: evict the oldest, then build the priority tree over the
        // survivors (leaves are `key % capacity`, which changes with the capacity).
        inner.tree = None;
        while inner.slots.len() > config.capacity
            || (inner.bytes() > config.max_bytes && inner.slots.len() > 1)
        {
            inner.evict_one();
        }
        if config.prioritized.is_some() {
            let mut tree = SumTree::new(config.capacity);
            let cap = config.capacity as u64;
            let skip = leaves.len() - inner.slots.len();
            for (s, leaf) in inner.slots.iter().zip(&leaves[skip..]) {
                tree.set((s.key % cap) as usize, Some(*leaf));
            }
            inner.tree = Some(tree);
        }
        Ok(inner)
    }

    /// Bytes charged against `max_bytes`: compressed frames plus bookkeeping.
    fn bytes(&self) -> u64 {
        self.frame_bytes
            + FRAME_OVERHEAD * self.frames.len() as u64
            + SLOT_OVERHEAD * self.slots.len() as u64
    }

    fn front_key(&self) -> u64 {
        self.next_key - self.slots.len() as u64
    }

    pub(super) fn slot_index(&self, key: u64) -> Option<usize> {
        let front = self.front_key();
        (key >= front && key < self.next_key).then(|| (key - front) as usize)
    }

    /// The stored key that lives in priority leaf `leaf`, if any.
    pub(super) fn key_of_leaf(&self, leaf: usize) -> Option<u64> {
        let cap = self.config.capacity as u64;
        let front = self.front_key();
        let key = front + ((leaf as u64 + cap - front % cap) % cap);
        (key < self.next_key).then_some(key)
    }

    pub(super) fn frames_stored(&self) -> usize {
        self.frames.len()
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
    fn evict_one(&mut self) -> bool {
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
    pub(super) fn link(&mut self, p: Prepared) -> Result<Inserted, ReplayError> {
        let t = &p.meta;
        let env = (t.actor_id, t.env_id);
        if let Some(session) = p.session {
            let key = (t.episode, t.step);
            if self.resends.is_resent_transition(session, env, key) {
                self.duplicates += 1;
                return Ok(Inserted::Duplicate);
            }
        }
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
            demonstration: t.demonstration,
        });
        self.counters.inserted_total += 1;
        self.limiter.inserted();
        let a = self.actor(t.actor_id);
        a.transitions += 1;
        a.last_weights_version = a.last_weights_version.max(t.weights_version);
        if let Some(session) = p.session {
            self.resends
                .stored_transition(session, env, (t.episode, t.step));
        }
        Ok(Inserted::Stored)
    }

    fn actor(&mut self, actor_id: u32) -> &mut ActorStats {
        self.actors.entry(actor_id).or_insert_with(|| ActorStats {
            actor_id,
            ..Default::default()
        })
    }

    /// Counts a validated episode report into its actor's statistics and keeps it for
    /// [`Inner::drain_reports`], dropping the oldest beyond [`MAX_EPISODE_REPORTS`].
    pub(super) fn record_episode(&mut self, e: EpisodeReport, session: Option<u64>) -> Inserted {
        if let Some(session) = session
            && !self
                .resends
                .new_report(session, (e.actor_id, e.env_id), e.episode)
        {
            self.duplicates += 1;
            return Inserted::Duplicate;
        }
        self.counters.episodes_total += 1;
        let a = self.actor(e.actor_id);
        a.episodes += 1;
        a.last_accumulated_outflow = e.accumulated_outflow;
        a.last_weights_version = a.last_weights_version.max(e.weights_version);
        if self.reports.len() >= MAX_EPISODE_REPORTS {
            self.reports.pop_front();
            self.counters.reports_dropped += 1;
            tracing::warn!(
                dropped = self.counters.reports_dropped,
                "episode report buffer full: drain_episode_reports is not being called"
            );
        }
        self.reports.push_back(e);
        Inserted::Stored
    }

    pub(super) fn drain_reports(&mut self) -> Vec<EpisodeReport> {
        self.reports.drain(..).collect()
    }

    /// Sets checked priorities of the keys still stored; returns how many.
    pub(super) fn set_priorities(
        &mut self,
        pr: Prioritized,
        keys: &[u64],
        priorities: &[f32],
    ) -> usize {
        let cap = self.config.capacity as u64;
        let mut updated = 0;
        for (&key, &p) in keys.iter().zip(priorities) {
            if self.slot_index(key).is_none() {
                continue;
            }
            let p = f64::from(p) + f64::from(pr.eps);
            self.max_priority = self.max_priority.max(p);
            if let Some(tree) = self.tree.as_mut() {
                tree.set((key % cap) as usize, Some(p.powf(f64::from(pr.alpha))));
            }
            updated += 1;
        }
        updated
    }

    /// Counts, rates (refreshed at most once a second) and memory.
    pub(super) fn stats(&mut self, rejected_total: u64) -> ReplayStats {
        let now = Instant::now();
        let dt = now.duration_since(self.rates.at).as_secs_f64();
        if dt >= 1.0 {
            let (ins, smp) = (self.counters.inserted_total, self.counters.sampled_total);
            self.rates.insert_rate = (ins - self.rates.inserted) as f64 / dt;
            self.rates.sample_rate = (smp - self.rates.sampled) as f64 / dt;
            self.rates.at = now;
            self.rates.inserted = ins;
            self.rates.sampled = smp;
        }
        let size = self.slots.len() as u64;
        let bytes = self.bytes();
        ReplayStats {
            size,
            capacity: self.config.capacity as u64,
            bytes,
            byte_capacity: self.config.max_bytes,
            inserted_total: self.counters.inserted_total,
            sampled_total: self.counters.sampled_total,
            evicted_total: self.counters.evicted_total,
            rejected_total,
            duplicates_total: self.duplicates,
            insert_rate: self.rates.insert_rate,
            sample_rate: self.rates.sample_rate,
            insert_blocked_seconds: self.counters.insert_blocked.as_secs_f64(),
            sample_blocked_seconds: self.counters.sample_blocked.as_secs_f64(),
            actors: self.actors.values().cloned().collect(),
            episodes_total: self.counters.episodes_total,
            mean_bytes_per_transition: if size == 0 {
                0.0
            } else {
                bytes as f64 / size as f64
            },
        }
    }

    /// The invariants: keys in order, reference counts, byte totals, caps. Returns a description
    /// of the first violation.
    pub(super) fn check_consistency(&self) -> Result<(), String> {
        let mut refs: HashMap<u64, u32> = HashMap::new();
        for (i, s) in self.slots.iter().enumerate() {
            if s.key != self.front_key() + i as u64 {
                return Err(format!("slot {i} has key {} out of order", s.key));
            }
            *refs.entry(s.obs).or_default() += 1;
            *refs.entry(s.next).or_default() += 1;
        }
        for c in self.cursors.values() {
            *refs.entry(c.last_frame).or_default() += 1;
        }
        if refs.len() != self.frames.len() {
            return Err(format!(
                "{} frames referenced but {} stored",
                refs.len(),
                self.frames.len()
            ));
        }
        let mut bytes = 0;
        for (id, n) in &refs {
            let Some(f) = self.frames.get(id) else {
                return Err(format!("frame {id} referenced but missing"));
            };
            if f.refs != *n {
                return Err(format!("frame {id} counts {} refs but has {n}", f.refs));
            }
            bytes += f.data.len() as u64;
        }
        if bytes != self.frame_bytes {
            return Err(format!(
                "frame bytes {bytes} but {} accounted",
                self.frame_bytes
            ));
        }
        if self.slots.len() > self.config.capacity {
            return Err(format!(
                "{} slots over capacity {}",
                self.slots.len(),
                self.config.capacity
            ));
        }
        if self.slots.len() > 1 && self.bytes() > self.config.max_bytes {
            return Err(format!(
                "{} bytes over the cap {}",
                self.bytes(),
                self.config.max_bytes
            ));
        }
        Ok(())
    }
}
