//! Where batches come from: a small trait the update loop samples through (the embedded replay
//! store, a remote replay over gRPC, or an in-memory source for tests and benchmarks), and a
//! prefetch thread that samples and moves batches to the device while the update runs.

use std::sync::Mutex;
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, atomic::AtomicBool, atomic::Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::Device;

use crate::LearnerError;
use crate::dqn::DeviceBatch;

/// A sampled batch on the host: `batch × channels × size × size` u8 images, CHW.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainBatch {
    pub keys: Vec<u64>,
    pub observations: Vec<u8>,
    pub next_observations: Vec<u8>,
    pub actions: Vec<u32>,
    pub rewards: Vec<f32>,
    pub dones: Vec<bool>,
    /// Importance-sampling weights (1 for uniform sampling).
    pub weights: Vec<f32>,
    /// Main-weights version that chose each action (for policy lag).
    pub weights_versions: Vec<u64>,
    pub channels: u32,
    pub size: u32,
}

impl TrainBatch {
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Every column has one entry per transition and the images their full size.
    pub fn check(&self) -> Result<(), LearnerError> {
        let n = self.len();
        let image = self.channels as usize * self.size as usize * self.size as usize;
        let ok = self.keys.len() == n
            && self.rewards.len() == n
            && self.dones.len() == n
            && self.weights.len() == n
            && self.weights_versions.len() == n
            && self.observations.len() == n * image
            && self.next_observations.len() == n * image;
        if !ok {
            return Err(LearnerError::Batch(format!(
                "batch columns disagree: {n} actions, {} keys, {} rewards, {} observation bytes for {}x{}x{} images",
                self.keys.len(),
                self.rewards.len(),
                self.observations.len(),
                self.channels,
                self.size,
                self.size
            )));
        }
        Ok(())
    }
}

/// What the update loop samples from.
pub trait BatchSource: Send + Sync {
    /// A batch, or `None` when none could be had in a short wait (not enough data yet).
    fn sample(&self, batch_size: usize) -> Result<Option<TrainBatch>, LearnerError>;
    /// New priorities for sampled keys (prioritized replay only).
    fn update_priorities(&self, keys: &[u64], priorities: &[f32]) -> Result<(), LearnerError>;
    /// Whether the source samples by priority (and wants [`BatchSource::update_priorities`]).
    fn prioritized(&self) -> bool;
    /// Transitions held now.
    fn len(&self) -> u64;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Episode reports that arrived since the last call (actors send them with transitions).
    fn drain_episode_reports(&self) -> Vec<pedreg_proto::v1::EpisodeReport> {
        Vec::new()
    }
    /// Counts and rates of the replay, when the source is one.
    fn stats(&self) -> Option<pedreg_proto::v1::ReplayStats> {
        None
    }
    /// Writes a snapshot of the stored data into `dir` (for checkpoints); nothing by default.
    fn write_snapshot(&self, _dir: &std::path::Path) -> Result<(), LearnerError> {
        Ok(())
    }
}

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
    channels: u32,
    size: u32,
    rng: Mutex<ChaCha8Rng>,
}

impl MemorySource {
    pub fn new(transitions: Vec<MemoryTransition>, channels: u32, size: u32, seed: u64) -> Self {
        Self {
            transitions,
            channels,
            size,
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
    fn sample(&self, batch_size: usize) -> Result<Option<TrainBatch>, LearnerError> {
        if self.transitions.is_empty() {
            return Ok(None);
        }
        let picks: Vec<usize> = {
            let mut rng = self.rng.lock().expect("rng lock");
            (0..batch_size)
                .map(|_| rng.random_range(0..self.transitions.len()))
                .collect()
        };
        let image = self.channels as usize * self.size as usize * self.size as usize;
        let mut batch = TrainBatch {
            keys: Vec::with_capacity(batch_size),
            observations: Vec::with_capacity(batch_size * image),
            next_observations: Vec::with_capacity(batch_size * image),
            actions: Vec::with_capacity(batch_size),
            rewards: Vec::with_capacity(batch_size),
            dones: Vec::with_capacity(batch_size),
            weights: vec![1.0; batch_size],
            weights_versions: vec![0; batch_size],
            channels: self.channels,
            size: self.size,
        };
        for i in picks {
            let t = &self.transitions[i];
            batch.keys.push(i as u64);
            batch.observations.extend_from_slice(&t.observation);
            batch
                .next_observations
                .extend_from_slice(&t.next_observation);
            batch.actions.push(t.action);
            batch.rewards.push(t.reward);
            batch.dones.push(t.done);
        }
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

/// Samples on its own thread and keeps up to `depth` device batches ready, so the update
/// never waits on data it could have fetched while the previous update ran.
pub struct Prefetcher {
    receiver: Receiver<Result<DeviceBatch, LearnerError>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Prefetcher {
    /// Starts sampling once the source holds at least `min_len` transitions.
    pub fn start(
        source: Arc<dyn BatchSource>,
        batch_size: usize,
        depth: usize,
        min_len: u64,
        device: Device,
    ) -> Self {
        let (sender, receiver) = std::sync::mpsc::sync_channel(depth);
        let stop = Arc::new(AtomicBool::new(false));
        let thread_stop = stop.clone();
        let thread = std::thread::Builder::new()
            .name("learner-prefetch".into())
            .spawn(move || {
                prefetch_loop(&*source, batch_size, min_len, device, &sender, &thread_stop)
            })
            .expect("spawning the prefetch thread");
        Self {
            receiver,
            stop,
            thread: Some(thread),
        }
    }

    /// The next batch, waiting at most `timeout`.
    pub fn next(&self, timeout: Duration) -> Result<Option<DeviceBatch>, LearnerError> {
        match self.receiver.recv_timeout(timeout) {
            Ok(batch) => batch.map(Some),
            Err(RecvTimeoutError::Timeout) => Ok(None),
            Err(RecvTimeoutError::Disconnected) => {
                Err(LearnerError::Batch("the prefetch thread stopped".into()))
            }
        }
    }
}

impl Drop for Prefetcher {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Drain so a sender blocked on a full queue wakes up and sees the flag.
        while self.receiver.try_recv().is_ok() {}
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

fn prefetch_loop(
    source: &dyn BatchSource,
    batch_size: usize,
    min_len: u64,
    device: Device,
    sender: &SyncSender<Result<DeviceBatch, LearnerError>>,
    stop: &AtomicBool,
) {
    let idle = Duration::from_millis(20);
    while !stop.load(Ordering::Relaxed) {
        if source.len() < min_len {
            std::thread::sleep(idle);
            continue;
        }
        let item = match source.sample(batch_size) {
            Ok(None) => continue,
            Ok(Some(batch)) => DeviceBatch::from_host(&batch, device),
            Err(e) => Err(e),
        };
        let failed = item.is_err();
        let mut item = Some(item);
        // Bounded queue; poll so that a stop request is seen even when the queue stays full.
        let deadline = Instant::now();
        while let Some(pending) = item.take() {
            match sender.try_send(pending) {
                Ok(()) => {}
                Err(TrySendError::Full(back)) => {
                    if stop.load(Ordering::Relaxed) {
                        return;
                    }
                    item = Some(back);
                    let waited = deadline.elapsed();
                    std::thread::sleep(Duration::from_micros(if waited.as_millis() < 5 {
                        100
                    } else {
                        1000
                    }));
                }
                Err(TrySendError::Disconnected(_)) => return,
            }
        }
        if failed {
            std::thread::sleep(idle);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memory_source_samples_consistent_batches_and_the_prefetcher_delivers_them() {
        let source = Arc::new(MemorySource::random(10, 3, 36, 1));
        let batch = source.sample(8).unwrap().unwrap();
        batch.check().unwrap();
        assert_eq!(batch.len(), 8);
        let prefetch = Prefetcher::start(source, 4, 2, 1, Device::Cpu);
        for _ in 0..5 {
            let b = prefetch.next(Duration::from_secs(5)).unwrap().unwrap();
            assert_eq!(b.observations.size(), [4, 3, 36, 36]);
            assert_eq!(b.len, 4);
        }
    }

    #[test]
    fn the_prefetcher_waits_for_min_len_and_stops_when_dropped() {
        let source = Arc::new(MemorySource::random(3, 3, 36, 1));
        let prefetch = Prefetcher::start(source, 2, 2, 100, Device::Cpu);
        assert!(prefetch.next(Duration::from_millis(100)).unwrap().is_none());
        drop(prefetch);
    }
}
