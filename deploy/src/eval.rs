//! The paper's evaluation (Section V-D/E) on our simulator: cases 1–3, the paper's two start
//! positions and ten random boundary starts, a number of runs with distinct seeds, for any
//! policy and the baselines (no robot, a random robot, a fixed robot, the HRI-map oracle).
//!
//! Every episode is reproducible from its seed: the crowd's seed depends on the evaluation seed,
//! the case and the run only, so all policies face the same crowds (common random numbers); the
//! random robot's own generator is seeded from the episode seed and its start.

use crate::DeployError;
use crate::planner::Planner;
use crate::pure::PureNet;
use pedreg_proto::Weights;
use pedreg_sim::{
    Action, Env, GRID, GRID_MAX_X, GRID_MAX_Y, Ratio, RobotMode, Scenario, SimConfig,
};
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

/// The paper's evaluation cases.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Case {
    /// 1:3 for 400 s.
    One,
    /// 2:1 for 400 s.
    Two,
    /// 5:1 switching to 1:11 at 300 s, 600 s.
    Three,
}

impl Case {
    pub const ALL: [Case; 3] = [Case::One, Case::Two, Case::Three];

    pub fn number(self) -> u8 {
        match self {
            Case::One => 1,
            Case::Two => 2,
            Case::Three => 3,
        }
    }

    /// The scenario, optionally shortened: `seconds` sets cases 1 and 2 to that length and case 3
    /// to 1.5 × it with the switch at 0.75 × (the paper's 400 s / 600 s and 300 s proportions).
    pub fn scenario(self, seconds: Option<u32>) -> Scenario {
        let base = match self {
            Case::One => Scenario::case1(),
            Case::Two => Scenario::case2(),
            Case::Three => Scenario::case3(),
        };
        match (self, seconds) {
            (_, None) => base,
            (Case::Three, Some(s)) => {
                let mut scenario = base.seconds(s * 3 / 2);
                scenario.switch = base.switch.map(|(_, r)| ((s * 3 / 4).max(1), r));
                scenario
            }
            (_, Some(s)) => base.seconds(s),
        }
    }

    /// The ratios in force, with the seconds each holds (for the oracle).
    pub fn ratios(self) -> Vec<(Ratio, u32)> {
        let s = self.scenario(None);
        match s.switch {
            None => vec![(s.ratio, s.seconds)],
            Some((at, r)) => vec![(s.ratio, at), (r, s.seconds - at)],
        }
    }
}

impl std::fmt::Display for Case {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "case {}", self.number())
    }
}

impl std::str::FromStr for Case {
    type Err = DeployError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim() {
            "1" => Ok(Case::One),
            "2" => Ok(Case::Two),
            "3" => Ok(Case::Three),
            other => Err(DeployError::Eval(format!(
                "case {other:?} is unknown; the paper's cases are 1, 2 and 3"
            ))),
        }
    }
}

/// What moves (or places) the robot.
#[derive(Debug, Clone)]
pub enum Policy {
    /// No robot in the scene.
    NoRobot,
    /// A robot that picks each move uniformly at random.
    Random,
    /// A robot that stays at one position.
    Fixed { x: f32, y: f32 },
    /// A robot fixed at the best position of the HRI map of the case's ratio.
    Oracle,
    /// The network planner (Algorithm 2) with these weights.
    Network { name: String, weights: Arc<Weights> },
}

impl Policy {
    pub fn label(&self) -> String {
        match self {
            Policy::NoRobot => "no robot".into(),
            Policy::Random => "random robot".into(),
            Policy::Fixed { x, y } => format!("fixed [{x}, {y}]"),
            Policy::Oracle => "oracle (best fixed, HRI map)".into(),
            Policy::Network { name, .. } => name.clone(),
        }
    }

    /// Whether the result depends on the start position (moving robots).
    pub fn moves(&self) -> bool {
        matches!(self, Policy::Random | Policy::Network { .. })
    }
}

/// A start position and its label.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Start {
    pub x: f32,
    pub y: f32,
    /// One of the paper's two named starts (plotted one by one), or a random boundary start.
    pub named: bool,
}

impl Start {
    pub fn label(&self) -> String {
        format!("[{}, {}]", self.x, self.y)
    }
}

/// The paper's two starts, [0.4, 2] and [3.4, 7.4].
pub fn paper_starts() -> Vec<Start> {
    vec![
        Start {
            x: 0.4,
            y: 2.0,
            named: true,
        },
        Start {
            x: 3.4,
            y: 7.4,
            named: true,
        },
    ]
}

/// `count` distinct grid cells on the boundary of the workspace x ∈ [0, 4], y ∈ [0, 8], drawn
/// from `seed`, excluding the paper's two starts.
pub fn boundary_starts(count: usize, seed: u64) -> Vec<Start> {
    let mut cells: Vec<(i32, i32)> = Vec::new();
    for gx in 0..=GRID_MAX_X {
        for gy in 0..=GRID_MAX_Y {
            if gx == 0 || gx == GRID_MAX_X || gy == 0 || gy == GRID_MAX_Y {
                cells.push((gx, gy));
            }
        }
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::new();
    while out.len() < count.min(cells.len()) {
        let (gx, gy) = cells.swap_remove(rng.random_range(0..cells.len()));
        out.push(Start {
            x: grid_metres(gx),
            y: grid_metres(gy),
            named: false,
        });
    }
    out
}

fn grid_metres(index: i32) -> f32 {
    // Rounded to 0.1 mm so that labels print as 0.4, 3.4, … rather than 0.40000004.
    ((index as f32 * GRID) * 10_000.0).round() / 10_000.0
}

/// One row of an HRI-map CSV: the mean accumulated outflow with the robot fixed at (x, y).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HriPoint {
    pub ratio: Option<Ratio>,
    pub x: f32,
    pub y: f32,
    pub mean: f64,
}

/// Reads an HRI map written by `sim hri-map`: a CSV with a header naming at least `x`, `y` and a
/// mean accumulated outflow column (`mean_accumulated_outflow`, `accumulated_outflow_mean`,
/// `mean` or `accumulated_outflow`), optionally `ratio` (as `1:3`). `ratio` is used for files
/// without a ratio column.
pub fn read_hri_map(path: &Path, ratio: Option<Ratio>) -> Result<Vec<HriPoint>, DeployError> {
    let text = std::fs::read_to_string(path).map_err(|e| DeployError::io(path, e))?;
    let bad = |why: String| DeployError::Eval(format!("HRI map {}: {why}", path.display()));
    let mut lines = text
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'));
    let header: Vec<String> = lines
        .next()
        .ok_or_else(|| bad("is empty".into()))?
        .split(',')
        .map(|h| h.trim().to_ascii_lowercase())
        .collect();
    let column = |names: &[&str]| {
        names
            .iter()
            .find_map(|n| header.iter().position(|h| h == n))
    };
    let x = column(&["x", "x_m", "robot_x"])
        .ok_or_else(|| bad(format!("no `x` column in {header:?}")))?;
    let y = column(&["y", "y_m", "robot_y"])
        .ok_or_else(|| bad(format!("no `y` column in {header:?}")))?;
    let mean = column(&[
        "mean_accumulated_outflow",
        "accumulated_outflow_mean",
        "mean",
        "accumulated_outflow",
    ])
    .ok_or_else(|| bad(format!("no mean accumulated outflow column in {header:?}")))?;
    let ratio_col = column(&["ratio"]);
    let mut points = Vec::new();
    for (n, line) in lines.enumerate() {
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        // `sim hri-map` writes its no-robot baseline as a row at x = y = "none".
        if cells.get(x) == Some(&"none") || cells.get(y) == Some(&"none") {
            continue;
        }
        let get = |i: usize| {
            cells
                .get(i)
                .copied()
                .ok_or_else(|| bad(format!("row {} has {} cells", n + 2, cells.len())))
        };
        let num = |i: usize| -> Result<f64, DeployError> {
            get(i)?
                .parse()
                .map_err(|_| bad(format!("row {}: {:?} is not a number", n + 2, cells[i])))
        };
        let row_ratio = match ratio_col {
            Some(i) => Some(
                get(i)?
                    .parse::<Ratio>()
                    .map_err(|e| bad(format!("row {}: {e}", n + 2)))?,
            ),
            None => ratio,
        };
        points.push(HriPoint {
            ratio: row_ratio,
            x: num(x)? as f32,
            y: num(y)? as f32,
            mean: num(mean)?,
        });
    }
    if points.is_empty() {
        return Err(bad("has a header but no rows".into()));
    }
    Ok(points)
}

/// The oracle's position for a case: the fixed position with the highest mean accumulated
/// outflow in the HRI map of its ratio; for case 3, of the two ratios weighted by how long each
/// holds (positions must be in both maps).
pub fn oracle_position(points: &[HriPoint], case: Case) -> Result<(f32, f32), DeployError> {
    let mut score: HashMap<(i64, i64), (f32, f32, f64, usize)> = HashMap::new();
    let ratios = case.ratios();
    for (ratio, seconds) in &ratios {
        for p in points
            .iter()
            .filter(|p| p.ratio.is_none_or(|r| r == *ratio))
        {
            let key = ((p.x * 1000.0).round() as i64, (p.y * 1000.0).round() as i64);
            let entry = score.entry(key).or_insert((p.x, p.y, 0.0, 0));
            entry.2 += p.mean * f64::from(*seconds) / 400.0;
            entry.3 += 1;
        }
    }
    score
        .values()
        .filter(|(_, _, _, n)| *n >= ratios.len())
        .max_by(|a, b| a.2.total_cmp(&b.2).then(b.0.total_cmp(&a.0)).then(b.1.total_cmp(&a.1)))
        .map(|(x, y, _, _)| (*x, *y))
        .ok_or_else(|| {
            let names: Vec<String> = ratios.iter().map(|(r, _)| r.to_string()).collect();
            DeployError::Eval(format!(
                "no HRI map covers {case} (ratio {}); pass `--hri-map RATIO=FILE` from `sim hri-map`",
                names.join(" and ")
            ))
        })
}

/// Everything one evaluation runs.
#[derive(Debug, Clone)]
pub struct EvalPlan {
    pub cases: Vec<Case>,
    pub policies: Vec<Policy>,
    pub starts: Vec<Start>,
    pub runs: u32,
    pub seconds: Option<u32>,
    pub seed: u64,
    pub sim: SimConfig,
    /// Oracle positions per case (required when `policies` has `Oracle`).
    pub oracle: HashMap<Case, (f32, f32)>,
}

/// One episode to run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Job {
    pub case: Case,
    pub policy: usize,
    /// Index into the plan's starts (moving policies only).
    pub start: Option<usize>,
    pub run: u32,
    pub seed: u64,
}

/// What one episode gave.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub job: Job,
    pub accumulated_outflow: f64,
    pub raw_exits: u64,
    /// The smoothed outflow q_t of each second.
    pub outflow: Vec<f32>,
    /// Raw exits of each second.
    pub exits: Vec<u32>,
    /// The robot's position after each decision (empty without a robot).
    pub track: Vec<(f32, f32)>,
}

fn mix(mut z: u64) -> u64 {
    // splitmix64: distinct, well-spread seeds from small indices.
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The crowd seed of (case, run): the same for every policy and start.
pub fn episode_seed(seed: u64, case: Case, run: u32) -> u64 {
    mix(seed ^ mix(u64::from(case.number()) << 32 | u64::from(run)))
}

impl EvalPlan {
    /// Checks the plan before any episode runs.
    pub fn validate(&self) -> Result<(), DeployError> {
        if self.runs == 0 {
            return Err(DeployError::Eval(
                "--runs is 0; it must be at least 1".into(),
            ));
        }
        if self.cases.is_empty() || self.policies.is_empty() {
            return Err(DeployError::Eval(
                "nothing to evaluate: no case or no policy".into(),
            ));
        }
        if self.policies.iter().any(Policy::moves) && self.starts.is_empty() {
            return Err(DeployError::Eval(
                "moving robots need at least one start position".into(),
            ));
        }
        for case in &self.cases {
            case.scenario(self.seconds)
                .validate()
                .map_err(|e| DeployError::Eval(format!("{case}: {e}")))?;
            if self.policies.iter().any(|p| matches!(p, Policy::Oracle))
                && !self.oracle.contains_key(case)
            {
                return Err(DeployError::Eval(format!(
                    "the oracle has no position for {case}"
                )));
            }
        }
        for policy in &self.policies {
            match policy {
                Policy::Fixed { x, y } => RobotMode::Fixed { x: *x, y: *y }
                    .validate()
                    .map_err(|e| DeployError::Eval(e.to_string()))?,
                Policy::Network { name, weights } => {
                    let size = weights.config().input_size;
                    if size != self.sim.resolution {
                        return Err(DeployError::Eval(format!(
                            "policy {name} takes {size} px images but the simulator renders {} px; \
                             pass --resolution {size}",
                            self.sim.resolution
                        )));
                    }
                }
                _ => {}
            }
        }
        for s in &self.starts {
            RobotMode::Controlled { x: s.x, y: s.y }
                .validate()
                .map_err(|e| DeployError::Eval(format!("start {}: {e}", s.label())))?;
        }
        Ok(())
    }

    /// Every episode of the plan, in a fixed order.
    pub fn jobs(&self) -> Vec<Job> {
        let mut jobs = Vec::new();
        for &case in &self.cases {
            for (p, policy) in self.policies.iter().enumerate() {
                let starts: Vec<Option<usize>> = if policy.moves() {
                    (0..self.starts.len()).map(Some).collect()
                } else {
                    vec![None]
                };
                for start in starts {
                    for run in 0..self.runs {
                        jobs.push(Job {
                            case,
                            policy: p,
                            start,
                            run,
                            seed: episode_seed(self.seed, case, run),
                        });
                    }
                }
            }
        }
        jobs
    }

    /// Runs one episode.
    pub fn run_job(&self, env: &mut Env, job: Job) -> Result<Episode, DeployError> {
        let policy = &self.policies[job.policy];
        let start = job.start.map(|i| self.starts[i]);
        let mode = match (policy, start) {
            (Policy::NoRobot, _) => RobotMode::Absent,
            (Policy::Fixed { x, y }, _) => RobotMode::Fixed { x: *x, y: *y },
            (Policy::Oracle, _) => {
                let (x, y) = self.oracle[&job.case];
                RobotMode::Fixed { x, y }
            }
            (_, Some(s)) => RobotMode::Controlled { x: s.x, y: s.y },
            (_, None) => return Err(DeployError::Eval("a moving robot needs a start".into())),
        };
        let scenario = job.case.scenario(self.seconds).robot(mode);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(mix(
            job.seed ^ mix(job.start.unwrap_or(0) as u64 + 17)
        ));
        let mut net = match policy {
            Policy::Network { weights, .. } => Some(PureNet::new(weights.clone())),
            _ => None,
        };
        env.reset(job.seed, &scenario)?;
        let n = scenario.seconds as usize;
        let mut out = Episode {
            job,
            accumulated_outflow: 0.0,
            raw_exits: 0,
            outflow: Vec::with_capacity(n),
            exits: Vec::with_capacity(n),
            track: Vec::new(),
        };
        loop {
            let action = match (&mut net, policy) {
                (Some(net), _) => {
                    let q = net.q_values(env.observation())?;
                    Action::from_index(crate::backend::argmax(&q) as u32).unwrap_or(Action::Up)
                }
                (None, Policy::Random) => Action::ALL[rng.random_range(0..Action::ALL.len())],
                _ => Action::Up, // ignored by fixed and absent robots
            };
            let step = env.step(action);
            out.outflow.push(step.reward);
            out.exits.push(step.info.exits);
            if let Some(p) = step.info.robot {
                out.track.push(p);
            }
            if step.done {
                out.accumulated_outflow = step.info.accumulated_outflow;
                out.raw_exits = step.info.raw_exits_total;
                break;
            }
        }
        Ok(out)
    }

    /// Runs every episode, in parallel over episodes (rayon), calling `tick` after each.
    /// The result is in [`Self::jobs`] order whatever the thread count.
    pub fn run(&self, tick: impl Fn() + Sync) -> Result<Vec<Episode>, DeployError> {
        self.validate()?;
        let sim = self.sim;
        self.jobs()
            .into_par_iter()
            .map_init(
                || Env::new(sim),
                |env, job| {
                    let env = env.as_mut().map_err(|e| DeployError::Sim(e.clone()))?;
                    let episode = self.run_job(env, job);
                    tick();
                    episode
                },
            )
            .collect()
    }
}

/// A Planner-backed policy for `deploy run --source sim`: the same loop, one decision at a time.
pub fn sim_action(
    planner: &mut Planner,
    observation: &[u8],
) -> Result<(Action, crate::Decision), DeployError> {
    let decision = planner.decide(observation)?;
    let action = Action::from_index(decision.action as u32).unwrap_or(Action::Up);
    Ok((action, decision))
}

/// One line of the results table.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub case: Case,
    pub policy: String,
    /// A start label, `—` for policies that do not move, or `N boundary starts`.
    pub start: String,
    pub episodes: usize,
    pub mean: f64,
    pub std: f64,
    pub raw_exits_mean: f64,
    /// Mean over no robot's mean, minus one, in percent (when no robot was evaluated).
    pub gain_percent: Option<f64>,
}

fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = if values.len() > 1 {
        values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (mean, var.sqrt())
}

/// Mean ± sample std of the accumulated outflow per (case, policy, start), plus one row per moving
/// policy over all random boundary starts together.
pub fn summarize(plan: &EvalPlan, episodes: &[Episode]) -> Vec<Row> {
    let mut rows = Vec::new();
    for &case in &plan.cases {
        let of = |pred: &dyn Fn(&Job) -> bool| -> Vec<&Episode> {
            episodes
                .iter()
                .filter(|e| e.job.case == case && pred(&e.job))
                .collect()
        };
        let baseline = plan
            .policies
            .iter()
            .position(|p| matches!(p, Policy::NoRobot))
            .map(|p| {
                let v: Vec<f64> = of(&|j| j.policy == p)
                    .iter()
                    .map(|e| e.accumulated_outflow)
                    .collect();
                mean_std(&v).0
            });
        let mut push = |policy: &Policy, start: String, group: Vec<&Episode>| {
            if group.is_empty() {
                return;
            }
            let values: Vec<f64> = group.iter().map(|e| e.accumulated_outflow).collect();
            let raw: Vec<f64> = group.iter().map(|e| e.raw_exits as f64).collect();
            let (mean, std) = mean_std(&values);
            rows.push(Row {
                case,
                policy: match (policy, plan.oracle.get(&case)) {
                    (Policy::Oracle, Some((x, y))) => format!("oracle: fixed [{x}, {y}]"),
                    _ => policy.label(),
                },
                start,
                episodes: group.len(),
                mean,
                std,
                raw_exits_mean: mean_std(&raw).0,
                gain_percent: baseline.map(|b| (mean / b - 1.0) * 100.0),
            });
        };
        for (p, policy) in plan.policies.iter().enumerate() {
            if !policy.moves() {
                push(policy, "—".into(), of(&|j| j.policy == p));
                continue;
            }
            for (s, start) in plan.starts.iter().enumerate().filter(|(_, s)| s.named) {
                push(
                    policy,
                    start.label(),
                    of(&|j| j.policy == p && j.start == Some(s)),
                );
                let _ = start;
            }
            let boundary: Vec<usize> = plan
                .starts
                .iter()
                .enumerate()
                .filter(|(_, s)| !s.named)
                .map(|(i, _)| i)
                .collect();
            if !boundary.is_empty() {
                push(
                    policy,
                    format!("{} boundary starts", boundary.len()),
                    of(&|j| j.policy == p && j.start.is_some_and(|s| boundary.contains(&s))),
                );
            }
        }
    }
    rows
}

/// The table in Markdown.
pub fn table_markdown(rows: &[Row]) -> String {
    let mut out = String::from(
        "| case | policy | start | episodes | accumulated outflow (mean ± std) | raw exits (mean) | gain over no robot |\n\
         | --- | --- | --- | ---: | ---: | ---: | ---: |\n",
    );
    for r in rows {
        let gain = r.gain_percent.map_or("—".into(), |g| format!("{g:+.2}%"));
        out.push_str(&format!(
            "| {} | {} | {} | {} | {:.1} ± {:.1} | {:.1} | {} |\n",
            r.case.number(),
            r.policy,
            r.start,
            r.episodes,
            r.mean,
            r.std,
            r.raw_exits_mean,
            gain
        ));
    }
    out
}

/// Every episode as CSV (one header line): case, policy, start, run, seed and the outcome.
pub fn episodes_csv(plan: &EvalPlan, episodes: &[Episode]) -> String {
    let mut out = String::from("case,policy,start,run,seed,accumulated_outflow,raw_exits\n");
    for e in episodes {
        let start = e.job.start.map_or("-".into(), |s| plan.starts[s].label());
        out.push_str(&format!(
            "{},\"{}\",\"{}\",{},{},{:.3},{}\n",
            e.job.case.number(),
            plan.policies[e.job.policy].label(),
            start,
            e.job.run,
            e.job.seed,
            e.accumulated_outflow,
            e.raw_exits
        ));
    }
    out
}

/// The table as CSV (one header line).
pub fn table_csv(rows: &[Row]) -> String {
    let mut out = String::from(
        "case,policy,start,episodes,mean_accumulated_outflow,std_accumulated_outflow,mean_raw_exits,gain_percent\n",
    );
    let quote = |s: &str| format!("\"{}\"", s.replace('"', "\"\""));
    for r in rows {
        out.push_str(&format!(
            "{},{},{},{},{:.3},{:.3},{:.3},{}\n",
            r.case.number(),
            quote(&r.policy),
            quote(&r.start),
            r.episodes,
            r.mean,
            r.std,
            r.raw_exits_mean,
            r.gain_percent.map_or(String::new(), |g| format!("{g:.3}"))
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boundary_starts_are_distinct_on_the_boundary_and_reproducible() {
        let a = boundary_starts(10, 3);
        assert_eq!(a, boundary_starts(10, 3));
        assert_ne!(a, boundary_starts(10, 4));
        for s in &a {
            assert!(
                s.x == 0.0 || s.x == 4.0 || s.y == 0.0 || s.y == 8.0,
                "{s:?}"
            );
            RobotMode::Controlled { x: s.x, y: s.y }.validate().unwrap();
        }
        let mut labels: Vec<String> = a.iter().map(Start::label).collect();
        labels.dedup();
        labels.sort();
        labels.dedup();
        assert_eq!(labels.len(), 10);
    }

    #[test]
    fn shortened_cases_keep_their_proportions() {
        let c3 = Case::Three.scenario(Some(40));
        assert_eq!((c3.seconds, c3.switch.unwrap().0), (60, 30));
        assert_eq!(Case::One.scenario(Some(40)).seconds, 40);
        assert_eq!(Case::Three.scenario(None).seconds, 600);
        assert!("4".parse::<Case>().is_err());
    }

    #[test]
    fn hri_maps_are_read_and_the_oracle_takes_the_best_position() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.csv");
        std::fs::write(&path, "ratio,x,y,runs,mean_accumulated_outflow,std\n1:3,0.2,0.4,5,100.0,1\n1:3,3.0,3.2,5,130.5,2\n2:1,1.0,5.0,5,90,1\n5:1,1.0,5.0,5,80,1\n1:11,1.0,5.0,5,80,1\n5:1,2.0,5.0,5,85,1\n").unwrap();
        let points = read_hri_map(&path, None).unwrap();
        assert_eq!(points.len(), 6);
        assert_eq!(oracle_position(&points, Case::One).unwrap(), (3.0, 3.2));
        assert_eq!(oracle_position(&points, Case::Two).unwrap(), (1.0, 5.0));
        // Case 3 needs both of its ratios at a position: only (1, 5) has them.
        assert_eq!(oracle_position(&points, Case::Three).unwrap(), (1.0, 5.0));
        std::fs::write(
            &path,
            "x,y,runs,mean,sd,raw_mean,values\nnone,none,2,4,0,4,4 4\n0.2,0.4,2,5,0,5,5 5\n",
        )
        .unwrap();
        let one = read_hri_map(&path, Some(Ratio { a: 1, b: 3 })).unwrap();
        assert!(
            oracle_position(&one, Case::Two)
                .unwrap_err()
                .to_string()
                .contains("2:1")
        );
        std::fs::write(&path, "a,b\n1,2\n").unwrap();
        assert!(
            read_hri_map(&path, None)
                .unwrap_err()
                .to_string()
                .contains("no `x` column")
        );
    }

    #[test]
    fn summary_statistics_and_gain() {
        assert_eq!(mean_std(&[1.0, 3.0]), (2.0, 2.0f64.sqrt()));
        assert_eq!(mean_std(&[5.0]), (5.0, 0.0));
    }
}
