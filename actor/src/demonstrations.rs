//! Demonstrations: a share of the episodes is driven by the pilot ([`pedreg_sim::Pilot`]), which
//! follows the HRI map of the episode's ratio to its best cells, so that the replay holds the
//! detours a greedy policy would rarely find (`actor --pilot-share F --pilot-map RATIO=FILE`).
//! The actor's ε still applies (or the pilot's own, `--pilot-epsilon`): with its probability a
//! move is random, so the demonstrations stray and recover. Their transitions train as any
//! others and are marked `demonstration` where the pilot chose the move (the learner's margin
//! loss uses them); their reports say `piloted`.

use pedreg_sim::{Action, HriRow, Pilot, Ratio, Scenario};
use rand::Rng;
use std::collections::HashMap;

/// The pilots of the ratios that have a map, and how often an episode is theirs.
#[derive(Debug, Clone)]
pub struct Demonstrations {
    share: f64,
    /// Ratios whose share is not `share` (`--pilot-ratio-share`).
    ratio_shares: HashMap<Ratio, f64>,
    pilots: HashMap<Ratio, Pilot>,
    /// ε of the pilot's episodes; `None`: the exploration schedule's.
    epsilon: Option<f32>,
}

impl Demonstrations {
    /// `share` of the episodes (0..=1) of each ratio in `maps` (`RATIO=FILE` of `sim hri-map`)
    /// are the pilot's.
    pub fn load(share: f64, maps: &[String]) -> Result<Self, String> {
        if !(0.0..=1.0).contains(&share) {
            return Err(format!("--pilot-share {share} is out of range: use 0..=1"));
        }
        let mut pilots = HashMap::new();
        for spec in maps {
            let (ratio, path) =
                Pilot::parse_map_spec(spec).map_err(|e| format!("--pilot-map {spec:?}: {e}"))?;
            let text = std::fs::read_to_string(path)
                .map_err(|e| format!("--pilot-map {spec:?}: cannot read {path}: {e}"))?;
            let pilot = pilot_of(&text).map_err(|e| format!("--pilot-map {spec:?}: {e}"))?;
            pilots.insert(ratio, pilot);
        }
        if share > 0.0 && pilots.is_empty() {
            return Err("--pilot-share needs at least one --pilot-map RATIO=FILE".into());
        }
        Ok(Self {
            share,
            ratio_shares: HashMap::new(),
            pilots,
            epsilon: None,
        })
    }

    /// Other shares for some ratios, `RATIO=SHARE` (0..=1), each ratio one with a map.
    pub fn with_ratio_shares(mut self, specs: &[String]) -> Result<Self, String> {
        for spec in specs {
            let bad = |why: &str| format!("--pilot-ratio-share {spec:?}: {why}");
            let (ratio, share) = Pilot::parse_share(spec).map_err(|e| bad(&e))?;
            if !self.pilots.contains_key(&ratio) {
                return Err(bad("that ratio has no --pilot-map: give it one"));
            }
            self.ratio_shares.insert(ratio, share);
        }
        Ok(self)
    }

    /// The pilot explores with its own ε (0..=1) instead of the schedule's: under the paper's
    /// schedule every move of the fleet's first 250 episodes is random, the pilot's too.
    pub fn with_epsilon(self, epsilon: Option<f32>) -> Result<Self, String> {
        if let Some(e) = epsilon
            && !(0.0..=1.0).contains(&e)
        {
            return Err(format!("--pilot-epsilon {e} is out of range: use 0..=1"));
        }
        Ok(Self { epsilon, ..self })
    }

    /// The ε a piloted episode explores with, where the schedule says `schedule`.
    pub fn epsilon(&self, schedule: f32) -> f32 {
        self.epsilon.unwrap_or(schedule)
    }

    /// Whether an episode of `ratio` is the pilot's, drawn from the episode's own stream.
    pub fn draw(&self, ratio: Ratio, rng: &mut impl Rng) -> bool {
        let share = self.ratio_shares.get(&ratio).copied().unwrap_or(self.share);
        share > 0.0 && self.pilots.contains_key(&ratio) && rng.random_bool(share)
    }

    /// The move at decision `step` of a piloted episode of `scenario` with the robot at (x, y):
    /// the move of the pilot of the ratio at that step (after a switch, the new ratio's), or with
    /// probability `epsilon` a random one; and whether it is the pilot's (a demonstration).
    pub fn action(
        &self,
        scenario: &Scenario,
        step: u32,
        (x, y): (f32, f32),
        epsilon: f32,
        rng: &mut impl Rng,
    ) -> (Action, bool) {
        match self.pilots.get(&scenario.ratio_at(step)) {
            Some(pilot) if rng.random::<f32>() >= epsilon => (pilot.action(x, y), true),
            _ => (Action::ALL[rng.random_range(0..Action::ALL.len())], false),
        }
    }
}

/// The pilot of a map's text.
fn pilot_of(text: &str) -> Result<Pilot, String> {
    let scores: Vec<(f32, f32, f64)> = HriRow::parse_map(text)?
        .iter()
        .filter_map(|row| row.position().map(|(x, y)| (x, y, row.mean)))
        .collect();
    Pilot::new(&scores).ok_or_else(|| "the map has no robot position".into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn map_file(dir: &std::path::Path) -> String {
        // The best pair is (2, 3.2)-(2, 3.4); every other cell is worse.
        map_file_of(dir, "2:1", 10)
    }

    /// A map of `ratio` whose best pair is (gx / 5, 3.2)-(gx / 5, 3.4).
    fn map_file_of(dir: &std::path::Path, ratio: &str, best_gx: i32) -> String {
        let mut text = String::from(
            "x,y,runs,mean,sd,raw_mean,values\nnone,none,1,90.000,0.000,90.00,90.00\n",
        );
        for gx in 0..20 {
            for gy in 0..40 {
                let (x, y) = (gx as f32 / 5.0, gy as f32 / 5.0);
                let mean = if gx == best_gx && (gy == 16 || gy == 17) {
                    120.0
                } else {
                    100.0
                };
                text.push_str(&format!("{x},{y},1,{mean:.3},0.000,{mean:.2},{mean:.2}\n"));
            }
        }
        let path = dir.join(format!("{}.csv", ratio.replace(':', "-")));
        std::fs::write(&path, text).unwrap();
        format!("{ratio}={}", path.display())
    }

    #[test]
    fn a_share_of_the_mapped_ratios_episodes_is_piloted_toward_the_best_cells() {
        let dir = tempfile::tempdir().unwrap();
        let demos = Demonstrations::load(0.25, &[map_file(dir.path())]).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let two_one: Ratio = "2:1".parse().unwrap();
        let piloted = (0..4000).filter(|_| demos.draw(two_one, &mut rng)).count();
        assert!((900..1100).contains(&piloted), "{piloted} of 4000");
        assert!(!(0..100).any(|_| demos.draw("1:3".parse().unwrap(), &mut rng)));
        let two_one_only = Scenario::with_ratio(two_one);
        // Greedy, it heads for the pair: from (0, 0) right first or up, never away.
        let (first, piloted) = demos.action(&two_one_only, 0, (0.0, 0.0), 0.0, &mut rng);
        assert!(matches!(first, Action::Right | Action::Up), "{first:?}");
        assert!(piloted);
        assert_eq!(
            demos.action(&two_one_only, 0, (2.0, 3.2), 0.0, &mut rng),
            (Action::Up, true)
        );
        assert_eq!(
            demos.action(&two_one_only, 0, (2.0, 3.4), 0.0, &mut rng),
            (Action::Down, true)
        );
        // With ε = 1 every move is random, and none is a demonstration.
        let moves: Vec<(Action, bool)> = (0..200)
            .map(|_| demos.action(&two_one_only, 0, (2.0, 3.2), 1.0, &mut rng))
            .collect();
        let distinct: std::collections::HashSet<u32> = moves.iter().map(|m| m.0.index()).collect();
        assert_eq!(distinct.len(), 4);
        assert!(moves.iter().all(|&(_, piloted)| !piloted));
        // At ε = 0.5 about half the moves are the pilot's.
        let piloted = (0..1000)
            .filter(|_| demos.action(&two_one_only, 0, (2.0, 3.2), 0.5, &mut rng).1)
            .count();
        assert!((400..600).contains(&piloted), "{piloted} of 1000");
    }

    #[test]
    fn a_ratio_share_overrides_the_share_for_its_ratio_only() {
        let dir = tempfile::tempdir().unwrap();
        let two_one: Ratio = "2:1".parse().unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let count = |demos: &Demonstrations, rng: &mut rand_chacha::ChaCha8Rng| {
            (0..4000).filter(|_| demos.draw(two_one, rng)).count()
        };
        let load = |share: f64, specs: &[&str]| {
            let specs: Vec<String> = specs.iter().map(|s| s.to_string()).collect();
            Demonstrations::load(share, &[map_file(dir.path())])
                .unwrap()
                .with_ratio_shares(&specs)
        };
        let more = load(0.25, &["2:1=0.75"]).unwrap();
        let piloted = count(&more, &mut rng);
        assert!((2900..3100).contains(&piloted), "{piloted} of 4000");
        // Off for the share, on for the ratio; and off for the ratio, on for the share.
        assert_eq!(count(&load(0.0, &["2:1=1"]).unwrap(), &mut rng), 4000);
        assert_eq!(count(&load(1.0, &["2:1=0"]).unwrap(), &mut rng), 0);
        let err = |specs: &[&str]| load(0.5, specs).unwrap_err();
        assert!(err(&["2:1"]).contains("RATIO=SHARE"), "{}", err(&["2:1"]));
        assert!(err(&["2:1=1.5"]).contains("0..=1"));
        assert!(err(&["2:1=x"]).contains("0..=1"));
        assert!(err(&["9:x=0.5"]).contains("9:x"));
        assert!(err(&["1:3=0.5"]).contains("no --pilot-map"));
    }

    #[test]
    fn after_a_switch_the_pilot_follows_the_new_ratios_map() {
        let dir = tempfile::tempdir().unwrap();
        // 5:1's best pair at x = 0.4, 1:11's at x = 3.6: from the middle, left before, right after.
        let maps = [
            map_file_of(dir.path(), "5:1", 2),
            map_file_of(dir.path(), "1:11", 18),
        ];
        let demos = Demonstrations::load(1.0, &maps).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let switched = Scenario {
            switch: Some((300, "1:11".parse().unwrap())),
            ..Scenario::with_ratio("5:1".parse().unwrap())
        };
        let middle = (2.0, 3.2);
        for (step, toward) in [(0, Action::Left), (299, Action::Left), (300, Action::Right)] {
            assert_eq!(
                demos.action(&switched, step, middle, 0.0, &mut rng),
                (toward, true),
                "step {step}"
            );
        }
        // A ratio without a map after the switch: random moves, none a demonstration.
        let unmapped = Scenario {
            switch: Some((300, "2:1".parse().unwrap())),
            ..switched
        };
        assert!((0..50).all(|_| !demos.action(&unmapped, 300, middle, 0.0, &mut rng).1));
    }

    #[test]
    fn bad_pilot_settings_are_refused_with_what_to_do() {
        let dir = tempfile::tempdir().unwrap();
        let err = |share: f64, maps: &[String]| Demonstrations::load(share, maps).unwrap_err();
        assert!(err(1.5, &[]).contains("0..=1"));
        assert!(err(0.2, &[]).contains("--pilot-map"));
        assert!(err(0.2, &["2:1".into()]).contains("RATIO=FILE"));
        assert!(err(0.2, &["9:x=a.csv".into()]).contains("9:x"));
        assert!(err(0.2, &["2:1=/nonexistent/map.csv".into()]).contains("cannot read"));
        let bad = dir.path().join("bad.csv");
        std::fs::write(&bad, "a,b\n1,2\n").unwrap();
        assert!(err(0.2, &[format!("2:1={}", bad.display())]).contains("header"));
        assert!(Demonstrations::load(0.0, &[]).is_ok());
        let own = |e: f32| {
            Demonstrations::load(0.0, &[])
                .unwrap()
                .with_epsilon(Some(e))
        };
        assert!(own(1.5).unwrap_err().contains("--pilot-epsilon"));
        assert_eq!(own(0.05).unwrap().epsilon(1.0), 0.05);
        let scheduled = Demonstrations::load(0.0, &[]).unwrap();
        assert_eq!(scheduled.with_epsilon(None).unwrap().epsilon(0.7), 0.7);
    }
}
