//! What the network policies decided along their own tracks (`deploy eval --decisions`).
//!
//! A probe of frames rendered around a robot held at a cell says what a policy would do there;
//! this says what it did where its own path took it: every decision's cell, Q-values and move
//! (`decisions.csv`), per cell and phase how often each move was made and the median gap
//! between the best and the second-best Q-value (`decision-cells.csv`), and per case, phase and
//! network a map of each cell's usual move, shaded by how often it was made (PNG). A cell whose
//! usual move holds a bare majority, with a small gap, is one where the policy's moves flip from
//! frame to frame.

use crate::{ACTION_NAMES, Case, DeployError, Episode, EvalPlan};
use pedreg_sim::{grid_cell, grid_pos};
use std::collections::BTreeMap;
use std::path::Path;

/// One decision: where it was made, in which phase, and what the network said.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecisionAt {
    /// The second of the episode (0 for the first decision).
    pub second: usize,
    /// The phase's index into the case's ratios (case 3: 1 from the switch on).
    pub phase: usize,
    /// The robot's position when it decided.
    pub at: (f32, f32),
    pub q_values: [f32; 4],
}

impl DecisionAt {
    /// The move taken: the first maximum, as the evaluation takes it.
    pub fn action(&self) -> usize {
        crate::backend::argmax(&self.q_values)
    }

    /// The best Q-value less the second best: how firmly the move was chosen.
    pub fn gap(&self) -> f32 {
        let mut q = self.q_values;
        q.sort_by(|a, b| b.total_cmp(a));
        q[0] - q[1]
    }
}

/// Every decision of one episode in order: the first is made at the start, each later one where
/// the move before it left the robot.
pub fn decisions(plan: &EvalPlan, episode: &Episode) -> Vec<DecisionAt> {
    let Some(start) = episode.job.start.map(|s| plan.starts[s]) else {
        return Vec::new();
    };
    let switch = episode
        .job
        .case
        .scenario(plan.seconds)
        .switch
        .map(|(at, _)| at as usize);
    let before = std::iter::once((start.x, start.y)).chain(episode.track.iter().copied());
    episode
        .q_values
        .iter()
        .zip(before)
        .enumerate()
        .map(|(second, (&q_values, at))| DecisionAt {
            second,
            phase: usize::from(switch.is_some_and(|s| second >= s)),
            at,
            q_values,
        })
        .collect()
}

/// One line of decisions.csv.
#[derive(serde::Serialize)]
struct DecisionRecord<'a> {
    case: u8,
    ratio: &'a str,
    policy: &'a str,
    start: &'a str,
    run: u32,
    second: usize,
    x: String,
    y: String,
    action: &'static str,
    q_up: String,
    q_down: String,
    q_left: String,
    q_right: String,
    gap: String,
}

/// The moves made at one cell in one phase, and their gaps.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CellDecisions {
    /// How often each move was made, in `Action` order.
    pub moves: [u32; 4],
    pub gaps: Vec<f32>,
}

impl CellDecisions {
    pub fn count(&self) -> u32 {
        self.moves.iter().sum()
    }

    /// The most frequent move (the first of equals) and its share of the cell's decisions.
    pub fn usual(&self) -> (usize, f64) {
        let best = (0..4).fold(0, |b, a| if self.moves[a] > self.moves[b] { a } else { b });
        (
            best,
            f64::from(self.moves[best]) / f64::from(self.count().max(1)),
        )
    }

    pub fn median_gap(&self) -> f32 {
        let mut g = self.gaps.clone();
        g.sort_by(f32::total_cmp);
        match g.len() {
            0 => f32::NAN,
            n if n % 2 == 1 => g[n / 2],
            n => (g[n / 2 - 1] + g[n / 2]) / 2.0,
        }
    }
}

/// (case, phase, policy index, grid cell) → what was decided there.
pub type CellKey = (Case, usize, usize, (i32, i32));

/// Episodes' decisions (each episode's [`decisions`]) gathered by case, phase, policy and cell.
pub fn by_cell<'a>(
    decided: impl IntoIterator<Item = (&'a Episode, &'a [DecisionAt])>,
) -> BTreeMap<CellKey, CellDecisions> {
    let mut cells: BTreeMap<CellKey, CellDecisions> = BTreeMap::new();
    for (e, decisions) in decided {
        for d in decisions {
            let Ok(cell) = grid_cell(d.at.0, d.at.1) else {
                continue;
            };
            let key = (e.job.case, d.phase, e.job.policy, cell);
            let entry = cells.entry(key).or_default();
            entry.moves[d.action()] += 1;
            entry.gaps.push(d.gap());
        }
    }
    cells
}

/// One line of decision-cells.csv.
#[derive(serde::Serialize)]
struct CellRecord<'a> {
    case: u8,
    ratio: &'a str,
    policy: &'a str,
    x: String,
    y: String,
    decisions: u32,
    up: u32,
    down: u32,
    left: u32,
    right: u32,
    usual: &'static str,
    usual_share: String,
    median_gap: String,
}

/// The ratio in force in a case's phase, as the files name it.
fn ratio_name(case: Case, phase: usize) -> String {
    case.ratios()[phase].0.to_string()
}

/// Writes decisions.csv, decision-cells.csv and (with `plots`) one PNG per case, phase and
/// network policy into `out`.
pub fn write_decisions(
    plan: &EvalPlan,
    episodes: &[Episode],
    out: &Path,
    plots: bool,
) -> Result<(), DeployError> {
    let labels: Vec<String> = plan.policies.iter().map(|p| p.label()).collect();
    let decided: Vec<(&Episode, Vec<DecisionAt>)> = episodes
        .iter()
        .filter(|e| !e.q_values.is_empty())
        .map(|e| (e, decisions(plan, e)))
        .collect();
    let path = out.join("decisions.csv");
    let mut w = csv::Writer::from_path(&path).map_err(|e| csv_error(&path, e))?;
    for (e, decisions) in &decided {
        let phases: Vec<String> = (0..e.job.case.ratios().len())
            .map(|phase| ratio_name(e.job.case, phase))
            .collect();
        let start = e.job.start.map_or("-".into(), |s| plan.starts[s].label());
        for d in decisions {
            let [up, down, left, right] = d.q_values.map(|q| format!("{q:.4}"));
            w.serialize(DecisionRecord {
                case: e.job.case.number(),
                ratio: &phases[d.phase],
                policy: &labels[e.job.policy],
                start: &start,
                run: e.job.run,
                second: d.second,
                x: format!("{:.1}", d.at.0),
                y: format!("{:.1}", d.at.1),
                action: ACTION_NAMES[d.action()],
                q_up: up,
                q_down: down,
                q_left: left,
                q_right: right,
                gap: format!("{:.4}", d.gap()),
            })
            .map_err(|e| csv_error(&path, e))?;
        }
    }
    w.flush().map_err(|e| DeployError::io(&path, e))?;

    let cells = by_cell(decided.iter().map(|(e, d)| (*e, d.as_slice())));
    let path = out.join("decision-cells.csv");
    let mut w = csv::Writer::from_path(&path).map_err(|e| csv_error(&path, e))?;
    for (&(case, phase, policy, (gx, gy)), c) in &cells {
        let (usual, share) = c.usual();
        w.serialize(CellRecord {
            case: case.number(),
            ratio: &ratio_name(case, phase),
            policy: &labels[policy],
            x: format!("{:.1}", grid_pos(gx)),
            y: format!("{:.1}", grid_pos(gy)),
            decisions: c.count(),
            up: c.moves[0],
            down: c.moves[1],
            left: c.moves[2],
            right: c.moves[3],
            usual: ACTION_NAMES[usual],
            usual_share: format!("{share:.3}"),
            median_gap: format!("{:.4}", c.median_gap()),
        })
        .map_err(|e| csv_error(&path, e))?;
    }
    w.flush().map_err(|e| DeployError::io(&path, e))?;

    if plots {
        // The keys are sorted by case, phase and policy first: one run of them per map.
        let entries: Vec<(&CellKey, &CellDecisions)> = cells.iter().collect();
        let map_of = |&(k, _): &(&CellKey, &CellDecisions)| (k.0, k.1, k.2);
        for group in entries.chunk_by(|a, b| map_of(a) == map_of(b)) {
            let &(case, phase, policy, _) = group[0].0;
            let (c, ratio) = (case.number(), ratio_name(case, phase));
            let tag = crate::plots::slug(&labels[policy]);
            let file = out.join(format!(
                "case{c}-{tag}-decisions-{}.png",
                ratio.replace(':', "to")
            ));
            let title = format!("case {c} at {ratio}, {}: usual move", labels[policy]);
            let map: Vec<((i32, i32), usize, f64)> = group
                .iter()
                .map(|&(k, d)| {
                    let (usual, share) = d.usual();
                    (k.3, usual, share)
                })
                .collect();
            crate::plots::usual_moves(&file, &title, &map)?;
        }
    }
    Ok(())
}

fn csv_error(path: &Path, e: csv::Error) -> DeployError {
    DeployError::io(path, e.into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Job, Policy};

    fn plan(case: Case) -> EvalPlan {
        EvalPlan::for_tests(
            vec![case],
            vec![Policy::NoRobot, Policy::Random],
            (0.4, 2.0),
            4,
        )
    }

    fn episode(case: Case, track: Vec<(f32, f32)>, q_values: Vec<[f32; 4]>) -> Episode {
        Episode {
            job: Job {
                case,
                policy: 1,
                start: Some(0),
                run: 0,
                seed: 1,
            },
            accumulated_outflow: 0.0,
            raw_exits: 0,
            outflow: Vec::new(),
            exits: Vec::new(),
            track,
            q_values,
        }
    }

    #[test]
    fn each_decision_is_placed_where_the_move_before_left_the_robot() {
        let q = [
            [1.0, 0.5, 0.0, 0.0],
            [0.0, 0.0, 2.0, 1.5],
            [0.0, 3.0, 0.0, 0.0],
        ];
        let e = episode(
            Case::Two,
            vec![(0.4, 2.2), (0.2, 2.2), (0.2, 2.0)],
            q.to_vec(),
        );
        let d = decisions(&plan(Case::Two), &e);
        let at: Vec<(f32, f32)> = d.iter().map(|d| d.at).collect();
        assert_eq!(at, [(0.4, 2.0), (0.4, 2.2), (0.2, 2.2)]);
        let moves: Vec<usize> = d.iter().map(DecisionAt::action).collect();
        assert_eq!(moves, [0, 2, 1]);
        let gaps: Vec<f32> = d.iter().map(DecisionAt::gap).collect();
        assert_eq!(gaps, [0.5, 0.5, 3.0]);
        assert!(d.iter().all(|d| d.phase == 0));
        // A policy that does not move has no decisions to place.
        let mut fixed = e.clone();
        fixed.job.start = None;
        assert!(decisions(&plan(Case::Two), &fixed).is_empty());
    }

    #[test]
    fn case_3s_decisions_change_phase_at_the_switch() {
        // 4 s shortened: case 3 lasts 6 s and switches at 3 s.
        let e = episode(
            Case::Three,
            vec![(0.4, 2.0); 6],
            vec![[1.0, 0.0, 0.0, 0.0]; 6],
        );
        let phases: Vec<usize> = decisions(&plan(Case::Three), &e)
            .iter()
            .map(|d| d.phase)
            .collect();
        assert_eq!(phases, [0, 0, 0, 1, 1, 1]);
        assert_eq!(
            [ratio_name(Case::Three, 0), ratio_name(Case::Three, 1)],
            ["5:1", "1:11"]
        );
    }

    #[test]
    fn cells_count_their_moves_and_the_median_gap() {
        // Up (gap 1), up (gap 3) and left (gap 0.5), all decided at the start's cell; the
        // robot's last position is never decided from.
        let q = [
            [1.0, 0.0, 0.0, 0.0],
            [3.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.5, 0.0],
        ];
        let e = episode(
            Case::Two,
            vec![(0.4, 2.0), (0.4, 2.0), (0.2, 2.0)],
            q.to_vec(),
        );
        let decided = decisions(&plan(Case::Two), &e);
        let cells = by_cell([(&e, decided.as_slice())]);
        let start = cells[&(Case::Two, 0, 1, grid_cell(0.4, 2.0).unwrap())].clone();
        assert_eq!(start.moves, [2, 0, 1, 0]);
        assert_eq!(start.usual(), (0, 2.0 / 3.0));
        assert_eq!(start.median_gap(), 1.0);
        assert_eq!(cells.len(), 1, "the last position is never decided from");
        assert!(CellDecisions::default().median_gap().is_nan());
        let even = CellDecisions {
            moves: [1, 1, 0, 0],
            gaps: vec![4.0, 1.0],
        };
        assert_eq!((even.usual(), even.median_gap()), ((0, 0.5), 2.5));
    }

    #[test]
    fn the_files_hold_every_decision_and_every_cell() {
        let dir = tempfile::tempdir().unwrap();
        let q = [[1.0, 0.0, 0.0, 0.0], [0.0, 2.0, 0.0, 0.0]];
        let e = episode(Case::Two, vec![(0.4, 2.2), (0.4, 2.0)], q.to_vec());
        let silent = episode(Case::Two, vec![(0.4, 2.2)], Vec::new());
        write_decisions(&plan(Case::Two), &[e, silent], dir.path(), true).unwrap();
        let text = std::fs::read_to_string(dir.path().join("decisions.csv")).unwrap();
        assert_eq!(
            text,
            "case,ratio,policy,start,run,second,x,y,action,q_up,q_down,q_left,q_right,gap\n\
             2,2:1,random robot,\"[0.4, 2]\",0,0,0.4,2.0,up,1.0000,0.0000,0.0000,0.0000,1.0000\n\
             2,2:1,random robot,\"[0.4, 2]\",0,1,0.4,2.2,down,0.0000,2.0000,0.0000,0.0000,2.0000\n"
        );
        let cells = std::fs::read_to_string(dir.path().join("decision-cells.csv")).unwrap();
        assert_eq!(cells.lines().count(), 3, "{cells}");
        assert!(cells.contains("2,2:1,random robot,0.4,2.0,1,1,0,0,0,up,1.000,1.0000"));
        assert!(
            dir.path()
                .join("case2-random-robot-decisions-2to1.png")
                .is_file()
        );
    }
}
