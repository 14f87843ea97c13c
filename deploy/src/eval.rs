//! The paper's evaluation (Section V-D/E) on our simulator: cases 1–3, the paper's two start
//! positions and ten random boundary starts, a number of runs with distinct seeds, for any
//! policy and the baselines (no robot, a random robot, a fixed robot, the HRI-map oracle and
//! pilot).
//!
//! Every episode is reproducible from its seed: the crowd's seed depends on the evaluation seed,
//! the case and the run only, so all policies face the same crowds (common random numbers); the
//! random robot's own generator is seeded from the episode seed and its start.

use crate::DeployError;
use crate::planner::Planner;
use crate::pure::PureNet;
use pedreg_proto::Weights;
use pedreg_sim::splitmix64 as mix;
use pedreg_sim::{
    Action, Env, GRID_MAX_X, GRID_MAX_Y, PAPER_START_CELLS, Pilot, Ratio, RobotMode, Scenario,
    SimConfig, grid_pos,
};
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use std::collections::HashMap;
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
    /// A robot that drives to the map's best pair of neighbouring cells and moves between them
    /// ([`Pilot`]), in case 3 to its second ratio's pair after the switch: what a moving robot
    /// can get.
    Pilot,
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
            Policy::Pilot => "pilot (HRI map route)".into(),
            Policy::Network { name, .. } => name.clone(),
        }
    }

    /// Whether the result depends on the start position (moving robots).
    pub fn moves(&self) -> bool {
        matches!(
            self,
            Policy::Random | Policy::Pilot | Policy::Network { .. }
        )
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
    PAPER_START_CELLS
        .iter()
        .map(|&(gx, gy)| Start {
            x: grid_pos(gx),
            y: grid_pos(gy),
            named: true,
        })
        .collect()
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
            x: grid_pos(gx),
            y: grid_pos(gy),
            named: false,
        });
    }
    out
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
    /// The pilot of each case, one per phase (required when `policies` has `Pilot`).
    pub pilot: HashMap<Case, Vec<Pilot>>,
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
    /// A network's Q-values at each decision, in `Action` order (empty for the other policies).
    pub q_values: Vec<[f32; 4]>,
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
            if self.policies.iter().any(|p| matches!(p, Policy::Pilot))
                && self.pilot.get(case).is_none_or(Vec::is_empty)
            {
                return Err(DeployError::Eval(format!(
                    "the pilot has no map for {case}"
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
        let pilots = match policy {
            Policy::Pilot => self.pilot.get(&job.case).map_or(&[][..], Vec::as_slice),
            _ => &[],
        };
        // Only the network reads the frames.
        env.set_observing(net.is_some());
        env.reset(job.seed, &scenario)?;
        let n = scenario.seconds as usize;
        let mut out = Episode {
            job,
            accumulated_outflow: 0.0,
            raw_exits: 0,
            outflow: Vec::with_capacity(n),
            exits: Vec::with_capacity(n),
            track: Vec::new(),
            q_values: Vec::new(),
        };
        loop {
            let action = match (&mut net, policy) {
                (Some(net), _) => {
                    let q = net.q_values(env.observation())?;
                    let action = crate::backend::argmax(&q);
                    out.q_values.push(q.try_into().map_err(|q: Vec<f32>| {
                        DeployError::Eval(format!("the network gave {} Q-values, not 4", q.len()))
                    })?);
                    Action::from_index(action as u32).unwrap_or(Action::Up)
                }
                (None, Policy::Random) => Action::ALL[rng.random_range(0..Action::ALL.len())],
                (None, Policy::Pilot) => {
                    let here = out.track.last().copied().or(start.map(|s| (s.x, s.y)));
                    let (x, y) = here.unwrap_or((0.0, 0.0));
                    let phase = match scenario.switch {
                        Some((at, _)) if out.outflow.len() >= at as usize => 1,
                        _ => 0,
                    };
                    let pilot = pilots.get(phase).or(pilots.first());
                    pilot.map_or(Action::Up, |p| p.action(x, y))
                }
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

    /// A plan for tests: `policies` on `cases` for one run of `seconds` from one named start,
    /// 36 px frames, seed 0, no maps.
    #[cfg(test)]
    pub(crate) fn for_tests(
        cases: Vec<Case>,
        policies: Vec<Policy>,
        (x, y): (f32, f32),
        seconds: u32,
    ) -> Self {
        Self {
            cases,
            policies,
            starts: vec![Start { x, y, named: true }],
            runs: 1,
            seconds: Some(seconds),
            seed: 0,
            sim: SimConfig {
                resolution: 36,
                ..SimConfig::default()
            },
            oracle: HashMap::new(),
            pilot: HashMap::new(),
        }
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

#[cfg(test)]
mod tests {
    use super::*;
    use pedreg_sim::grid_cell;

    #[test]
    fn the_paper_starts_keep_their_labels() {
        // The labels key every results.csv row and every published report.
        let labels: Vec<String> = paper_starts().iter().map(Start::label).collect();
        assert_eq!(labels, ["[0.4, 2]", "[3.4, 7.4]"]);
    }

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
    fn the_pilot_changes_pairs_at_case_3s_switch() {
        let cells = |score: &dyn Fn(i32, i32) -> f64| {
            let mut scores = Vec::new();
            for gx in 0..=GRID_MAX_X {
                for gy in 0..=GRID_MAX_Y {
                    scores.push((grid_pos(gx), grid_pos(gy), score(gx, gy)));
                }
            }
            Pilot::new(&scores).unwrap()
        };
        let near = |tx: i32, ty: i32| {
            move |gx: i32, gy: i32| -f64::from((gx - tx).abs() + (gy - ty).abs())
        };
        let before = cells(&near(2, 2));
        let after = cells(&near(2, 38));
        let plan = EvalPlan {
            cases: vec![Case::Three],
            policies: vec![Policy::Pilot],
            starts: vec![Start {
                x: 0.0,
                y: 0.0,
                named: true,
            }],
            runs: 1,
            seconds: Some(20),
            seed: 0,
            sim: SimConfig {
                params: pedreg_sim::Calibration::default().params(),
                resolution: 84,
            },
            oracle: HashMap::new(),
            pilot: HashMap::from([(Case::Three, vec![before.clone(), after])]),
        };
        let job = plan.jobs()[0];
        let episode = plan.run_job(&mut Env::new(plan.sim).unwrap(), job).unwrap();
        // 30 s with the switch at 15 s: on the first pair by then, then up (at most one of the
        // 15 moves goes sideways, onto the second pair's column).
        let cell = |t: usize| grid_cell(episode.track[t].0, episode.track[t].1).unwrap();
        let pair: Vec<(i32, i32)> = before
            .pair
            .iter()
            .map(|&(x, y)| grid_cell(x, y).unwrap())
            .collect();
        assert!(
            (8..15).all(|t| pair.contains(&cell(t))),
            "{:?}",
            episode.track
        );
        assert!(cell(29).1 - cell(14).1 >= 14, "{:?}", episode.track);
    }

    #[test]
    fn a_network_episode_keeps_the_q_values_that_chose_each_move() {
        let weights = crate::random_weights(pedreg_proto::NetConfig::paper(36), 3).unwrap();
        // The middle of the workspace: no wall within the six moves.
        let plan = EvalPlan::for_tests(
            vec![Case::Two],
            vec![
                Policy::NoRobot,
                Policy::Network {
                    name: "untrained".into(),
                    weights: Arc::new(weights),
                },
            ],
            (2.0, 4.0),
            6,
        );
        plan.validate().unwrap();
        let episodes = plan.run(|| {}).unwrap();
        let (absent, network) = (&episodes[0], &episodes[1]);
        assert!(absent.q_values.is_empty() && absent.track.is_empty());
        assert_eq!(network.q_values.len(), 6);
        assert_eq!(network.track.len(), 6);
        let mut at = grid_cell(2.0, 4.0).unwrap();
        for (q, &(x, y)) in network.q_values.iter().zip(&network.track) {
            let (dx, dy) = Action::ALL[crate::backend::argmax(q)].delta();
            at = (at.0 + dx, at.1 + dy);
            assert_eq!(grid_cell(x, y).unwrap(), at, "{:?}", network.track);
        }
    }

    #[test]
    fn shortened_cases_keep_their_proportions() {
        let c3 = Case::Three.scenario(Some(40));
        assert_eq!((c3.seconds, c3.switch.unwrap().0), (60, 30));
        assert_eq!(Case::One.scenario(Some(40)).seconds, 40);
        assert_eq!(Case::Three.scenario(None).seconds, 600);
        assert!("4".parse::<Case>().is_err());
    }
}
