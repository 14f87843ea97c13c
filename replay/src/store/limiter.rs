//! The samples-per-insert rate limiter (Reverb's): each insert adds `samples_per_insert` to a
//! balance and each sampled transition takes one off; inserts wait while the balance is above
//! its window and samples while it is below, so that learner and actors stay in step. Every wait
//! is finite.

use std::sync::MutexGuard;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use super::ReplayStore;
use super::ring::Inner;
use crate::{ReplayConfig, ReplayError};

/// How long a commit may wait on the rate limiter.
#[derive(Clone, Copy)]
pub(crate) enum Wait<'a> {
    /// Up to the configured `insert_timeout`, then [`ReplayError::Timeout`].
    Timeout,
    /// Until allowed or until the flag is set (then a timeout error).
    UntilStopped(&'a AtomicBool),
}

/// The limiter's settings (from the config) and its balance.
#[derive(Debug)]
pub(super) struct Limiter {
    samples_per_insert: Option<f64>,
    tolerance: f64,
    min_size_to_sample: usize,
    /// `samples_per_insert` per insert minus one per sampled transition.
    diff: f64,
}

impl Limiter {
    pub(super) fn new(config: &ReplayConfig) -> Self {
        Self {
            samples_per_insert: config.samples_per_insert,
            tolerance: config.spi_tolerance,
            min_size_to_sample: config.min_size_to_sample,
            diff: 0.0,
        }
    }

    /// A snapshot's balance under `config`: kept exactly under the settings it was saved with;
    /// otherwise re-centred into the new window, so that it can never come back blocked both
    /// ways.
    pub(super) fn restored(config: &ReplayConfig, saved: &ReplayConfig, diff: f64) -> Self {
        let mut limiter = Self::new(config);
        limiter.diff = diff;
        if saved.samples_per_insert != config.samples_per_insert
            || saved.spi_tolerance != config.spi_tolerance
            || saved.min_size_to_sample != config.min_size_to_sample
        {
            limiter.diff = match config.samples_per_insert {
                None => 0.0,
                Some(_) if saved.samples_per_insert.is_none() => limiter.center(),
                Some(_) => diff.clamp(
                    limiter.center() - limiter.tolerance,
                    limiter.center() + limiter.tolerance,
                ),
            };
        }
        limiter
    }

    pub(super) fn diff(&self) -> f64 {
        self.diff
    }

    fn center(&self) -> f64 {
        self.samples_per_insert
            .map_or(0.0, |spi| spi * self.min_size_to_sample as f64)
    }

    fn insert_allowed(&self, stored: usize) -> bool {
        match self.samples_per_insert {
            None => true,
            Some(_) => {
                stored < self.min_size_to_sample || self.diff <= self.center() + self.tolerance
            }
        }
    }

    fn sample_allowed(&self, stored: usize) -> bool {
        if stored < self.min_size_to_sample.max(1) {
            return false;
        }
        match self.samples_per_insert {
            None => true,
            Some(_) => self.diff >= self.center() - self.tolerance,
        }
    }

    /// Why the limiter holds back, for a timeout's message.
    fn detail(&self, stored: usize) -> String {
        match self.samples_per_insert {
            None => format!(
                "{stored} stored, {} needed before sampling",
                self.min_size_to_sample
            ),
            Some(spi) => format!(
                "{stored} stored (min {} to sample), samples_per_insert {spi}, diff {:.1} allowed {:.1} ..= {:.1}",
                self.min_size_to_sample,
                self.diff,
                self.center() - self.tolerance,
                self.center() + self.tolerance
            ),
        }
    }

    pub(super) fn inserted(&mut self) {
        if let Some(spi) = self.samples_per_insert {
            self.diff += spi;
        }
    }

    pub(super) fn sampled(&mut self, transitions: usize) {
        if self.samples_per_insert.is_some() {
            self.diff -= transitions as f64;
        }
    }
}

impl Inner {
    fn insert_allowed(&self) -> bool {
        self.limiter.insert_allowed(self.slots.len())
    }

    fn sample_allowed(&self) -> bool {
        self.limiter.sample_allowed(self.slots.len())
    }

    fn limiter_detail(&self) -> String {
        self.limiter.detail(self.slots.len())
    }
}

impl ReplayStore {
    /// Waits, as `wait` says, until the limiter lets an insert through; the time blocked is
    /// counted.
    pub(super) fn wait_to_insert<'s>(
        &'s self,
        mut g: MutexGuard<'s, Inner>,
        wait: Wait<'_>,
    ) -> Result<MutexGuard<'s, Inner>, ReplayError> {
        if g.insert_allowed() {
            return Ok(g);
        }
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
        Ok(g)
    }

    /// Waits up to `wait` (`sample_timeout` when `None`) until the store holds enough and the
    /// limiter lets a sample through; the time blocked is counted.
    pub(super) fn wait_to_sample<'s>(
        &'s self,
        mut g: MutexGuard<'s, Inner>,
        wait: Option<Duration>,
    ) -> Result<MutexGuard<'s, Inner>, ReplayError> {
        if g.sample_allowed() {
            return Ok(g);
        }
        let timeout = wait.unwrap_or(g.config.sample_timeout);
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
        Ok(g)
    }
}
