//! What a person watching `learner serve` sees. On a terminal: a few lines redrawn in place
//! (updates, replay, episodes, each ratio's recent gain over its own no-robot baseline, ε per
//! actor, the latest evaluation, the next checkpoint). Elsewhere (CI, a log file, Kubernetes): one
//! compact summary line per interval, and none when nothing happened since the last one.
//!
//! The no-robot baselines are simulated here, once per (ratio, episode length) seen, a few seeds
//! each on a background thread, and cached in the run directory: an episode's gain over the mean of
//! its ratio is what shows whether the robot helps, where raw outflows mixed across ratios (their
//! levels differ by more than the robot's effect) hide it.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use pedreg_proto::v1::EpisodeReport;
use pedreg_sim::{Action, Calibration, Env, Ratio, Scenario, SimConfig};

/// Episodes per ratio that the recent gain averages.
const RECENT: usize = 10;
/// Seeds of a no-robot baseline (distinct from every actor's: those derive from the run seed).
const BASELINE_SEEDS: [u64; 3] = [9_000_001, 9_000_002, 9_000_003];
/// The live view's redraw period.
const REDRAW: Duration = Duration::from_secs(1);

/// A ratio and an episode length, the key of a baseline.
type Key = (u32, u32, u32);

/// The no-robot accumulated outflow per (ratio, episode length), filled in the background.
#[derive(Debug, Clone)]
pub struct Baselines {
    known: Arc<Mutex<HashMap<Key, f64>>>,
    asked: Arc<Mutex<Vec<Key>>>,
    calibration: Calibration,
    cache: Option<PathBuf>,
}

impl Baselines {
    /// Baselines of `calibration`, read from and written to `cache` (a JSON file) when given.
    pub fn new(calibration: Calibration, cache: Option<PathBuf>) -> Self {
        let known = cache
            .as_deref()
            .and_then(|p| std::fs::read_to_string(p).ok())
            .and_then(|text| serde_json::from_str::<Vec<(Key, f64)>>(&text).ok())
            .map(|v| v.into_iter().collect())
            .unwrap_or_default();
        Self {
            known: Arc::new(Mutex::new(known)),
            asked: Arc::new(Mutex::new(Vec::new())),
            calibration,
            cache,
        }
    }

    /// Baselines already known, none to simulate (tests).
    #[cfg(test)]
    pub(crate) fn known(pairs: &[(Key, f64)]) -> Self {
        let b = Self::new(Calibration::ClosedV2, None);
        b.known
            .lock()
            .expect("baselines")
            .extend(pairs.iter().copied());
        b
    }

    /// The baseline of `key`, or `None` while it is being simulated (the first call starts that).
    pub fn get(&self, key: Key) -> Option<f64> {
        if let Some(v) = self.known.lock().expect("baselines").get(&key) {
            return Some(*v);
        }
        let mut asked = self.asked.lock().expect("baselines");
        if !asked.contains(&key) {
            asked.push(key);
            let this = self.clone();
            std::thread::Builder::new()
                .name("baselines".into())
                .spawn(move || this.simulate(key))
                .expect("spawning the baseline thread");
        }
        None
    }

    fn simulate(&self, (a, b, seconds): Key) {
        let run = || -> Result<f64, pedreg_sim::SimError> {
            let config = SimConfig {
                params: self.calibration.params(),
                // The frames are not looked at: the smallest resolution renders fastest.
                resolution: 8,
            };
            let mut env = Env::new(config)?;
            let scenario = Scenario::with_ratio(Ratio::new(a, b)?).seconds(seconds);
            let mut sum = 0.0;
            for seed in BASELINE_SEEDS {
                let r = pedreg_sim::run_episode(&mut env, seed, &scenario, |_, _| Action::Up)?;
                sum += r.accumulated_outflow;
            }
            Ok(sum / BASELINE_SEEDS.len() as f64)
        };
        match run() {
            Ok(mean) => {
                let mut known = self.known.lock().expect("baselines");
                known.insert((a, b, seconds), mean);
                tracing::debug!(ratio = %format!("{a}:{b}"), seconds, baseline = format!("{mean:.1}"), "no-robot baseline simulated");
                if let Some(path) = &self.cache {
                    let list: Vec<(Key, f64)> = known.iter().map(|(k, v)| (*k, *v)).collect();
                    if let Err(e) =
                        std::fs::write(path, serde_json::to_string(&list).expect("json"))
                    {
                        tracing::warn!(path = %path.display(), error = %e, "baselines not cached");
                    }
                }
            }
            Err(e) => {
                tracing::warn!(ratio = %format!("{a}:{b}"), error = %e, "no-robot baseline not simulated; that ratio shows raw outflow")
            }
        }
    }
}

/// The loop's own figures at one moment.
#[derive(Debug, Clone, Default)]
pub struct Figures {
    pub updates: u64,
    pub updates_per_second: f64,
    pub replay_size: u64,
    pub replay_capacity: u64,
    pub episodes: u64,
    /// Until the next checkpoint, when checkpoints are on.
    pub next_checkpoint: Option<Duration>,
}

#[derive(Debug, Default)]
struct RatioTrack {
    recent: VecDeque<f64>,
    seconds: u32,
    episodes: u64,
}

/// The view: feed it episodes and evaluations, and call [`Watch::tick`] from the loop.
pub struct Watch {
    live: Option<Vec<ProgressBar>>,
    every: Duration,
    last_line: Option<Instant>,
    last_redraw: Option<Instant>,
    shown: (u64, u64),
    started: Instant,
    ratios: BTreeMap<(u32, u32), RatioTrack>,
    epsilon: BTreeMap<u32, f32>,
    evaluation: Option<String>,
    baselines: Baselines,
}

impl Watch {
    /// A live view on `terminal`'s lines when given, else summary lines every `every`.
    pub fn new(terminal: Option<&MultiProgress>, every: Duration, baselines: Baselines) -> Self {
        let live = terminal.map(|m| {
            let style = ProgressStyle::with_template("{msg}").expect("template");
            (0..5)
                .map(|_| m.add(ProgressBar::new_spinner().with_style(style.clone())))
                .collect()
        });
        Self {
            live,
            every,
            last_line: None,
            last_redraw: None,
            shown: (u64::MAX, u64::MAX),
            started: Instant::now(),
            ratios: BTreeMap::new(),
            epsilon: BTreeMap::new(),
            evaluation: None,
            baselines,
        }
    }

    /// The baselines it compares episodes with (the training curve uses the same).
    pub fn baselines(&self) -> &Baselines {
        &self.baselines
    }

    /// An episode report from an actor. An episode whose ratio switched (`actor --switch-share`)
    /// has no one baseline to gain over: only its actor's ε is kept.
    pub fn episode(&mut self, e: &EpisodeReport) {
        self.epsilon.insert(e.actor_id, e.epsilon);
        if e.switch().is_some() {
            return;
        }
        let track = self.ratios.entry((e.ratio_a, e.ratio_b)).or_default();
        track.recent.push_back(e.accumulated_outflow);
        if track.recent.len() > RECENT {
            track.recent.pop_front();
        }
        track.seconds = e.steps;
        track.episodes += 1;
    }

    /// The latest in-training evaluation, in a few words.
    pub fn evaluation(&mut self, summary: String) {
        self.evaluation = Some(summary);
    }

    /// Redraws the live view (at most once a second), or logs a summary line when one is due and
    /// something happened since the last.
    pub fn tick(&mut self, f: &Figures) {
        let now = Instant::now();
        if let Some(bars) = &self.live {
            if self.last_redraw.is_some_and(|t| now - t < REDRAW) {
                return;
            }
            self.last_redraw = Some(now);
            let lines = self.lines(f);
            for (bar, line) in bars
                .iter()
                .zip(lines.iter().chain(std::iter::repeat(&String::new())))
            {
                bar.set_message(line.clone());
            }
            return;
        }
        let due = self.last_line.is_none_or(|t| now - t >= self.every);
        if !due || self.shown == (f.updates, f.episodes) {
            return;
        }
        self.last_line = Some(now);
        self.shown = (f.updates, f.episodes);
        tracing::info!("{}", self.lines(f).join(" | "));
    }

    /// Each ratio's recent gain over its baseline ("5:1 +3.2% (40)"), or its raw recent outflow
    /// while the baseline is being simulated.
    fn ratio_gains(&self) -> Vec<String> {
        self.ratios
            .iter()
            .map(|(&(a, b), t)| {
                let mean = t.recent.iter().sum::<f64>() / t.recent.len().max(1) as f64;
                match self.baselines.get((a, b, t.seconds)) {
                    Some(base) if base > 0.0 => {
                        format!(
                            "{a}:{b} {:+.1}% ({})",
                            100.0 * (mean / base - 1.0),
                            t.episodes
                        )
                    }
                    _ => format!(
                        "{a}:{b} accumulated outflow {mean:.0}, no baseline yet ({})",
                        t.episodes
                    ),
                }
            })
            .collect()
    }

    fn lines(&self, f: &Figures) -> Vec<String> {
        let minutes = self.started.elapsed().as_secs_f64() / 60.0;
        let mut lines = vec![format!(
            "{} updates ({:.1}/s) in {minutes:.1} min; replay {} of {}; {} episodes",
            f.updates, f.updates_per_second, f.replay_size, f.replay_capacity, f.episodes
        )];
        let gains = self.ratio_gains();
        lines.push(if gains.is_empty() {
            "gain over no robot, last 10 episodes per ratio: no episode yet".into()
        } else {
            format!(
                "gain over no robot, last 10 per ratio: {}",
                gains.join(", ")
            )
        });
        let eps: Vec<String> = self
            .epsilon
            .iter()
            .map(|(actor, e)| format!("{actor}: {}", round_epsilon(*e)))
            .collect();
        if !eps.is_empty() {
            lines.push(format!("ε per actor: {}", eps.join(", ")));
        }
        if let Some(e) = &self.evaluation {
            lines.push(format!("evaluation: {e}"));
        }
        if let Some(next) = f.next_checkpoint {
            lines.push(format!("next checkpoint in {} s", next.as_secs()));
        }
        lines
    }
}

/// ε to two significant figures: 0.4, 0.0007.
fn round_epsilon(e: f32) -> String {
    if e <= 0.0 {
        return "0".into();
    }
    let digits = (1 - e.log10().floor() as i32).max(0) as usize;
    format!("{e:.digits$}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(actor: u32, ratio: (u32, u32), outflow: f64, epsilon: f32) -> EpisodeReport {
        EpisodeReport {
            actor_id: actor,
            ratio_a: ratio.0,
            ratio_b: ratio.1,
            accumulated_outflow: outflow,
            steps: 400,
            epsilon,
            ..Default::default()
        }
    }

    fn known(pairs: &[(Key, f64)]) -> Baselines {
        Baselines::known(pairs)
    }

    #[test]
    fn the_view_shows_each_ratio_against_its_own_baseline() {
        let mut w = Watch::new(
            None,
            Duration::from_secs(30),
            known(&[((2, 1, 400), 5000.0)]),
        );
        w.episode(&report(0, (2, 1), 5500.0, 0.4));
        w.episode(&report(1, (2, 1), 5300.0, 0.000_655_36));
        // Switched to 1:11 at 200 s: not a 2:1 episode, so not in 2:1's gain.
        w.episode(&EpisodeReport {
            switch_at: 200,
            switch_a: 1,
            switch_b: 11,
            ..report(1, (2, 1), 9000.0, 0.000_655_36)
        });
        let lines = w.lines(&Figures {
            updates: 1200,
            updates_per_second: 31.25,
            replay_size: 5000,
            replay_capacity: 100_000,
            episodes: 2,
            next_checkpoint: Some(Duration::from_secs(42)),
        });
        assert_eq!(
            lines[0].split(" in ").next().unwrap(),
            "1200 updates (31.2/s)"
        );
        assert!(
            lines[0].ends_with("replay 5000 of 100000; 2 episodes"),
            "{}",
            lines[0]
        );
        assert_eq!(
            lines[1],
            "gain over no robot, last 10 per ratio: 2:1 +8.0% (2)"
        );
        assert_eq!(lines[2], "ε per actor: 0: 0.40, 1: 0.00066");
        assert_eq!(lines[3], "next checkpoint in 42 s");
    }

    #[test]
    fn a_summary_line_only_when_something_happened() {
        let mut w = Watch::new(None, Duration::ZERO, known(&[]));
        let f = Figures::default();
        w.tick(&f);
        assert_eq!(w.shown, (0, 0));
        let before = w.last_line;
        w.tick(&f);
        assert_eq!(w.last_line, before, "nothing new: no line");
        w.tick(&Figures { updates: 1, ..f });
        assert_ne!(w.last_line, before);
    }

    #[test]
    fn baselines_are_simulated_once_and_cached() {
        let dir = tempfile::tempdir().unwrap();
        let cache = dir.path().join("baselines.json");
        let b = Baselines::new(Calibration::ClosedV2, Some(cache.clone()));
        // Long enough for the first pedestrians to reach the exit.
        let key = (1, 1, 40);
        assert_eq!(b.get(key), None, "the first ask starts the simulation");
        let deadline = Instant::now() + Duration::from_secs(60);
        let value = loop {
            if let Some(v) = b.get(key) {
                break v;
            }
            assert!(Instant::now() < deadline, "baseline never simulated");
            std::thread::sleep(Duration::from_millis(20));
        };
        assert!(value > 0.0);
        assert_eq!(b.asked.lock().unwrap().len(), 1, "asked once");
        // A new run directory's view reads it back without simulating.
        let again = Baselines::new(Calibration::ClosedV2, Some(cache));
        assert_eq!(again.get(key), Some(value));
    }

    #[test]
    fn epsilon_keeps_two_significant_figures() {
        assert_eq!(round_epsilon(0.4), "0.40");
        assert_eq!(round_epsilon(0.000_655_36), "0.00066");
        assert_eq!(round_epsilon(1.0), "1.0");
        assert_eq!(round_epsilon(0.0), "0");
    }
}
