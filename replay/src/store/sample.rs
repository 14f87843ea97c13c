//! Sampling: picking transitions under the lock (uniformly or by priority, summing n-step
//! returns) and decompressing them into a [`Batch`] after it is released.

use std::sync::Arc;

use rand::Rng;

use super::ring::Inner;
use super::{Batch, Returns};
use crate::{FrameShape, ReplayError};

/// How far past a transition the sampler looks for the next one of its episode: the slots
/// between them are the other environments' steps of the same seconds, about one per
/// environment in the fleet. A successor farther away ends the return there (a shorter n).
const SUCCESSOR_SCAN: usize = 4096;

/// What the sampler copies out under the lock; decompressed after it is released.
pub(super) struct Picked {
    key: u64,
    obs: Arc<[u8]>,
    next: Arc<[u8]>,
    action: u8,
    reward: f32,
    done: bool,
    steps: u32,
    weight: f32,
    weights_version: u64,
    demonstration: bool,
}

impl Inner {
    /// The transition in slot `i` with its reward summed over `returns`; `None` when the slot
    /// or one of its frames is missing.
    pub(super) fn picked(&self, i: usize, weight: f32, returns: Returns) -> Option<Picked> {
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
            demonstration: first.demonstration,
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

    /// Picks `batch` transitions with replacement: stratified by priority when prioritized
    /// (with importance weights), uniformly otherwise.
    pub(super) fn pick(
        &mut self,
        batch: usize,
        returns: Returns,
    ) -> Result<Vec<Picked>, ReplayError> {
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

/// Decompresses the picked transitions into one columnar batch.
pub(super) fn decode(picked: Vec<Picked>, shape: FrameShape) -> Result<Batch, ReplayError> {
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
        demonstrations: Vec::with_capacity(n),
        shape,
    };
    for (i, p) in picked.into_iter().enumerate() {
        crate::codec::decode(&p.obs, &mut batch.observations[i * fb..(i + 1) * fb])?;
        crate::codec::decode(&p.next, &mut batch.next_observations[i * fb..(i + 1) * fb])?;
        batch.keys.push(p.key);
        batch.actions.push(u32::from(p.action));
        batch.rewards.push(p.reward);
        batch.dones.push(p.done);
        batch.steps.push(p.steps);
        batch.weights.push(p.weight);
        batch.weights_versions.push(p.weights_version);
        batch.demonstrations.push(p.demonstration);
    }
    Ok(batch)
}
