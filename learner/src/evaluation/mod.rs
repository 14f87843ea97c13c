//! Evaluation during training. Every `evaluation.every_s` the current main weights (their
//! average under `train.average_from`) are written to
//! `<output.dir>/evaluations/<updates>/main.safetensors` and played by a `deploy eval` child
//! (the robot's own evaluation code, at nice 10 so that training keeps the cores): greedy episodes
//! at fixed seeds, for each case and the paper's two starts, beside no robot and the oracle (the
//! HRI maps' best fixed position) on the same crowds. Each result is then reported as a
//! percentage of the oracle's gain. The baselines do not change, so only the first evaluation of
//! a run plays them; the later ones play the network alone (half the episodes).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::config::bad;
use crate::metrics::decimals;
use crate::{LearnerError, Policy};

/// Evaluation during training: every `every_s`, the current main weights play greedy episodes
/// at fixed seeds (a `deploy eval` child process, at low priority) for each case and the paper's
/// two starts, and each result is reported as a percentage of the oracle's gain (the best fixed
/// position of the HRI maps, played on the same crowds).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvaluationConfig {
    /// Seconds between evaluations; 0 turns evaluation off.
    pub every_s: u64,
    /// The HRI maps the oracle comes from, as `RATIO=FILE` (`sim hri-map`'s map.csv, made under
    /// the learner's calibration). Cases whose ratios no map covers are left out.
    pub hri_maps: Vec<String>,
    /// The paper's cases to play (1: 1:3, 2: 2:1, 3: 5:1 then 1:11).
    pub cases: Vec<u32>,
    /// Runs (crowd seeds) per case and start.
    pub runs: u32,
    /// Episode length, s (0: the paper's 400 s, 600 s for case 3).
    pub seconds: u32,
    /// The evaluation seed (`deploy eval --seed`): it sets the crowds. Not `deploy eval`'s default
    /// 0, so that a final evaluation at its default plays other crowds than the ones the best
    /// weights were chosen on (`<run>/best.json`).
    pub seed: u64,
}

/// `SCOPE=FILE` for the map committed in `docs/hri/DIR/` (paths relative to the clone's root).
pub(crate) fn committed_map(scope: &str, dir: &str) -> String {
    format!("{scope}=docs/hri/{dir}/map.csv")
}

/// The files named by `SCOPE=FILE` map specs that do not exist (relative paths from the working
/// directory): the evaluation and the pilot each run without their maps rather than fail.
pub(crate) fn missing_maps(specs: &[String]) -> Vec<&str> {
    specs
        .iter()
        .filter_map(|spec| spec.split_once('=').map(|(_, f)| f))
        .filter(|f| !Path::new(f).is_file())
        .collect()
}

impl Default for EvaluationConfig {
    fn default() -> Self {
        let map = committed_map;
        Self {
            every_s: 0,
            hri_maps: vec![
                map("1:3", "1-3"),
                map("2:1", "2-1"),
                map("5:1", "5-1"),
                map("1:11", "1-11-stride2"),
                map("case3", "case3-stride2"),
            ],
            cases: vec![1, 2, 3],
            runs: 2,
            seconds: 0,
            seed: 1,
        }
    }
}

impl EvaluationConfig {
    pub(crate) fn validate(&self) -> Result<(), LearnerError> {
        if self.every_s == 0 {
            return Ok(());
        }
        if self.every_s < 60 {
            return bad("evaluation.every_s", self.every_s, "0 (off) or >= 60");
        }
        if self.cases.is_empty() || self.cases.iter().any(|c| !(1..=3).contains(c)) {
            return bad(
                "evaluation.cases",
                format!("{:?}", self.cases),
                "a list of 1, 2 and 3",
            );
        }
        if !(1..=20).contains(&self.runs) {
            return bad("evaluation.runs", self.runs, "1..=20");
        }
        for spec in &self.hri_maps {
            // A scope and a file, as before the case-3 maps: no new constraint on the name.
            let named = spec.parse::<pedreg_deploy::HriMapSource>().is_ok_and(|m| {
                m.scope != pedreg_deploy::MapScope::Any && !m.path.as_os_str().is_empty()
            });
            if !named {
                return bad(
                    "evaluation.hri_maps",
                    format!("{spec:?}"),
                    "RATIO=FILE or case3=FILE, e.g. 2:1=docs/hri/2-1/map.csv",
                );
            }
        }
        Ok(())
    }
}

/// One case and start of one evaluation: the network's gain beside the oracle's.
pub use pedreg_deploy::OracleShare as EvalResult;

/// One JSON line of `metrics.jsonl` for `r`, played with `policy`'s weights of `updates`, taken
/// at `minutes` of training (not when the evaluation finished, minutes later).
pub fn record(r: &EvalResult, updates: u64, policy: Policy, minutes: f64) -> serde_json::Value {
    serde_json::json!({
        "event": "evaluation",
        "updates": updates,
        "policy": policy,
        "minutes": decimals(minutes, 2),
        "case": r.case,
        "start": r.start,
        "gain_percent": decimals(r.gain, 3),
        "oracle_gain_percent": decimals(r.oracle_gain, 3),
        "percent_of_oracle": r.percent_of_oracle().map(|p| decimals(p, 1)),
    })
}

/// A few words for the live view: "case 1 62% / 55%, case 2 ..." (% of the oracle's gain from
/// each start, or the gain itself where the oracle gains nothing).
pub fn summary(results: &[EvalResult], updates: u64) -> String {
    let mut cases: Vec<u32> = results.iter().map(|r| r.case).collect();
    cases.dedup();
    let parts: Vec<String> = cases
        .iter()
        .map(|&case| {
            let of: Vec<String> = results
                .iter()
                .filter(|r| r.case == case)
                .map(|r| match r.percent_of_oracle() {
                    Some(p) => format!("{p:.0}%"),
                    None => format!("{:+.1}% gain", r.gain),
                })
                .collect();
            format!("case {case} {}", of.join(" / "))
        })
        .collect();
    format!("{} of the oracle (at {updates} updates)", parts.join(", "))
}

/// The network's rows of `deploy eval`'s `results.csv`, each with its case's oracle gain.
pub fn read_results(path: &Path) -> Result<Vec<EvalResult>, LearnerError> {
    pedreg_deploy::oracle_shares(path).map_err(|e| LearnerError::Config(format!("evaluation: {e}")))
}

/// Starts evaluations when due and collects them when done; never blocks the training loop.
pub struct Evaluator {
    config: EvaluationConfig,
    calibration: String,
    deploy: PathBuf,
    dir: PathBuf,
    last: Instant,
    running: Option<Running>,
    /// The results.csv of this run's first complete evaluation: its no-robot and oracle rows
    /// are the same for every later one (same crowds), which then plays the network only. A
    /// resumed run takes it from the run folder when it was played with the same settings.
    baselines: Option<PathBuf>,
    /// The score of the best evaluation so far ([`selection_score`]), as `best.json` holds it.
    best: Option<f64>,
}

/// The run's best evaluation so far, beside `evaluations/`.
const BEST: &str = "best.json";

/// What `best.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Best {
    /// Updates of the weights played.
    updates: u64,
    /// Their file (the evaluation's copy): `deploy eval --policy checkpoint:FILE` plays it.
    weights: String,
    /// Which weights those are (absent from the files of runs before this was recorded).
    #[serde(default)]
    policy: Option<Policy>,
    /// [`selection_score`] of the evaluation.
    score: f64,
    /// The evaluation seed it was played with: evaluate the chosen weights at another one.
    seed: u64,
}

/// What evaluations are ranked by when the best weights are chosen: the mean % of the oracle's
/// gain over their cases and starts (those where the oracle gains anything).
pub fn selection_score(results: &[EvalResult]) -> Option<f64> {
    let shares: Vec<f64> = results
        .iter()
        .filter_map(EvalResult::percent_of_oracle)
        .collect();
    (!shares.is_empty()).then(|| shares.iter().sum::<f64>() / shares.len() as f64)
}

/// Written beside the results of an evaluation that played the baselines: the settings they
/// were played with ([`Evaluator::settings`], one per line).
const BASELINES_SETTINGS: &str = "baselines-settings.txt";

/// How an evaluation shares the machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Share {
    /// Beside training: at low priority, on one thread.
    BesideTraining,
    /// The final one, once the actors and the updates have stopped: on every core.
    Alone,
}

/// The evaluation in progress.
struct Running {
    child: Child,
    out: PathBuf,
    updates: u64,
    policy: Policy,
    taken: Instant,
}

/// A finished evaluation: the weights of `updates` (θ or its average), taken from training at
/// `taken`.
pub(crate) struct Played {
    pub(crate) updates: u64,
    pub(crate) policy: Policy,
    pub(crate) taken: Instant,
    pub(crate) results: Vec<EvalResult>,
}

impl Evaluator {
    /// `None` when evaluation is off, or cannot run (no `deploy` binary next to this executable,
    /// or a map missing: both said in a warning).
    pub fn new(
        config: &EvaluationConfig,
        calibration: &str,
        run_dir: &Path,
    ) -> Result<Option<Self>, LearnerError> {
        if config.every_s == 0 {
            return Ok(None);
        }
        // Evaluation only watches training: without its binary or maps the run goes on without
        // it, and says once what would turn it on.
        let exe =
            std::env::current_exe().map_err(LearnerError::io("locating the current executable"))?;
        let Some(deploy) = exe
            .parent()
            .map(|d| d.join("deploy"))
            .filter(|p| p.is_file())
        else {
            tracing::warn!(
                "no evaluation during training: it needs the `deploy` binary next to {} (cargo build -p pedreg-deploy, same profile); evaluation.every_s = 0 silences this",
                exe.display()
            );
            return Ok(None);
        };
        let missing = missing_maps(&config.hri_maps);
        if !missing.is_empty() {
            tracing::warn!(
                "no evaluation during training: evaluation.hri_maps names no such file: {} (run from the project's root or give other maps; evaluation.every_s = 0 silences this)",
                missing.join(", ")
            );
            return Ok(None);
        }
        let mut evaluator = Self {
            config: config.clone(),
            calibration: calibration.to_string(),
            deploy,
            dir: run_dir.join("evaluations"),
            last: Instant::now(),
            running: None,
            baselines: None,
            best: None,
        };
        evaluator.baselines = evaluator.earlier_baselines();
        evaluator.best = evaluator.earlier_best();
        Ok(Some(evaluator))
    }

    /// `deploy eval`'s arguments that decide the baselines' rows: all but the policy, the output
    /// folder and whether the baselines are played.
    fn settings(&self) -> Vec<String> {
        let cases: Vec<String> = self.config.cases.iter().map(u32::to_string).collect();
        let mut args = vec![
            format!("--cases={}", cases.join(",")),
            format!("--runs={}", self.config.runs),
            format!("--seed={}", self.config.seed),
            "--boundary-starts=0".into(),
            format!("--calibration={}", self.calibration),
        ];
        if self.config.seconds > 0 {
            args.push(format!("--seconds={}", self.config.seconds));
        }
        args.extend(
            self.config
                .hri_maps
                .iter()
                .map(|m| format!("--hri-map={m}")),
        );
        args
    }

    /// The oldest results.csv under this run's evaluations whose baselines were played with
    /// today's settings (a resumed run), if any.
    fn earlier_baselines(&self) -> Option<PathBuf> {
        let settings = self.settings().join("\n");
        let mut dirs: Vec<PathBuf> = std::fs::read_dir(&self.dir)
            .ok()?
            .filter_map(|e| Some(e.ok()?.path()))
            .collect();
        dirs.sort();
        let found = dirs.into_iter().find(|d| {
            std::fs::read_to_string(d.join(BASELINES_SETTINGS)).is_ok_and(|s| s == settings)
                && read_results(&d.join("results.csv")).is_ok()
        })?;
        tracing::info!(from = %found.display(), "evaluation baselines from the run's first evaluation");
        Some(found.join("results.csv"))
    }

    /// Starts an evaluation of `weights` (which policy, and its safetensors blob at `updates`) if
    /// one is due and none is running; returns one that finished, with the update count of the
    /// weights it played and when they were taken.
    pub(crate) fn poll(
        &mut self,
        updates: u64,
        weights: impl FnOnce() -> Option<(Policy, Vec<u8>)>,
    ) -> Option<Played> {
        let done = self.collect();
        if self.running.is_none() && self.last.elapsed() >= Duration::from_secs(self.config.every_s)
        {
            self.last = Instant::now();
            if let Some((policy, blob)) = weights()
                && let Err(e) = self.start(updates, policy, &blob, Share::BesideTraining)
            {
                tracing::warn!(error = %e, "evaluation not started");
            }
        }
        done
    }

    /// The folder of the evaluation of the weights of `updates`.
    fn folder(&self, updates: u64) -> PathBuf {
        self.dir.join(format!("{updates:012}"))
    }

    fn start(
        &mut self,
        updates: u64,
        policy: Policy,
        blob: &[u8],
        share: Share,
    ) -> Result<(), LearnerError> {
        let out = self.folder(updates);
        std::fs::create_dir_all(&out)
            .map_err(LearnerError::io(format!("creating {}", out.display())))?;
        let weights = out.join("main.safetensors");
        std::fs::write(&weights, blob)
            .map_err(LearnerError::io(format!("writing {}", weights.display())))?;
        if self.baselines.is_none() {
            let settings = out.join(BASELINES_SETTINGS);
            std::fs::write(&settings, self.settings().join("\n"))
                .map_err(LearnerError::io(format!("writing {}", settings.display())))?;
        }
        // Beside training: at low priority where `nice` exists (not in the from-scratch image).
        let nice = Path::new("/usr/bin/nice");
        let mut command = if share == Share::BesideTraining && nice.is_file() {
            let mut c = Command::new(nice);
            c.arg("-n").arg("10").arg(&self.deploy);
            c
        } else {
            Command::new(&self.deploy)
        };
        command
            .arg("--quiet")
            .arg("eval")
            .arg(format!("--policy=checkpoint:{}", weights.display()))
            .arg(match self.baselines {
                Some(_) => "--no-baselines",
                None => "--baselines=none,oracle",
            })
            .args(self.settings())
            .arg(match share {
                Share::BesideTraining => "--threads=1",
                Share::Alone => "--threads=0",
            })
            .arg("--no-plots")
            .arg(format!("--out={}", out.display()));
        let log = std::fs::File::create(out.join("eval.log")).map_err(LearnerError::io(
            format!("creating {}", out.join("eval.log").display()),
        ))?;
        let child = command
            .stdin(Stdio::null())
            .stdout(log.try_clone().map_err(LearnerError::io("eval.log"))?)
            .stderr(log)
            .spawn()
            .map_err(LearnerError::io(format!(
                "starting {}",
                self.deploy.display()
            )))?;
        tracing::debug!(updates, ?policy, out = %out.display(), "evaluation started");
        self.running = Some(Running {
            child,
            out,
            updates,
            policy,
            taken: Instant::now(),
        });
        Ok(())
    }

    fn collect(&mut self) -> Option<Played> {
        let status = match self.running.as_mut()?.child.try_wait() {
            Ok(None) => return None,
            Ok(Some(status)) => status,
            Err(e) => {
                tracing::warn!(error = %e, "lost the evaluation process");
                self.running = None;
                return None;
            }
        };
        let Running {
            out,
            updates,
            policy,
            taken,
            ..
        } = self.running.take()?;
        if !status.success() {
            // A signal is Ctrl-C or SIGTERM reaching the child with the learner: not a failure.
            if std::os::unix::process::ExitStatusExt::signal(&status).is_some() {
                tracing::debug!(%status, "evaluation stopped");
            } else {
                tracing::warn!(%status, log = %out.join("eval.log").display(), "evaluation failed");
            }
            return None;
        }
        let results_csv = out.join("results.csv");
        let read = match &self.baselines {
            Some(baselines) => pedreg_deploy::oracle_shares_against(baselines, &results_csv)
                .map_err(|e| LearnerError::Config(format!("evaluation: {e}"))),
            None => read_results(&results_csv),
        };
        match read {
            Ok(results) => {
                self.baselines.get_or_insert(results_csv);
                if let Err(e) = self.keep_if_best(updates, policy, &results) {
                    tracing::warn!(error = %e, "best evaluation not recorded");
                }
                tracing::debug!(updates, results = results.len(), "evaluation done");
                Some(Played {
                    updates,
                    policy,
                    taken,
                    results,
                })
            }
            Err(e) => {
                tracing::warn!(error = %e, "evaluation unreadable");
                None
            }
        }
    }

    /// `<run>/best.json`: which evaluation's weights scored best so far.
    fn best_json(&self) -> PathBuf {
        self.dir.with_file_name(BEST)
    }

    /// The score `best.json` holds (a resumed run), if any.
    fn earlier_best(&self) -> Option<f64> {
        let text = std::fs::read_to_string(self.best_json()).ok()?;
        serde_json::from_str::<Best>(&text).ok().map(|b| b.score)
    }

    /// Records the evaluation of the weights of `updates` in `best.json` when it scores higher
    /// than every earlier one: its weights stay in its evaluation folder. Written to a temporary
    /// name and renamed, so an interrupted write leaves the previous record whole.
    fn keep_if_best(
        &mut self,
        updates: u64,
        policy: Policy,
        results: &[EvalResult],
    ) -> Result<(), LearnerError> {
        let Some(score) = selection_score(results) else {
            return Ok(());
        };
        if self.best.is_some_and(|best| best >= score) {
            return Ok(());
        }
        let best = Best {
            updates,
            weights: self
                .folder(updates)
                .join("main.safetensors")
                .display()
                .to_string(),
            policy: Some(policy),
            score,
            seed: self.config.seed,
        };
        let path = self.best_json();
        let partial = path.with_extension("json.partial");
        let text = serde_json::json!(best).to_string(); // numbers and text: cannot fail
        std::fs::write(&partial, text + "\n")
            .and_then(|()| std::fs::rename(&partial, &path))
            .map_err(LearnerError::io(format!("writing {}", path.display())))?;
        tracing::info!(
            updates,
            score = format!("{score:.1}"),
            "best evaluation so far (mean % of the oracle); recorded in {}",
            path.display()
        );
        self.best = Some(score);
        Ok(())
    }

    /// Evaluates the final weights (`policy`'s `blob`, at `updates`) on every core and waits for
    /// it, after the evaluation in progress, if any, has finished (call [`Self::wait`] first to
    /// report that one as soon as it ends): the run's last minutes then count in `best.json`.
    /// Returns the evaluations that finished, oldest first.
    pub(crate) fn finish(&mut self, updates: u64, policy: Policy, blob: &[u8]) -> Vec<Played> {
        let mut played: Vec<Played> = self.wait().into_iter().collect();
        if self.folder(updates).join("results.csv").is_file() {
            return played; // these weights were just played
        }
        match self.start(updates, policy, blob, Share::Alone) {
            Ok(()) => played.extend(self.wait()),
            Err(e) => tracing::warn!(error = %e, "final evaluation not started"),
        }
        played
    }

    /// Waits for the evaluation in progress, if any.
    pub(crate) fn wait(&mut self) -> Option<Played> {
        while self.running.is_some() {
            if let Some(played) = self.collect() {
                return Some(played);
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        None
    }

    /// Stops a running evaluation (the learner is shutting down).
    pub fn stop(&mut self) {
        if let Some(Running { mut child, .. }) = self.running.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

#[cfg(test)]
mod tests;
