//! Reward shaping by the HRI maps (`actor --shaping β`): each move's reward gains
//! `F = γ Φ(after) − Φ(before)`, where Φ at the robot's cell is β times a discounted worth of the
//! map's gains over no robot, per second: by default that of staying on the cell (its gain over
//! 1 − γ), or that of driving the pilot's route from it to the map's best cells
//! (`--shaping-potential route`), which has no valley between a good plateau and the best
//! cells, where the first potential charges every move across worse cells, or minus the pilot's
//! moves from it to those cells, each worth the map's best gain (`--shaping-potential moves`),
//! whose steps are as large near the route's end as anywhere. Shaping
//! of this form leaves the best policy what it was (Ng, Harada and Russell 1999: over a return
//! the terms telescope to γⁿ Φ(sₙ) − Φ(s₀)), and it credits a move when it is made, where the
//! outflow answers it only tens of seconds later. The learner must bootstrap the time limit
//! (`train.bootstrap_at_time_limit`) and pass its own γ, or the terms do not telescope.

use pedreg_sim::{CellScores, HriRow, Pilot, Ratio, Scenario, ShapingPotential};
use std::collections::HashMap;
use std::path::Path;

/// The potentials of the ratios that have a map.
#[derive(Debug, Clone)]
pub struct Shaping {
    gamma: f64,
    /// Per ratio, Φ of every grid cell.
    potentials: HashMap<Ratio, CellScores>,
}

impl Shaping {
    /// β > 0 (the scale of Φ), the learner's γ in (0, 1), what Φ is worth, other worths for some
    /// ratios (`--shaping-potential-ratio`, each a ratio with a map) and the maps, `RATIO=FILE`
    /// of `sim hri-map` (each with its no-robot row and the `meta.txt` beside it, for the seconds
    /// the map's episodes lasted).
    pub fn load(
        beta: f64,
        gamma: f64,
        worth: ShapingPotential,
        ratio_worths: &[(Ratio, ShapingPotential)],
        maps: &[String],
    ) -> Result<Self, String> {
        if !(beta.is_finite() && beta > 0.0 && beta <= 100.0) {
            return Err(format!(
                "--shaping {beta} is out of range: use 0 (none) or up to 100"
            ));
        }
        if !(gamma > 0.0 && gamma < 1.0) {
            return Err(format!(
                "--shaping-gamma {gamma} is out of range: use the learner's γ, in (0, 1)"
            ));
        }
        if maps.is_empty() {
            return Err("--shaping needs at least one --pilot-map RATIO=FILE".into());
        }
        let mut potentials = HashMap::new();
        for spec in maps {
            let (ratio, path) =
                Pilot::parse_map_spec(spec).map_err(|e| format!("--pilot-map {spec:?}: {e}"))?;
            let gains = gains_of(Path::new(path), beta)
                .map_err(|e| format!("--shaping with --pilot-map {spec:?}: {e}"))?;
            let worth = ratio_worths
                .iter()
                .find(|(r, _)| *r == ratio)
                .map_or(worth, |&(_, w)| w);
            potentials.insert(ratio, gains.potential(worth, gamma));
        }
        if let Some((ratio, _)) = ratio_worths
            .iter()
            .find(|(r, _)| !potentials.contains_key(r))
        {
            return Err(format!(
                "--shaping-potential-ratio {ratio} has no --pilot-map {ratio}=FILE to shape by"
            ));
        }
        Ok(Self { gamma, potentials })
    }

    /// Shapes only these ratios' phases (`--shaping-ratio`, e.g. case 3's 5:1 and 1:11); the
    /// others are left as a ratio without a map. Empty: every mapped ratio.
    pub fn only(mut self, ratios: &[String]) -> Result<Self, String> {
        if ratios.is_empty() {
            return Ok(self);
        }
        let mut kept = HashMap::new();
        for spec in ratios {
            let ratio: Ratio = spec
                .parse()
                .map_err(|e| format!("--shaping-ratio {spec:?}: {e}"))?;
            if kept.contains_key(&ratio) {
                continue; // named twice
            }
            let potential = self.potentials.remove(&ratio).ok_or_else(|| {
                format!("--shaping-ratio {ratio} has no --pilot-map {ratio}=FILE to shape by")
            })?;
            kept.insert(ratio, potential);
        }
        self.potentials = kept;
        Ok(self)
    }

    /// Φ of the robot at (x, y) under `ratio`; 0 for a ratio without a map.
    fn potential(&self, ratio: Ratio, (x, y): (f32, f32)) -> f64 {
        self.potentials.get(&ratio).map_or(0.0, |p| p.at(x, y))
    }

    /// The term added to the reward of decision `step` of `scenario`, which moved the robot from
    /// `before` to `after` (after a switch, Φ is the new ratio's).
    pub fn term(
        &self,
        scenario: &Scenario,
        step: u32,
        before: (f32, f32),
        after: (f32, f32),
    ) -> f32 {
        let next = self.potential(scenario.ratio_at(step + 1), after);
        (self.gamma * next - self.potential(scenario.ratio_at(step), before)) as f32
    }
}

/// Per cell of the map at `path`: `scale` × (the cell's mean outflow − no robot's) / seconds.
fn gains_of(path: &Path, scale: f64) -> Result<CellScores, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let rows = HriRow::parse_map(&text)?;
    let baseline = rows
        .iter()
        .find(|r| r.position().is_none())
        .ok_or("the map has no no-robot row (`none,none`) to measure gains against")?
        .mean;
    let meta = path.with_file_name("meta.txt");
    let seconds = map_seconds(&meta)?;
    let gains: Vec<(f32, f32, f64)> = rows
        .iter()
        .filter_map(|r| {
            r.position()
                .map(|(x, y)| (x, y, scale * (r.mean - baseline) / seconds))
        })
        .collect();
    CellScores::new(&gains).ok_or_else(|| "the map has no robot position".into())
}

/// The `seconds N` line of a map's meta.txt.
fn map_seconds(meta: &Path) -> Result<f64, String> {
    let text = std::fs::read_to_string(meta).map_err(|e| {
        format!(
            "cannot read {} ({e}): shaping needs the map's episode length, which `sim hri-map` writes there",
            meta.display()
        )
    })?;
    HriRow::meta_value(&text, "seconds")
        .and_then(|s| s.parse::<f64>().ok())
        .filter(|s| *s > 0.0)
        .ok_or_else(|| format!("{} has no `seconds N` line with N > 0", meta.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2:1 map in `dir`: no robot 4000 over 400 s, (1, 1) 4400 (+1 person/s), (1, 1.2) 4200,
    /// and every other listed cell 4000.
    fn write_map(dir: &Path, meta: Option<&str>) -> String {
        let mut text =
            String::from("x,y,runs,mean,sd,raw_mean,values\nnone,none,1,4000,0,4000,4000\n");
        for (x, y, v) in [(1.0, 1.0, 4400.0), (1.0, 1.2, 4200.0), (3.0, 3.0, 4000.0)] {
            text += &format!("{x},{y},1,{v},0,{v},{v}\n");
        }
        std::fs::write(dir.join("map.csv"), text).unwrap();
        if let Some(meta) = meta {
            std::fs::write(dir.join("meta.txt"), meta).unwrap();
        }
        format!("2:1={}", dir.join("map.csv").display())
    }

    #[test]
    fn a_move_gains_the_discounted_difference_of_the_cells_potentials() {
        let dir = tempfile::tempdir().unwrap();
        let spec = write_map(dir.path(), Some("ratio 2:1\nseconds 400\nruns 1\n"));
        let shaping = Shaping::load(0.5, 0.9, ShapingPotential::Cell, &[], &[spec]).unwrap();
        // Φ(1, 1) = 0.5 × 1 person/s / (1 − 0.9) = 5; Φ(1, 1.2) = 2.5; Φ far away = 0.
        let scenario = Scenario::with_ratio("2:1".parse().unwrap());
        let up = shaping.term(&scenario, 0, (1.0, 1.2), (1.0, 1.0));
        assert!((up - (0.9 * 5.0 - 2.5) as f32).abs() < 1e-5, "{up}");
        let away = shaping.term(&scenario, 0, (1.0, 1.0), (1.0, 1.2));
        assert!((away - (0.9 * 2.5 - 5.0) as f32).abs() < 1e-5, "{away}");
        // Staying on a cell costs (1 − γ) Φ per second: over an endless stay the terms sum to −Φ,
        // what telescoping says.
        let stay = shaping.term(&scenario, 0, (1.0, 1.0), (1.0, 1.0));
        assert!((stay + 0.5).abs() < 1e-5, "{stay}");
        // A ratio without a map is not shaped.
        let other = Scenario::with_ratio("1:3".parse().unwrap());
        assert_eq!(shaping.term(&other, 0, (1.0, 1.2), (1.0, 1.0)), 0.0);
    }

    #[test]
    fn the_route_potential_is_the_discounted_worth_of_the_pilots_route() {
        let dir = tempfile::tempdir().unwrap();
        let spec = write_map(dir.path(), Some("seconds 400\n"));
        let (beta, gamma) = (0.5, 0.9);
        let load =
            |worth| Shaping::load(beta, gamma, worth, &[], std::slice::from_ref(&spec)).unwrap();
        let (route, cell) = (load(ShapingPotential::Route), load(ShapingPotential::Cell));
        let scenario = Scenario::with_ratio("2:1".parse().unwrap());
        // Staying costs (1 − γ) Φ, so Φ is read back from a stay.
        let phi =
            |s: &Shaping, at: (f32, f32)| f64::from(-s.term(&scenario, 0, at, at)) / (1.0 - gamma);
        // The grid's cells nearest (1, 1) gain +1 person/s, those nearest (3, 3) nothing: the
        // best pair lies among the first, where both potentials are β / (1 − γ).
        let best = beta / (1.0 - gamma);
        assert!((phi(&route, (1.0, 1.0)) - best).abs() < 1e-4);
        assert!((phi(&cell, (1.0, 1.0)) - best).abs() < 1e-4);
        // Far from them a cell's own gain is 0, but its route leads there.
        assert!(phi(&cell, (3.0, 3.0)).abs() < 1e-6);
        let far = phi(&route, (3.0, 3.0));
        assert!(far > 0.01 * best && far < best, "{far}");
        assert!(phi(&route, (2.4, 2.4)) > far, "nearer the pair, more");
    }

    #[test]
    fn the_moves_potential_charges_the_best_gain_per_move_to_the_best_pair() {
        let dir = tempfile::tempdir().unwrap();
        let spec = write_map(dir.path(), Some("seconds 400\n"));
        let shaping = Shaping::load(0.5, 0.9, ShapingPotential::Moves, &[], &[spec]).unwrap();
        let scenario = Scenario::with_ratio("2:1".parse().unwrap());
        let phi = |at: (f32, f32)| f64::from(-shaping.term(&scenario, 0, at, at)) / 0.1;
        // The best gain is +1 person/s, so with β 0.5 each move still to make costs 0.5.
        let (far, nearer) = (phi((3.0, 3.0)), phi((2.4, 2.4)));
        assert!(far < nearer && nearer < 0.0, "{far} {nearer}");
        let moves = far / -0.5;
        assert!(
            (moves - moves.round()).abs() < 1e-4 && moves >= 8.0,
            "{moves}"
        );
    }

    #[test]
    fn a_ratio_named_with_its_own_potential_is_shaped_by_it() {
        let dir = tempfile::tempdir().unwrap();
        let spec = write_map(dir.path(), Some("seconds 400\n"));
        // The same file as 1:3's map too: 1:3 by its moves, 2:1 by its cells.
        let maps = [spec.clone(), spec.replacen("2:1", "1:3", 1)];
        let ratio = |r: &str| r.parse::<Ratio>().unwrap();
        let moves_for_1_3 = [(ratio("1:3"), ShapingPotential::Moves)];
        let shaping =
            Shaping::load(0.5, 0.9, ShapingPotential::Cell, &moves_for_1_3, &maps).unwrap();
        let stay = |r: &str, at| shaping.term(&Scenario::with_ratio(ratio(r)), 0, at, at);
        // Far from the best cells the cell potential is 0 and the moves potential below it.
        assert_eq!(stay("2:1", (3.0, 3.0)), 0.0);
        assert!(
            stay("1:3", (3.0, 3.0)) > 0.0,
            "a negative Φ gains by staying"
        );
        assert!(
            (stay("2:1", (1.0, 1.0)) + 0.5).abs() < 1e-5,
            "Φ 5 on the best cells"
        );
        // 1:3's Φ is what the moves potential for every ratio gives it.
        let all_moves = Shaping::load(0.5, 0.9, ShapingPotential::Moves, &[], &maps).unwrap();
        let one_to_three = Scenario::with_ratio(ratio("1:3"));
        for at in [(3.0, 3.0), (2.4, 2.4), (1.0, 1.0)] {
            let moves = all_moves.term(&one_to_three, 0, at, at);
            assert_eq!(stay("1:3", at), moves, "{at:?}");
        }
        let unmapped = [(ratio("5:1"), ShapingPotential::Route)];
        let e = Shaping::load(0.5, 0.9, ShapingPotential::Cell, &unmapped, &maps).unwrap_err();
        assert!(
            e.contains("--shaping-potential-ratio 5:1") && e.contains("--pilot-map 5:1=FILE"),
            "{e}"
        );
    }

    #[test]
    fn after_a_switch_the_new_ratios_potential_applies() {
        let dir = tempfile::tempdir().unwrap();
        let spec = write_map(dir.path(), Some("seconds 400\n"));
        let shaping = Shaping::load(1.0, 0.5, ShapingPotential::Cell, &[], &[spec]).unwrap();
        let scenario = Scenario {
            switch: Some((10, "1:3".parse().unwrap())),
            ..Scenario::with_ratio("2:1".parse().unwrap())
        };
        // Decision 9 ends in the 1:3 phase, which has no map: the 2:1 potential (2) is given up.
        let last = shaping.term(&scenario, 9, (1.0, 1.0), (1.0, 1.0));
        assert!((last + 2.0).abs() < 1e-6, "{last}");
        assert_eq!(shaping.term(&scenario, 10, (1.0, 1.0), (1.0, 1.0)), 0.0);
    }

    #[test]
    fn only_the_named_ratios_are_shaped() {
        let dir = tempfile::tempdir().unwrap();
        let spec = write_map(dir.path(), Some("seconds 400\n"));
        // The same file as 1:3's map too.
        let maps = [spec.clone(), spec.replacen("2:1", "1:3", 1)];
        let shaped = |only: &[&str]| {
            let only: Vec<String> = only.iter().map(|r| r.to_string()).collect();
            Shaping::load(1.0, 0.5, ShapingPotential::Cell, &[], &maps[..1])
                .unwrap()
                .only(&only)
        };
        // Φ(1, 1) = 1 / (1 − 0.5) = 2: staying there gains 0.5 × 2 − 2.
        let stay = |s: &Shaping, ratio: &str| {
            let scenario = Scenario::with_ratio(ratio.parse().unwrap());
            s.term(&scenario, 0, (1.0, 1.0), (1.0, 1.0))
        };
        assert_eq!(stay(&shaped(&[]).unwrap(), "2:1"), -1.0);
        assert_eq!(stay(&shaped(&["2:1", "2:1"]).unwrap(), "2:1"), -1.0);
        let both = Shaping::load(1.0, 0.5, ShapingPotential::Cell, &[], &maps).unwrap();
        assert_eq!(stay(&both, "1:3"), -1.0);
        let only_2_1 = both.only(&["2:1".into()]).unwrap();
        assert_eq!(stay(&only_2_1, "2:1"), -1.0);
        assert_eq!(stay(&only_2_1, "1:3"), 0.0, "1:3 is not named");
        let e = shaped(&["2:1", "1:3"]).unwrap_err();
        assert!(
            e.contains("--shaping-ratio 1:3") && e.contains("--pilot-map"),
            "{e}"
        );
        assert!(shaped(&["2-1"]).unwrap_err().contains("\"2-1\""));
    }

    #[test]
    fn bad_settings_and_maps_are_refused_with_what_to_do() {
        let dir = tempfile::tempdir().unwrap();
        let spec = write_map(dir.path(), None);
        let refusal = |beta: f64, gamma: f64, maps: &[String]| {
            Shaping::load(beta, gamma, ShapingPotential::Cell, &[], maps).unwrap_err()
        };
        let one = std::slice::from_ref(&spec);
        let e = refusal(1.0, 0.99, one);
        assert!(e.contains("meta.txt") && e.contains("sim hri-map"), "{e}");
        std::fs::write(dir.path().join("meta.txt"), "ratio 2:1\n").unwrap();
        let e = refusal(1.0, 0.99, one);
        assert!(e.contains("seconds N"), "{e}");
        assert!(refusal(0.0, 0.99, one).contains("--shaping 0"));
        assert!(refusal(1.0, 1.0, one).contains("(0, 1)"));
        assert!(refusal(1.0, 0.99, &[]).contains("--pilot-map"));
        std::fs::write(dir.path().join("meta.txt"), "seconds 400\n").unwrap();
        std::fs::write(
            dir.path().join("map.csv"),
            "x,y,runs,mean,sd,raw_mean,values\n1,1,1,4,0,4,4\n",
        )
        .unwrap();
        let e = refusal(1.0, 0.99, one);
        assert!(e.contains("no-robot row"), "{e}");
    }
}
