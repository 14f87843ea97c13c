//! A prefetch thread that samples and moves batches to the device while the update runs.

use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, atomic::AtomicBool, atomic::Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tch::Device;

use crate::dqn::DeviceBatch;
use crate::{BatchSource, LearnerError};

/// What a [`Prefetcher`] samples and where it puts the batches.
#[derive(Debug, Clone, Copy)]
pub struct PrefetchConfig {
    /// Transitions per batch.
    pub batch_size: usize,
    /// Device batches kept ready.
    pub depth: usize,
    /// Sampling starts once the source holds this many transitions.
    pub min_len: u64,
    /// Where the batches' tensors live.
    pub device: Device,
}

/// Samples on its own thread and keeps up to `depth` device batches ready, so the update
/// never waits on data it could have fetched while the previous update ran.
pub struct Prefetcher {
    receiver: Receiver<Result<DeviceBatch, LearnerError>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Prefetcher {
    /// Starts sampling once the source holds at least `config.min_len` transitions.
    pub fn start(source: Arc<dyn BatchSource>, config: PrefetchConfig) -> Self {
        let (sender, receiver) = std::sync::mpsc::sync_channel(config.depth);
        let stop = Arc::new(AtomicBool::new(false));
        let thread_stop = stop.clone();
        let thread = std::thread::Builder::new()
            .name("learner-prefetch".into())
            .spawn(move || prefetch_loop(&*source, config, &sender, &thread_stop))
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
    PrefetchConfig {
        batch_size,
        min_len,
        device,
        ..
    }: PrefetchConfig,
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
    use crate::MemorySource;

    fn config(batch_size: usize, min_len: u64) -> PrefetchConfig {
        PrefetchConfig {
            batch_size,
            depth: 2,
            min_len,
            device: Device::Cpu,
        }
    }

    #[test]
    fn the_prefetcher_delivers_device_batches() {
        let source = Arc::new(MemorySource::random(10, 3, 36, 1));
        let prefetch = Prefetcher::start(source, config(4, 1));
        for _ in 0..5 {
            let b = prefetch.next(Duration::from_secs(5)).unwrap().unwrap();
            assert_eq!(b.observations.size(), [4, 3, 36, 36]);
            assert_eq!(b.len, 4);
        }
    }

    #[test]
    fn the_prefetcher_waits_for_min_len_and_stops_when_dropped() {
        let source = Arc::new(MemorySource::random(3, 3, 36, 1));
        let prefetch = Prefetcher::start(source, config(2, 100));
        assert!(prefetch.next(Duration::from_millis(100)).unwrap().is_none());
        drop(prefetch);
    }
}
