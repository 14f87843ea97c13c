//! The update loop: batches from the prefetcher, double-DQN updates, priority updates,
//! weights publication, metrics and checkpoints. Runs on its own thread (libtorch blocks).

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use pedreg_proto::v1::WeightsKind;

use crate::board::{Board, LiveMetrics};
use crate::checkpoint::{CheckpointState, write_checkpoint};
use crate::curve::{EpisodePoint, EvalPoint, draw_training_curve, read_history};
use crate::evaluation::{Evaluator, Played};
use crate::metrics::{JsonLines, episode_record, update_record};
use crate::watch::{Figures, Watch};
use crate::{
    BatchSource, DoubleDqn, LearnerError, Policy, PrefetchConfig, Prefetcher, UpdateStats,
};

/// How the loop publishes, logs and checkpoints.
#[derive(Debug, Clone)]
pub struct LoopOptions {
    pub batch_size: usize,
    pub prefetch: usize,
    pub min_replay: u64,
    pub publish_every: u64,
    pub log_every: u64,
    pub max_updates: u64,
    pub priority_eps: f64,
    /// Where checkpoints go; `None` writes none.
    pub checkpoint_dir: Option<PathBuf>,
    pub checkpoint_every: Option<Duration>,
    pub checkpoints_kept: usize,
    /// Snapshot the source's data into each checkpoint (the embedded replay).
    pub snapshot_source: bool,
    pub metrics_jsonl: Option<PathBuf>,
    pub curve_png: Option<PathBuf>,
    pub curve_every: Duration,
}

impl Default for LoopOptions {
    /// A loop that writes no files (no checkpoints, metrics or curve) and runs until stopped,
    /// with the batch, prefetch depth and priority ε of [`crate::TrainConfig`]'s defaults.
    fn default() -> Self {
        let train = crate::TrainConfig::default();
        Self {
            batch_size: train.batch_size,
            prefetch: train.prefetch,
            min_replay: train.batch_size as u64,
            publish_every: 100,
            log_every: 100,
            max_updates: 0,
            priority_eps: train.priority_eps,
            checkpoint_dir: None,
            checkpoint_every: None,
            checkpoints_kept: 1,
            snapshot_source: false,
            metrics_jsonl: None,
            curve_png: None,
            curve_every: Duration::from_secs(60),
        }
    }
}

/// What a finished loop hands back.
pub struct LoopOutcome {
    pub dqn: DoubleDqn,
    /// Loss of every update, in order (for tests and the bench).
    pub losses: Vec<f64>,
    pub checkpoint: Option<PathBuf>,
    /// Seconds waiting for batches and seconds in the update loop, from the first batch on.
    pub wait_seconds: f64,
    pub loop_seconds: f64,
}

/// Where a run's counters stand: the version of the main weights last published, the
/// episodes reported so far and one past the highest episode number reported (where the
/// actors of a resumed run go on). Zero (the default) for a fresh start; a checkpoint's on
/// resume.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Progress {
    pub main_version: u64,
    pub episodes: u64,
    pub next_episode: u64,
}

/// Owns the networks while it runs.
pub struct Trainer {
    dqn: DoubleDqn,
    source: Arc<dyn BatchSource>,
    board: Arc<Board>,
    options: LoopOptions,
    progress: Progress,
    /// Every reported episode (its ratio, length and accumulated outflow) and every evaluation,
    /// for the curve and the recent mean.
    episodes: Vec<EpisodePoint>,
    evaluations: Vec<EvalPoint>,
    /// Minutes trained before this start (the last evaluation's, on a resume).
    minutes_before: f64,
    /// What a person watching sees (none in tests and benchmarks).
    watch: Option<Watch>,
    /// Evaluation during training (off in tests and benchmarks).
    evaluator: Option<Evaluator>,
    /// Set (before the stop) when the run ends on its time budget: the final weights are then
    /// evaluated too.
    time_spent: Arc<AtomicBool>,
    started: Instant,
}

/// The progress log's window: since when, from which update count, and the time spent waiting
/// for batches in it.
struct LogWindow {
    opened: Instant,
    updates: u64,
    waited: Duration,
}

impl LogWindow {
    fn open(updates: u64) -> Self {
        Self {
            opened: Instant::now(),
            updates,
            waited: Duration::ZERO,
        }
    }
}

impl Trainer {
    /// Publishes `dqn`'s weights at once (as `progress.main_version`), so they are served
    /// before the first update.
    pub fn new(
        dqn: DoubleDqn,
        source: Arc<dyn BatchSource>,
        board: Arc<Board>,
        options: LoopOptions,
        progress: Progress,
    ) -> Self {
        let trainer = Self {
            dqn,
            source,
            board,
            options,
            progress,
            episodes: Vec::new(),
            evaluations: Vec::new(),
            minutes_before: 0.0,
            watch: None,
            evaluator: None,
            time_spent: Arc::default(),
            started: Instant::now(),
        };
        trainer.publish_main();
        trainer.publish_target();
        trainer
    }

    /// Shows progress on `watch` as the loop runs.
    pub fn with_watch(mut self, watch: Watch) -> Self {
        self.watch = Some(watch);
        self
    }

    /// Evaluates the main weights against the HRI maps as the loop runs, and the final ones
    /// when `time_spent` is set before the loop is stopped.
    pub fn with_evaluator(
        mut self,
        evaluator: Option<Evaluator>,
        time_spent: Arc<AtomicBool>,
    ) -> Self {
        self.evaluator = evaluator;
        self.time_spent = time_spent;
        self
    }

    /// Starts a due evaluation of the current policy (θ or its average) and reports one that
    /// finished.
    fn evaluate(&mut self, lines: &mut Option<JsonLines>) -> Result<(), LearnerError> {
        let Some(evaluator) = self.evaluator.as_mut() else {
            return Ok(());
        };
        let (board, dqn) = (&self.board, &self.dqn);
        // θ's average once there is one (`train.average_from`), else θ as the board published it.
        let Some(played) = evaluator.poll(dqn.updates(), || match dqn.policy() {
            (Policy::Average, average) => Some((Policy::Average, average.to_safetensors())),
            (Policy::Theta, _) => board
                .current(WeightsKind::WeightsMain)
                .map(|p| (Policy::Theta, p.blob.clone())),
        }) else {
            return Ok(());
        };
        self.report_evaluation(played, lines)
    }

    /// The run's time budget is spent: evaluates the final weights (after the evaluation in
    /// progress), waiting for it, and reports what finished.
    fn evaluate_final(&mut self, lines: &mut Option<JsonLines>) -> Result<(), LearnerError> {
        if self.evaluator.is_none() {
            return Ok(());
        }
        let updates = self.dqn.updates();
        tracing::info!(
            updates,
            "training time spent: evaluating the final weights before the last checkpoint"
        );
        // The one in progress is reported when it ends, not together with the final one.
        let running = self.evaluator.as_mut().and_then(Evaluator::wait);
        if let Some(played) = running {
            self.report_evaluation(played, lines)?;
        }
        let (policy, net) = self.dqn.policy();
        let blob = net.to_safetensors();
        let finished = self
            .evaluator
            .as_mut()
            .map_or_else(Vec::new, |e| e.finish(updates, policy, &blob));
        for played in finished {
            self.report_evaluation(played, lines)?;
        }
        Ok(())
    }

    /// Reports a finished evaluation: to `metrics.jsonl`, the live view and Prometheus.
    fn report_evaluation(
        &mut self,
        played: Played,
        lines: &mut Option<JsonLines>,
    ) -> Result<(), LearnerError> {
        let (updates, policy, results) = (played.updates, played.policy, played.results);
        // The policy's age is when its weights were taken, not when their evaluation finished.
        let trained = played.taken.saturating_duration_since(self.started);
        let minutes = self.minutes_before + trained.as_secs_f64() / 60.0;
        if let Some(lines) = lines {
            for r in &results {
                lines.write(&crate::evaluation::record(r, updates, policy, minutes))?;
            }
        }
        self.evaluations.extend(
            results
                .iter()
                .filter_map(|r| Some((minutes, r.case, r.percent_of_oracle()?))),
        );
        let text = crate::evaluation::summary(&results, updates);
        tracing::info!(?policy, "evaluation: {text}");
        if let Some(watch) = self.watch.as_mut() {
            watch.evaluation(text);
        }
        self.board.update_metrics(|m| {
            m.evaluation = results
                .iter()
                .filter_map(|r| Some((r.case, r.start.clone(), r.percent_of_oracle()?)))
                .collect();
        });
        Ok(())
    }

    /// Redraws the training curve (with the watch's baselines: without a watch there is none).
    fn draw_curve(&self, png: &std::path::Path) {
        let Some(watch) = &self.watch else { return };
        if let Err(e) =
            draw_training_curve(png, &self.episodes, &self.evaluations, watch.baselines())
        {
            tracing::warn!(error = %e, "training curve not drawn");
        }
    }

    /// Feeds the watch the loop's figures (about once a second: the replay's counts take a lock).
    fn show(&mut self, next_checkpoint: Option<Duration>) {
        let Some(watch) = self.watch.as_mut() else {
            return;
        };
        let replay = self.source.stats();
        let metrics = self.board.metrics();
        watch.tick(&Figures {
            updates: self.dqn.updates(),
            updates_per_second: metrics.updates_per_second,
            replay_size: replay.as_ref().map_or(self.source.len(), |r| r.size),
            replay_capacity: replay.as_ref().map_or(0, |r| r.capacity),
            episodes: self.progress.episodes,
            next_checkpoint,
        });
    }

    fn publish_main(&self) {
        self.board.publish(
            WeightsKind::WeightsMain,
            self.progress.main_version,
            self.dqn.updates(),
            self.dqn.main().to_safetensors(),
        );
        self.board
            .update_metrics(|m| m.main_version = self.progress.main_version);
    }

    fn publish_target(&self) {
        let version = self.dqn.target_version();
        self.board.publish(
            WeightsKind::WeightsTarget,
            version,
            self.dqn.updates(),
            self.dqn.target().to_safetensors(),
        );
        self.board.update_metrics(|m| m.target_version = version);
    }

    fn checkpoint(&self) -> Result<Option<PathBuf>, LearnerError> {
        let Some(dir) = &self.options.checkpoint_dir else {
            return Ok(None);
        };
        let state = CheckpointState {
            counters: self.dqn.counters(),
            main_version: self.progress.main_version,
            episodes: self.progress.episodes,
            next_episode: self.progress.next_episode,
            network: *self.dqn.main().config(),
        };
        let source = self.options.snapshot_source.then_some(&*self.source);
        let started = Instant::now();
        let path = write_checkpoint(
            dir,
            &self.dqn,
            &state,
            source,
            self.options.checkpoints_kept,
        )?;
        tracing::info!(path = %path.display(), updates = state.counters.updates, seconds = format!("{:.2}", started.elapsed().as_secs_f64()), "checkpoint written");
        Ok(Some(path))
    }

    fn take_episodes(&mut self, lines: &mut Option<JsonLines>) -> Result<(), LearnerError> {
        let reports = self.source.drain_episode_reports();
        if reports.is_empty() {
            return Ok(());
        }
        for report in &reports {
            // Saturating: the number is an actor's input, and u64::MAX must not overflow.
            let next = report.episode.saturating_add(1);
            self.progress.next_episode = self.progress.next_episode.max(next);
            tracing::debug!(
                actor = report.actor_id,
                env = report.env_id,
                ratio = %format!("{}:{}", report.ratio_a, report.ratio_b),
                accumulated_outflow = format!("{:.1}", report.accumulated_outflow),
                raw_exits = report.raw_exits,
                weights_version = report.weights_version,
                epsilon = format!("{:.2e}", report.epsilon),
                piloted = report.piloted,
                switch_at = report.switch_at,
                "episode reported"
            );
            if let Some(lines) = lines {
                lines.write(&episode_record(report))?;
            }
            if report.piloted {
                // A demonstration, tagged in metrics.jsonl: the live view and the curve show the
                // network's own episodes.
                continue;
            }
            if let Some(watch) = self.watch.as_mut() {
                watch.episode(report);
            }
            if report.switch().is_some() {
                // Two ratios, so no one baseline: the curve's gain panel leaves it out.
                continue;
            }
            self.episodes.push(EpisodePoint {
                ratio: (report.ratio_a, report.ratio_b),
                steps: report.steps,
                outflow: report.accumulated_outflow,
            });
        }
        self.progress.episodes += reports.len() as u64;
        let recent = &self.episodes[self.episodes.len().saturating_sub(20)..];
        let mean = recent.iter().map(|e| e.outflow).sum::<f64>() / recent.len().max(1) as f64;
        let episodes = self.progress.episodes;
        self.board.update_metrics(|m| {
            m.episodes = episodes;
            m.recent_accumulated_outflow = mean;
        });
        Ok(())
    }

    /// Runs until `stop` is set or `max_updates` is reached, then writes a final checkpoint.
    pub fn run(mut self, stop: &AtomicBool) -> Result<LoopOutcome, LearnerError> {
        let o = self.options.clone();
        let prefetch = Prefetcher::start(
            self.source.clone(),
            PrefetchConfig {
                batch_size: o.batch_size,
                depth: o.prefetch,
                min_len: o.min_replay,
                device: self.dqn.device(),
            },
        );
        let mut lines = o
            .metrics_jsonl
            .as_deref()
            .map(JsonLines::open)
            .transpose()?;
        if let Some(path) = &o.metrics_jsonl {
            (self.episodes, self.evaluations) = read_history(path)?;
            self.minutes_before = self.evaluations.iter().map(|e| e.0).fold(0.0, f64::max);
        }
        let mut losses = Vec::new();
        let (mut wait, mut first_batch) = (Duration::ZERO, None::<Instant>);
        let mut window = LogWindow::open(self.dqn.updates());
        let mut last_checkpoint = Instant::now();
        let mut last_curve = Instant::now();
        let mut last_episodes = Instant::now();
        let mut last_shown = Instant::now();
        let poll = Duration::from_millis(50);
        while !stop.load(Ordering::Acquire)
            && (o.max_updates == 0 || self.dqn.updates() < o.max_updates)
        {
            let asked = Instant::now();
            let batch = prefetch.next(poll)?;
            let waited = asked.elapsed();
            if first_batch.is_some() {
                wait += waited;
                window.waited += waited;
            }
            if last_episodes.elapsed() >= Duration::from_millis(500) {
                self.take_episodes(&mut lines)?;
                last_episodes = Instant::now();
            }
            if last_shown.elapsed() >= Duration::from_secs(1) {
                let next = o
                    .checkpoint_every
                    .filter(|_| o.checkpoint_dir.is_some())
                    .map(|every| every.saturating_sub(last_checkpoint.elapsed()));
                self.show(next);
                self.evaluate(&mut lines)?;
                last_shown = Instant::now();
            }
            if let (Some(every), Some(_)) = (o.checkpoint_every, &o.checkpoint_dir)
                && last_checkpoint.elapsed() >= every
            {
                self.checkpoint()?;
                last_checkpoint = Instant::now();
            }
            if let Some(png) = &o.curve_png
                && last_curve.elapsed() >= o.curve_every
                && !self.episodes.is_empty()
            {
                self.draw_curve(png);
                last_curve = Instant::now();
            }
            let Some(batch) = batch else { continue };
            if first_batch.is_none() {
                first_batch = Some(Instant::now());
                window = LogWindow::open(self.dqn.updates());
                tracing::info!(replay = self.source.len(), "first batch: training starts");
            }
            let stats = self.dqn.update(&batch)?;
            if self.source.prioritized() {
                let priorities: Vec<f32> = stats
                    .td_abs
                    .iter()
                    .map(|&d| d + o.priority_eps as f32)
                    .collect();
                self.source.update_priorities(&batch.keys, &priorities)?;
            }
            losses.push(stats.loss);
            self.after_update(&stats, &batch.weights_versions, &o, &mut window, &mut lines)?;
        }
        // The updates' time only: the final publication and checkpoint below are not updates.
        let loop_seconds = first_batch.map_or(0.0, |t| t.elapsed().as_secs_f64());
        drop(prefetch);
        if self.time_spent.load(Ordering::Relaxed) {
            self.evaluate_final(&mut lines)?;
        } else if let Some(evaluator) = self.evaluator.as_mut() {
            evaluator.stop();
        }
        self.take_episodes(&mut lines)?;
        if let Some(png) = &o.curve_png
            && !self.episodes.is_empty()
        {
            self.draw_curve(png);
        }
        // The final weights reach subscribers before the loop ends.
        self.progress.main_version = self.progress.main_version.max(self.dqn.updates());
        self.publish_main();
        self.publish_target();
        let checkpoint = self.checkpoint()?;
        Ok(LoopOutcome {
            dqn: self.dqn,
            losses,
            checkpoint,
            wait_seconds: wait.as_secs_f64(),
            loop_seconds,
        })
    }

    fn after_update(
        &mut self,
        stats: &UpdateStats,
        acted: &[u64],
        o: &LoopOptions,
        window: &mut LogWindow,
        lines: &mut Option<JsonLines>,
    ) -> Result<(), LearnerError> {
        if stats.updates.is_multiple_of(o.publish_every) {
            self.progress.main_version = stats.updates;
            self.publish_main();
        }
        if stats.target_synced {
            self.publish_target();
        }
        let lag = if acted.is_empty() {
            0.0
        } else {
            acted
                .iter()
                .map(|&v| self.progress.main_version.saturating_sub(v) as f64)
                .sum::<f64>()
                / acted.len() as f64
        };
        // Every update's figures; the logged ones add the window's rates.
        let per_update = |m: &mut LiveMetrics| {
            m.updates = stats.updates;
            m.last_loss = stats.loss;
            m.mean_q = stats.mean_q;
            m.learning_rate = stats.learning_rate;
            m.demonstration_share = stats.demonstration_share;
            m.policy_lag_mean = lag;
        };
        if stats.updates.is_multiple_of(o.log_every) {
            let elapsed = window.opened.elapsed();
            let done = stats.updates - window.updates;
            let rate = done as f64 / elapsed.as_secs_f64().max(1e-9);
            let wait_fraction = window.waited.as_secs_f64() / elapsed.as_secs_f64().max(1e-9);
            let total_wait = window.waited.as_secs_f64();
            *window = LogWindow::open(stats.updates);
            self.board.update_metrics(|m| {
                per_update(m);
                m.updates_per_second = rate;
                m.data_wait_fraction = wait_fraction;
                m.data_wait_seconds += total_wait;
            });
            let metrics = self.board.metrics();
            let replay = self.source.stats();
            tracing::debug!(
                updates = stats.updates,
                loss = format!("{:.4}", stats.loss),
                mean_q = format!("{:.3}", stats.mean_q),
                updates_per_second = format!("{rate:.1}"),
                data_wait_fraction = format!("{wait_fraction:.2}"),
                policy_lag = format!("{lag:.1}"),
                main_version = metrics.main_version,
                replay_size = replay.as_ref().map_or(0, |r| r.size),
                "learner progress"
            );
            if let Some(lines) = lines {
                lines.write(&update_record(&metrics, replay.as_ref()))?;
            }
        } else {
            self.board.update_metrics(per_update);
        }
        Ok(())
    }
}
