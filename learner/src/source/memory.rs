//! A fixed set of transitions in memory as a [`BatchSource`].

use std::sync::Mutex;

use pedreg_replay::{Batch, FrameShape};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::BatchSource;
use crate::LearnerError;

/// One stored transition of a [`MemorySource`].
#[derive(Debug, Clone, PartialEq)]
pub struct MemoryTransition {
    pub observation: Vec<u8>,
    pub action: u32,
    pub reward: f32,
    pub next_observation: Vec<u8>,
    pub done: bool,
}

/// A fixed set of transitions sampled uniformly with replacement (tests, benchmarks).
pub struct MemorySource {
    transitions: Vec<MemoryTransition>,
    shape: FrameShape,
    rng: Mutex<ChaCha8Rng>,
}

impl MemorySource {
    pub fn new(transitions: Vec<MemoryTransition>, channels: u32, size: u32, seed: u64) -> Self {
        Self {
            transitions,
            shape: FrameShape { channels, size },
            rng: Mutex::new(ChaCha8Rng::seed_from_u64(seed)),
        }
    }

    /// `count` transitions of random images and rewards (for benchmarks).
    pub fn random(count: usize, channels: u32, size: u32, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let image = channels as usize * size as usize * size as usize;
        let mut frame = || (0..image).map(|_| rng.random::<u8>()).collect::<Vec<u8>>();
        let mut transitions = Vec::with_capacity(count);
        for i in 0..count {
            transitions.push(MemoryTransition {
                observation: frame(),
                action: (i % 4) as u32,
                reward: (i % 7) as f32 * 0.5,
                next_observation: frame(),
                done: i % 50 == 49,
            });
        }
        Self::new(transitions, channels, size, seed)
    }
}

impl BatchSource for MemorySource {
    fn sample(&self, batch_size: usize) -> Result<Option<Batch>, LearnerError> {
        if self.transitions.is_empty() {
            return Ok(None);
        }
        let picks: Vec<usize> = {
            let mut rng = self.rng.lock().expect("rng lock");
            (0..batch_size)
                .map(|_| rng.random_range(0..self.transitions.len()))
                .collect()
        };
        let picked: Vec<&MemoryTransition> = picks.iter().map(|&i| &self.transitions[i]).collect();
        let images = |image: fn(&MemoryTransition) -> &[u8]| {
            picked.iter().map(|t| image(t)).collect::<Vec<_>>().concat()
        };
        let batch = Batch {
            keys: picks.iter().map(|&i| i as u64).collect(),
            observations: images(|t| &t.observation),
            next_observations: images(|t| &t.next_observation),
            actions: picked.iter().map(|t| t.action).collect(),
            rewards: picked.iter().map(|t| t.reward).collect(),
            dones: picked.iter().map(|t| t.done).collect(),
            steps: vec![1; batch_size],
            weights: vec![1.0; batch_size],
            weights_versions: vec![0; batch_size],
            demonstrations: vec![false; batch_size],
            shape: self.shape,
        };
        Ok(Some(batch))
    }

    fn update_priorities(&self, _: &[u64], _: &[f32]) -> Result<(), LearnerError> {
        Ok(())
    }

    fn prioritized(&self) -> bool {
        false
    }

    fn len(&self) -> u64 {
        self.transitions.len() as u64
    }
}
#[cfg(test)]
mod tests {
    use super::*;
    use crate::source::check_batch;

    #[test]
    fn memory_source_samples_consistent_batches() {
        let source = MemorySource::random(10, 3, 36, 1);
        let batch = source.sample(8).unwrap().unwrap();
        check_batch(&batch).unwrap();
        assert_eq!(batch.len(), 8);
    }
}
