//! The pilot: a robot that knows the HRI map. It drives from where it is to the map's best pair
//! of neighbouring cells along the path that loses the least outflow by the map, then moves back
//! and forth between the two. A controlled robot moves every second (the paper's four moves have
//! no "stay"), so a fixed robot's gain is out of its reach; the pilot is what a moving robot can
//! get (`deploy eval --baselines pilot`) and a teacher whose episodes actors can demonstrate.

use crate::{Action, GRID_MAX_X, GRID_MAX_Y, Ratio, grid_cell, grid_pos};
use std::cmp::Ordering;
use std::collections::BinaryHeap;

const WIDTH: i32 = GRID_MAX_X + 1;
const HEIGHT: i32 = GRID_MAX_Y + 1;

/// What a reward-shaping potential at a cell is worth, before its scale β (the learner's
/// `pilot.shaping_potential`, the actor's `--shaping-potential`; see [`CellScores::potential`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(into = "String", try_from = "String")]
pub enum ShapingPotential {
    /// Staying on the cell: its gain per second over 1 − γ.
    #[default]
    Cell,
    /// Driving the pilot's route from the cell to the map's best pair and staying between them:
    /// the discounted gains per second of the cells it enters, which rise along the route across
    /// worse cells.
    Route,
    /// Being a number of the pilot's moves from the map's best pair: minus the moves times the
    /// map's best gain per second, so that every move of the route earns about what a second at
    /// the best gains, where the route's value changes by little near its end.
    Moves,
}

impl ShapingPotential {
    /// Every potential and its name in configs, on command lines and in logs: the one place the
    /// names are written.
    const NAMED: [(Self, &'static str); 3] = [
        (Self::Cell, "cell"),
        (Self::Route, "route"),
        (Self::Moves, "moves"),
    ];

    /// One ratio's potential, `RATIO=POTENTIAL` (`actor --shaping-potential-ratio`, the
    /// learner's `pilot.shaping_potential_ratios`), e.g. `1:3=route`; the error says what is wrong.
    pub fn parse_for_ratio(spec: &str) -> Result<(Ratio, Self), String> {
        let (ratio, name) = spec
            .split_once('=')
            .ok_or("use RATIO=POTENTIAL, e.g. 1:3=route")?;
        let ratio: Ratio = ratio.parse().map_err(|e| format!("{e}"))?;
        Ok((ratio, name.parse()?))
    }
}

impl std::fmt::Display for ShapingPotential {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (_, name) = Self::NAMED.iter().find(|(p, _)| p == self).expect("named");
        f.write_str(name)
    }
}

impl std::str::FromStr for ShapingPotential {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::NAMED
            .iter()
            .find(|(_, name)| *name == s)
            .map(|&(p, _)| p)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::NAMED.iter().map(|(_, n)| *n).collect();
                let (last, rest) = names.split_last().expect("named");
                format!(
                    "{s:?} is not a shaping potential: use {} or {last}",
                    rest.join(", ")
                )
            })
    }
}

impl From<ShapingPotential> for String {
    fn from(p: ShapingPotential) -> Self {
        p.to_string()
    }
}

impl TryFrom<String> for ShapingPotential {
    type Error = String;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

/// A map's scores on every cell of the robot's grid: a cell the map leaves out (a coarse map, or
/// the workspace's last row and column) takes the score of the nearest mapped cell. What the
/// pilot routes by and what the actors' reward shaping reads (`actor --shaping`).
#[derive(Debug, Clone, PartialEq)]
pub struct CellScores {
    /// Index `gx * HEIGHT + gy`.
    score: Vec<f64>,
    /// Per cell, the squared distance in cells to the mapped cell whose score it took (0 where
    /// the map measured it).
    fill_distance: Vec<i32>,
}

impl CellScores {
    /// From scores at grid positions in metres; `None` without a grid position among them.
    pub fn new(scores: &[(f32, f32, f64)]) -> Option<Self> {
        let mapped: Vec<((i32, i32), f64)> = scores
            .iter()
            .filter_map(|&(x, y, s)| grid_cell(x, y).ok().map(|c| (c, s)))
            .collect();
        if mapped.is_empty() {
            return None;
        }
        let (score, fill_distance) = cells()
            .map(|(gx, gy)| {
                mapped
                    .iter()
                    .map(|&((mx, my), s)| (s, (mx - gx).pow(2) + (my - gy).pow(2)))
                    .min_by_key(|&(_, d)| d)
                    .expect("mapped is not empty")
            })
            .unzip();
        Some(Self {
            score,
            fill_distance,
        })
    }

    /// The score of the grid position (x, y) in metres (off the grid: its nearest edge cell's).
    pub fn at(&self, x: f32, y: f32) -> f64 {
        self.score[cell_index(x, y)]
    }

    /// Every score times `factor`.
    pub fn scaled(&self, factor: f64) -> Self {
        Self {
            score: self.score.iter().map(|s| s * factor).collect(),
            fill_distance: self.fill_distance.clone(),
        }
    }

    /// The shaping potential of these gains per second with discount γ: per cell, the
    /// discounted worth of staying there or of driving the pilot's route from there, or the
    /// pilot's moves from there to the best pair, each worth the best score.
    pub fn potential(&self, worth: ShapingPotential, gamma: f64) -> Self {
        match worth {
            ShapingPotential::Cell => self.scaled(1.0 / (1.0 - gamma)),
            ShapingPotential::Route => self.along_pilot_route(gamma),
            ShapingPotential::Moves => {
                let top = self.score.iter().fold(0.0_f64, |m, &s| m.max(s));
                Self {
                    score: Pilot::by(self)
                        .moves_to_pair()
                        .into_iter()
                        .map(|n| -top * f64::from(n))
                        .collect(),
                    fill_distance: self.fill_distance.clone(),
                }
            }
        }
    }

    /// Per cell, the discounted sum of the scores of the cells that the pilot by these scores
    /// enters from there, one per move: Σ_{t ≥ 1} γ^(t−1) score(c_t). Read as gains per second,
    /// it is the worth of driving the pilot's route to the best pair and staying between them,
    /// which rises along the route even where the route crosses cells worse than the start
    /// (`actor --shaping-potential route`).
    pub fn along_pilot_route(&self, gamma: f64) -> Self {
        assert!((0.0..1.0).contains(&gamma), "γ {gamma} is not in [0, 1)");
        let pilot = Pilot::by(self);
        let next: Vec<usize> = cells()
            .map(|(gx, gy)| {
                let (dx, dy) = pilot.moves[index(gx, gy)].delta();
                index(gx + dx, gy + dy)
            })
            .collect();
        // Every route ends between the pair, so each sweep adds one more discounted move; stop
        // once what is left, at most γⁿ max|score| / (1 − γ), is below a billionth of it.
        let top = self.score.iter().fold(0.0_f64, |m, s| m.max(s.abs()));
        let mut value = vec![0.0; self.score.len()];
        let mut left = top / (1.0 - gamma);
        while left > 1e-9 * (top / (1.0 - gamma)) && left > 0.0 {
            value = next
                .iter()
                .map(|&n| self.score[n] + gamma * value[n])
                .collect();
            left *= gamma;
        }
        Self {
            score: value,
            fill_distance: self.fill_distance.clone(),
        }
    }
}

/// The index of the grid cell at (x, y) in metres, clamped to the grid.
fn cell_index(x: f32, y: f32) -> usize {
    let (gx, gy) = grid_cell(x, y).unwrap_or_else(|_| {
        let near = |v: f32, max: i32| ((v / crate::GRID).round() as i32).clamp(0, max);
        (near(x, GRID_MAX_X), near(y, GRID_MAX_Y))
    });
    index(gx, gy)
}

/// The pilot's move from every grid cell, computed once per map.
#[derive(Debug, Clone, PartialEq)]
pub struct Pilot {
    /// The two neighbouring cells it moves between, in metres.
    pub pair: [(f32, f32); 2],
    /// The move from each cell (index `gx * HEIGHT + gy`).
    moves: Vec<Action>,
}

impl Pilot {
    /// The pilot for a map given as scores (higher is better) at grid positions in metres, such
    /// as an HRI map's mean accumulated outflows; `None` without a grid position among them. A
    /// cell the map leaves out (a coarse map, or the workspace's last row and column) takes the
    /// score of the nearest mapped cell.
    pub fn new(scores: &[(f32, f32, f64)]) -> Option<Self> {
        Some(Self::by(&CellScores::new(scores)?))
    }

    /// The pilot that routes by these scores.
    fn by(scores: &CellScores) -> Self {
        let score = &scores.score;
        // The best pair of neighbours by their mean score. On a coarse map a block of cells
        // shares its measured cell's score: of the pairs that tie, the one nearest the measured
        // cells, then the first found.
        let mut pair = ((0, 0), (0, 1));
        let mut best = (f64::NEG_INFINITY, i32::MAX);
        for (gx, gy) in cells() {
            for (nx, ny) in [(gx + 1, gy), (gx, gy + 1)] {
                if nx < WIDTH && ny < HEIGHT {
                    let (a, b) = (index(gx, gy), index(nx, ny));
                    let mean = (score[a] + score[b]) / 2.0;
                    let fill = scores.fill_distance[a] + scores.fill_distance[b];
                    if mean > best.0 || (mean == best.0 && fill < best.1) {
                        best = (mean, fill);
                        pair = ((gx, gy), (nx, ny));
                    }
                }
            }
        }
        let top = score.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        // Entering a cell costs its regret against the map's best (one second there), plus a
        // little per move so that among equal paths the shortest wins.
        let step_cost = |c: usize| top - score[c] + 1e-9 * (top.abs() + 1.0);
        let moves = route_to(&[pair.0, pair.1], step_cost);
        let mut pilot = Self {
            pair: [metres(pair.0), metres(pair.1)],
            moves,
        };
        // On the pair: over to the other cell.
        pilot.moves[index(pair.0.0, pair.0.1)] = toward(pair.0, pair.1);
        pilot.moves[index(pair.1.0, pair.1.1)] = toward(pair.1, pair.0);
        pilot
    }

    /// A share of one ratio's episodes for the pilot, `RATIO=SHARE` with the share in 0..=1 and the
    /// ratio one that training draws (`actor --pilot-ratio-share`, the learner's
    /// `pilot.ratio_shares`); the error says what is wrong.
    pub fn parse_share(spec: &str) -> Result<(Ratio, f64), String> {
        let (ratio, share) = spec
            .split_once('=')
            .ok_or("use RATIO=SHARE, e.g. 2:1=0.75")?;
        let ratio: Ratio = ratio.parse().map_err(|e| format!("{e}"))?;
        // A share for a ratio no episode draws would be accepted and do nothing.
        if !Ratio::TRAINING.contains(&ratio) {
            let training: Vec<String> = Ratio::TRAINING.iter().map(Ratio::to_string).collect();
            return Err(format!(
                "{ratio} is not a training ratio, so no episode would use its share: use one of {}",
                training.join(", ")
            ));
        }
        let share = share
            .parse()
            .ok()
            .filter(|s| (0.0..=1.0).contains(s))
            .ok_or("the share must be a number in 0..=1")?;
        Ok((ratio, share))
    }

    /// One ratio's map for the pilot, `RATIO=FILE` (`sim hri-map`'s map.csv; `actor --pilot-map`,
    /// the learner's `pilot.maps`): the ratio and the file's path; the error says what is wrong.
    pub fn parse_map_spec(spec: &str) -> Result<(Ratio, &str), String> {
        let (ratio, path) = spec
            .split_once('=')
            .ok_or("use RATIO=FILE, e.g. 2:1=docs/hri/2-1/map.csv")?;
        let ratio: Ratio = ratio.parse().map_err(|e| format!("{e}"))?;
        Ok((ratio, path))
    }

    /// The move from the grid position (x, y) in metres (off the grid: its nearest cell's, as
    /// the scores are read).
    pub fn action(&self, x: f32, y: f32) -> Action {
        self.moves[cell_index(x, y)]
    }

    /// Per cell (index `gx * HEIGHT + gy`), how many moves the pilot makes from there until it
    /// stands on one of its pair's cells (0 on the pair).
    fn moves_to_pair(&self) -> Vec<u32> {
        let pair: Vec<usize> = self.pair.iter().map(|&(x, y)| cell_index(x, y)).collect();
        cells()
            .map(|(mut gx, mut gy)| {
                let mut n = 0;
                // Every route ends on the pair (Dijkstra from it), within the grid's cells.
                while !pair.contains(&index(gx, gy)) && n < WIDTH * HEIGHT {
                    let (dx, dy) = self.moves[index(gx, gy)].delta();
                    (gx, gy) = (gx + dx, gy + dy);
                    n += 1;
                }
                n as u32
            })
            .collect()
    }
}

fn cells() -> impl Iterator<Item = (i32, i32)> {
    (0..WIDTH).flat_map(|gx| (0..HEIGHT).map(move |gy| (gx, gy)))
}

fn index(gx: i32, gy: i32) -> usize {
    (gx * HEIGHT + gy) as usize
}

fn metres((gx, gy): (i32, i32)) -> (f32, f32) {
    (grid_pos(gx), grid_pos(gy))
}

/// The move from `from` to its neighbour `to`.
fn toward(from: (i32, i32), to: (i32, i32)) -> Action {
    let delta = (to.0 - from.0, to.1 - from.1);
    Action::ALL
        .into_iter()
        .find(|a| a.delta() == delta)
        .unwrap_or(Action::Up)
}

/// Dijkstra from the goals backwards: for each cell, the first move of a cheapest path to a
/// goal, where a path costs the sum of `step_cost` over the cells it enters.
fn route_to(goals: &[(i32, i32)], step_cost: impl Fn(usize) -> f64) -> Vec<Action> {
    #[derive(PartialEq)]
    struct Entry(f64, (i32, i32));
    impl Eq for Entry {}
    impl Ord for Entry {
        fn cmp(&self, other: &Self) -> Ordering {
            other
                .0
                .total_cmp(&self.0)
                .then_with(|| other.1.cmp(&self.1))
        }
    }
    impl PartialOrd for Entry {
        fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
            Some(self.cmp(other))
        }
    }
    let n = (WIDTH * HEIGHT) as usize;
    let mut cost = vec![f64::INFINITY; n];
    let mut moves = vec![Action::Up; n];
    let mut heap = BinaryHeap::new();
    for &g in goals {
        cost[index(g.0, g.1)] = 0.0;
        heap.push(Entry(0.0, g));
    }
    while let Some(Entry(c, (gx, gy))) = heap.pop() {
        if c > cost[index(gx, gy)] {
            continue;
        }
        // A neighbour that moves here pays for entering this cell.
        let enter = step_cost(index(gx, gy));
        for a in Action::ALL {
            let (dx, dy) = a.delta();
            let (px, py) = (gx - dx, gy - dy);
            if !(0..WIDTH).contains(&px) || !(0..HEIGHT).contains(&py) {
                continue;
            }
            let through = c + enter;
            if through < cost[index(px, py)] {
                cost[index(px, py)] = through;
                moves[index(px, py)] = a;
                heap.push(Entry(through, (px, py)));
            }
        }
    }
    moves
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_share_spec_is_read_or_refused_with_why() {
        assert_eq!(
            Pilot::parse_share("2:1=0.75"),
            Ok(("2:1".parse().unwrap(), 0.75))
        );
        assert!(
            Pilot::parse_share("2:1")
                .unwrap_err()
                .contains("RATIO=SHARE")
        );
        assert!(Pilot::parse_share("2:1=1.5").unwrap_err().contains("0..=1"));
        assert!(Pilot::parse_share("2:1=x").unwrap_err().contains("0..=1"));
        assert!(Pilot::parse_share("9:x=0.5").unwrap_err().contains("9:x"));
        let untrained = Pilot::parse_share("3:7=0.5").unwrap_err();
        assert!(untrained.contains("not a training ratio"), "{untrained}");
        assert!(untrained.contains("1:11"), "{untrained}");
    }

    #[test]
    fn a_map_spec_is_read_or_refused_with_why() {
        assert_eq!(
            Pilot::parse_map_spec("2:1=docs/hri/2-1/map.csv"),
            Ok(("2:1".parse().unwrap(), "docs/hri/2-1/map.csv"))
        );
        let no_file = Pilot::parse_map_spec("docs/hri/2-1/map.csv").unwrap_err();
        assert!(no_file.contains("RATIO=FILE"), "{no_file}");
        let bad_ratio = Pilot::parse_map_spec("two=map.csv").unwrap_err();
        assert!(bad_ratio.contains("two"), "{bad_ratio}");
    }

    /// Follows the pilot from (x, y) for `steps` moves; the cells visited, in grid units.
    fn drive(pilot: &Pilot, (mut gx, mut gy): (i32, i32), steps: usize) -> Vec<(i32, i32)> {
        let mut seen = Vec::new();
        for _ in 0..steps {
            let (dx, dy) = pilot.action(grid_pos(gx), grid_pos(gy)).delta();
            gx = (gx + dx).clamp(0, GRID_MAX_X);
            gy = (gy + dy).clamp(0, GRID_MAX_Y);
            seen.push((gx, gy));
        }
        seen
    }

    fn grid(score: impl Fn(i32, i32) -> f64) -> Vec<(f32, f32, f64)> {
        cells()
            .map(|(gx, gy)| (grid_pos(gx), grid_pos(gy), score(gx, gy)))
            .collect()
    }

    #[test]
    fn the_pilot_reaches_the_best_pair_and_moves_between_its_cells() {
        // A peak at (10, 20) with its best neighbour (11, 20).
        let scores = grid(|gx, gy| {
            -f64::from((gx - 10).pow(2) + (gy - 20).pow(2))
                + if gx == 11 && gy == 20 { 50.0 } else { 0.0 }
        });
        let pilot = Pilot::new(&scores).unwrap();
        assert_eq!(pilot.pair, [(2.0, 4.0), (2.2, 4.0)]);
        for start in [(0, 0), (20, 40), (0, 40), (17, 3)] {
            let path = drive(&pilot, start, 100);
            let shortest = (start.0 - 10).abs().min((start.0 - 11).abs()) + (start.1 - 20).abs();
            let arrived = path
                .iter()
                .position(|&c| c == (10, 20) || c == (11, 20))
                .unwrap();
            assert_eq!(arrived + 1, shortest as usize, "from {start:?}: {path:?}");
            // Then back and forth between the pair, nowhere else.
            for w in path[arrived..].windows(2) {
                assert!(
                    matches!(w, [(10, 20), (11, 20)] | [(11, 20), (10, 20)]),
                    "{w:?}"
                );
            }
        }
    }

    #[test]
    fn on_a_coarse_map_the_pair_holds_the_measured_best_cell() {
        // Measured every fourth cell each way (0.8 m), best at (12, 16) = (2.4, 3.2): its block
        // of filled cells ties, and the pair must not be two filled cells of it.
        let coarse: Vec<(f32, f32, f64)> = grid(|gx, gy| {
            if (gx, gy) == (12, 16) {
                100.0
            } else {
                -f64::from((gx - 12).abs() + (gy - 16).abs())
            }
        })
        .into_iter()
        .filter(|&(x, y, _)| {
            let (gx, gy) = grid_cell(x, y).unwrap();
            gx % 4 == 0 && gy % 4 == 0
        })
        .collect();
        let pilot = Pilot::new(&coarse).unwrap();
        assert!(pilot.pair.contains(&(2.4, 3.2)), "{:?}", pilot.pair);
        assert_eq!(pilot.pair, [(2.2, 3.2), (2.4, 3.2)], "the first such pair");
        // A fully measured map keeps the best pair by its scores alone.
        let full = grid(|gx, gy| if (gx, gy) == (12, 16) { 100.0 } else { 0.0 });
        assert_eq!(Pilot::new(&full).unwrap().pair, [(2.2, 3.2), (2.4, 3.2)]);
    }

    #[test]
    fn the_committed_maps_pilots_hold_their_measured_best_cells() {
        let pair = |text: &str| {
            let rows = crate::HriRow::parse_map(text).unwrap();
            let scores: Vec<(f32, f32, f64)> = rows
                .iter()
                .filter_map(|r| r.position().map(|(x, y)| (x, y, r.mean)))
                .collect();
            Pilot::new(&scores).unwrap().pair
        };
        // Full maps: their best pair of measured cells.
        let two_to_one = include_str!("../../docs/hri/2-1/map.csv");
        assert_eq!(pair(two_to_one), [(2.6, 3.2), (2.8, 3.2)]);
        // Stride 4, best measured at (2.4, 3.2): the first tying pair was (2.2, 3.0)-(2.4, 3.0).
        for coarse in [
            include_str!("../../docs/hri/1-1-stride4/map.csv"),
            include_str!("../../docs/hri/1-2-stride4/map.csv"),
        ] {
            assert_eq!(pair(coarse), [(2.2, 3.2), (2.4, 3.2)]);
        }
    }

    #[test]
    fn the_route_value_sums_the_discounted_scores_of_the_cells_entered() {
        // Only the pair (10, 20)-(11, 20) scores, 1 each: from the pair every move enters a pair
        // cell, 1 / (1 − γ); k moves away from the pair the first k − 1 moves score nothing.
        let gamma = 0.9;
        let scores = grid(|gx, gy| f64::from(u8::from(gy == 20 && (gx == 10 || gx == 11))));
        let value = CellScores::new(&scores).unwrap().along_pilot_route(gamma);
        let on_pair = 1.0 / (1.0 - gamma);
        let close = |a: f64, b: f64| (a - b).abs() < 1e-6 * b.abs().max(1.0);
        assert!(close(value.at(2.0, 4.0), on_pair), "{}", value.at(2.0, 4.0));
        for k in [1, 3, 12] {
            let v = value.at(grid_pos(10), grid_pos(20 - k));
            assert!(close(v, gamma.powi(k - 1) * on_pair), "{k} away: {v}");
        }
        assert!(close(value.at(0.0, 0.0), gamma.powi(10 + 20 - 1) * on_pair));
    }

    #[test]
    fn the_shaping_potential_names_its_worth_and_reads_back() {
        for (worth, _) in ShapingPotential::NAMED {
            assert_eq!(worth.to_string().parse::<ShapingPotential>(), Ok(worth));
        }
        let e = "path".parse::<ShapingPotential>().unwrap_err();
        assert!(
            e.contains("\"path\"") && e.contains("cell, route or moves"),
            "{e}"
        );
        // Staying on a cell is worth its score over 1 − γ; the route, what the route gives.
        let scores = CellScores::new(&grid(|gx, gy| f64::from(gx + gy))).unwrap();
        let cell = scores.potential(ShapingPotential::Cell, 0.75);
        assert_eq!(cell.at(2.0, 4.0), scores.at(2.0, 4.0) * 4.0);
        let route = scores.potential(ShapingPotential::Route, 0.75);
        assert_eq!(route, scores.along_pilot_route(0.75));
    }

    #[test]
    fn a_ratio_potential_is_read_or_refused_with_why() {
        assert_eq!(
            ShapingPotential::parse_for_ratio("1:3=route"),
            Ok(("1:3".parse().unwrap(), ShapingPotential::Route))
        );
        let no_eq = ShapingPotential::parse_for_ratio("route").unwrap_err();
        assert!(no_eq.contains("RATIO=POTENTIAL"), "{no_eq}");
        let bad_name = ShapingPotential::parse_for_ratio("1:3=path").unwrap_err();
        assert!(
            bad_name.contains("\"path\" is not a shaping potential"),
            "{bad_name}"
        );
        assert!(
            ShapingPotential::parse_for_ratio("9:x=moves")
                .unwrap_err()
                .contains("9:x")
        );
    }

    #[test]
    fn the_moves_potential_counts_the_pilots_moves_to_the_pair_at_the_best_score() {
        // The pair (10, 20)-(11, 20) scores 2, every other cell 0 or less: Φ is 0 on the pair
        // and −2 per move the pilot needs to reach it, so each move along its route gains 2 γ
        // plus what the discount takes from the potential's level.
        let scores = grid(|gx, gy| match (gx, gy) {
            (10 | 11, 20) => 2.0,
            (0, _) => -5.0,
            _ => 0.0,
        });
        let cells = CellScores::new(&scores).unwrap();
        let moves = cells.potential(ShapingPotential::Moves, 0.9);
        let pilot = Pilot::new(&scores).unwrap();
        let at = |(gx, gy): (i32, i32)| moves.at(grid_pos(gx), grid_pos(gy));
        assert_eq!((at((10, 20)), at((11, 20))), (0.0, 0.0));
        assert_eq!(at((10, 17)), -6.0);
        let path = drive(&pilot, (3, 2), 40);
        let mut previous = (3, 2);
        for &c in path.iter().take_while(|&&c| at(c) < 0.0) {
            assert_eq!(at(c), at(previous) + 2.0, "{previous:?} → {c:?}");
            previous = c;
        }
        assert_eq!(at((3, 2)), -2.0 * f64::from(7 + 18));
        // A map where no cell gains has no pull.
        let flat = CellScores::new(&grid(|_, _| -1.0)).unwrap();
        let none = flat.potential(ShapingPotential::Moves, 0.9);
        assert_eq!(none.at(0.0, 0.0), 0.0);
    }

    #[test]
    fn the_route_value_rises_across_a_valley_where_the_cell_scores_fall() {
        // A plateau at y ≤ 5 (score 1) and the best pair at y = 30 (score 3), with a valley
        // (score −1) between: each cell's own score falls from the plateau into the valley, the
        // route's value rises at every move along the pilot's route.
        let scores = grid(|gx, gy| match gy {
            ..=5 => 1.0,
            30 if gx == 10 || gx == 11 => 3.0,
            _ => -1.0,
        });
        let cell = CellScores::new(&scores).unwrap();
        let value = cell.along_pilot_route(0.99);
        let pilot = Pilot::new(&scores).unwrap();
        let path = drive(&pilot, (10, 2), 40);
        assert!(
            path.contains(&(10, 30)) || path.contains(&(11, 30)),
            "{path:?}"
        );
        let at = |(gx, gy): (i32, i32)| (grid_pos(gx), grid_pos(gy));
        let mut previous = (10, 2);
        for &c in path.iter().take_while(|&&(_, gy)| gy < 30) {
            let (a, b) = (at(previous), at(c));
            assert!(
                value.at(b.0, b.1) > value.at(a.0, a.1),
                "{previous:?} → {c:?}"
            );
            previous = c;
        }
        let (plateau, valley) = (at((10, 5)), at((10, 6)));
        assert!(cell.at(valley.0, valley.1) < cell.at(plateau.0, plateau.1));
    }

    #[test]
    fn the_pilot_goes_round_a_costly_region() {
        // Best pair at the bottom; a wall of very low scores across the middle, open at x = 0.
        let scores = grid(|gx, gy| match (gx, gy) {
            (10, 2) | (11, 2) => 10.0,
            (1.., 20) => -1000.0,
            _ => 0.0,
        });
        let pilot = Pilot::new(&scores).unwrap();
        let path = drive(&pilot, (10, 38), 200);
        assert!(path.iter().all(|&(gx, gy)| gy != 20 || gx == 0), "{path:?}");
        assert!(path.contains(&(10, 2)) || path.contains(&(11, 2)));
    }

    #[test]
    fn off_the_grid_the_pilot_moves_as_from_the_nearest_cell() {
        let scores = grid(|gx, gy| -f64::from((gx - 10).pow(2) + (gy - 20).pow(2)));
        let pilot = Pilot::new(&scores).unwrap();
        // Between cells: the nearest one's move (towards the peak, down and left from there),
        // not the corner's (up or right).
        assert_eq!(pilot.action(3.01, 5.99), pilot.action(3.0, 6.0));
        assert_ne!(pilot.action(3.01, 5.99), pilot.action(0.0, 0.0));
        // Outside the workspace: its nearest edge cell's.
        assert_eq!(
            pilot.action(-1.0, 9.0),
            pilot.action(0.0, grid_pos(GRID_MAX_Y))
        );
    }

    /// The scores of a 0.4 m map: the cells with even grid indices.
    fn even_cells(scores: Vec<(f32, f32, f64)>) -> Vec<(f32, f32, f64)> {
        scores
            .into_iter()
            .filter(|&(x, y, _)| {
                let (gx, gy) = grid_cell(x, y).unwrap();
                gx % 2 == 0 && gy % 2 == 0
            })
            .collect()
    }

    #[test]
    fn cell_scores_fill_the_grid_from_the_nearest_mapped_cell() {
        // Mapped on even cells only; a cell between two mapped ones takes the first's score.
        let scores = even_cells(grid(|gx, gy| f64::from(gx * 100 + gy)));
        let filled = CellScores::new(&scores).unwrap();
        assert_eq!(filled.at(0.8, 1.2), 406.0);
        assert_eq!(filled.at(0.8, 1.0), 404.0);
        // Off the grid: the nearest edge cell.
        assert_eq!(filled.at(-1.0, 1.2), filled.at(0.0, 1.2));
        assert_eq!(
            filled.at(99.0, 99.0),
            filled.at(grid_pos(GRID_MAX_X), grid_pos(GRID_MAX_Y))
        );
        assert!(CellScores::new(&[]).is_none());
    }

    #[test]
    fn cells_a_coarse_map_leaves_out_take_the_nearest_mapped_score() {
        // A 0.4 m map (even cells only) whose best cell is (4, 6): the pair is it and a
        // neighbour that inherits its score.
        let scores = even_cells(grid(|gx, gy| if (gx, gy) == (4, 6) { 5.0 } else { 0.0 }));
        let pilot = Pilot::new(&scores).unwrap();
        assert!(pilot.pair.contains(&(0.8, 1.2)), "{:?}", pilot.pair);
        assert!(Pilot::new(&[]).is_none());
    }
}
