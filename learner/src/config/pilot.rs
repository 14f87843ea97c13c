//! The pilot's demonstrations in the actors `learner serve` starts.

use serde::{Deserialize, Serialize};

use pedreg_sim::{Pilot, Ratio, ShapingPotential};

use super::bad;
use crate::LearnerError;

/// Demonstrations in the actors `learner serve` starts: a share of their episodes is driven by
/// the pilot, which follows the HRI map of the episode's ratio to its best cells (`actor
/// --pilot-share`, `--pilot-map`; `docs/learner.md`). Off at share 0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PilotConfig {
    /// Share of the episodes the pilot drives (0..=1).
    pub share: f64,
    /// The pilot's maps, `RATIO=FILE` (`sim hri-map`'s map.csv): the training ratios'.
    pub maps: Vec<String>,
    /// Other shares for some ratios, `RATIO=SHARE` (`actor --pilot-ratio-share`); each ratio
    /// needs a map. Empty: `share` for every ratio.
    pub ratio_shares: Vec<String>,
    /// ε of the pilot's episodes (0..=1; `actor --pilot-epsilon`). Unset: the actors' schedule,
    /// whose first 250 episodes are all random, the pilot's too.
    pub epsilon: Option<f64>,
    /// Scale β of the reward shaping by these maps in every episode (`actor --shaping`; 0: none):
    /// each move's reward gains γ Φ(after) − Φ(before), Φ = β × the map's per-second gain at the
    /// robot's cell / (1 − γ), with the learner's γ. It leaves the best policy as it was
    /// (potential-based) and needs `train.bootstrap_at_time_limit`.
    pub shaping: f64,
    /// The ratios shaped, e.g. `["5:1", "1:11"]` (`actor --shaping-ratio`; each needs a map).
    /// Empty: every ratio with a map.
    pub shaping_ratios: Vec<String>,
    /// What Φ is worth before β (`actor --shaping-potential`): `"cell"`, staying on the cell;
    /// `"route"`, driving the pilot's route from the cell to the map's best cells; `"moves"`,
    /// minus the pilot's moves from the cell to those cells, each worth the map's best gain.
    pub shaping_potential: ShapingPotential,
    /// Other potentials for some ratios, `RATIO=POTENTIAL`, e.g. `["1:3=route"]` (`actor
    /// --shaping-potential-ratio`; each a ratio with a map, and shaped). Empty:
    /// `shaping_potential` for every ratio.
    pub shaping_potential_ratios: Vec<String>,
}

impl Default for PilotConfig {
    fn default() -> Self {
        let map = crate::evaluation::committed_map;
        Self {
            share: 0.0,
            maps: vec![
                map("5:1", "5-1"),
                map("2:1", "2-1"),
                map("1:1", "1-1-stride4"),
                map("1:2", "1-2-stride4"),
                map("1:3", "1-3"),
                map("1:11", "1-11-stride2"),
            ],
            ratio_shares: Vec::new(),
            epsilon: None,
            shaping: 0.0,
            shaping_ratios: Vec::new(),
            shaping_potential: ShapingPotential::Cell,
            shaping_potential_ratios: Vec::new(),
        }
    }
}

impl PilotConfig {
    /// Whether the pilot drives any episode: a share above 0, for every ratio or for one.
    pub(crate) fn is_on(&self) -> bool {
        self.share > 0.0
            || self
                .ratio_shares
                .iter()
                .filter_map(|spec| Pilot::parse_share(spec).ok())
                .any(|(_, share)| share > 0.0)
    }

    /// The flags that turn the pilot and the shaping (by the learner's `gamma`) on in the actors
    /// `learner serve` starts. Empty when every share and the shaping are 0, or when a map is
    /// missing (the run goes on without them and says so once, as the evaluation does without
    /// its maps).
    pub(crate) fn actor_args(&self, gamma: f64) -> Vec<String> {
        if !self.is_on() && self.shaping == 0.0 {
            return Vec::new();
        }
        let missing = crate::evaluation::missing_maps(&self.maps);
        if !missing.is_empty() {
            tracing::warn!(
                "no pilot demonstrations and no shaping: pilot.maps names no such file: {} (run from the project's root or give other maps; pilot.share = 0 with pilot.ratio_shares = [] and pilot.shaping = 0 silences this)",
                missing.join(", ")
            );
            return Vec::new();
        }
        let mut args = vec![format!("--pilot-share={}", self.share)];
        if self.shaping > 0.0 {
            args.push(format!("--shaping={}", self.shaping));
            args.push(format!("--shaping-gamma={gamma}"));
            args.extend(
                self.shaping_ratios
                    .iter()
                    .map(|r| format!("--shaping-ratio={r}")),
            );
            if self.shaping_potential != ShapingPotential::Cell {
                args.push(format!("--shaping-potential={}", self.shaping_potential));
            }
            args.extend(
                self.shaping_potential_ratios
                    .iter()
                    .map(|p| format!("--shaping-potential-ratio={p}")),
            );
        }
        args.extend(self.maps.iter().map(|m| format!("--pilot-map={m}")));
        args.extend(
            self.ratio_shares
                .iter()
                .map(|s| format!("--pilot-ratio-share={s}")),
        );
        if let Some(e) = self.epsilon {
            args.push(format!("--pilot-epsilon={e}"));
        }
        args
    }

    pub(super) fn validate(&self) -> Result<(), LearnerError> {
        if !(0.0..=1.0).contains(&self.share) {
            return bad("pilot.share", self.share, "in 0..=1");
        }
        if let Some(e) = self.epsilon
            && !(0.0..=1.0).contains(&e)
        {
            return bad("pilot.epsilon", e, "in 0..=1 (unset: the actors' schedule)");
        }
        let mut mapped = Vec::with_capacity(self.maps.len());
        for spec in &self.maps {
            let Ok((ratio, _)) = Pilot::parse_map_spec(spec) else {
                return bad(
                    "pilot.maps",
                    format!("{spec:?}"),
                    "RATIO=FILE, e.g. 2:1=docs/hri/2-1/map.csv",
                );
            };
            mapped.push(ratio);
        }
        for spec in &self.ratio_shares {
            let (ratio, _) = match Pilot::parse_share(spec) {
                Ok(parsed) => parsed,
                Err(why) => {
                    return bad(
                        "pilot.ratio_shares",
                        format!("{spec:?}"),
                        &format!("RATIO=SHARE, e.g. 2:1=0.75 ({why})"),
                    );
                }
            };
            if !mapped.contains(&ratio) {
                return bad(
                    "pilot.ratio_shares",
                    format!("{spec:?}"),
                    "a ratio that pilot.maps names (RATIO=FILE)",
                );
            }
        }
        if !(self.shaping.is_finite() && (0.0..=100.0).contains(&self.shaping)) {
            return bad("pilot.shaping", self.shaping, "in 0..=100 (0: no shaping)");
        }
        for spec in &self.shaping_ratios {
            if !spec.parse::<Ratio>().is_ok_and(|r| mapped.contains(&r)) {
                return bad(
                    "pilot.shaping_ratios",
                    format!("{spec:?}"),
                    "a ratio that pilot.maps names (RATIO=FILE), e.g. 5:1",
                );
            }
        }
        if self.shaping == 0.0 && !self.shaping_ratios.is_empty() {
            return bad(
                "pilot.shaping_ratios",
                format!("{:?}", self.shaping_ratios),
                "empty while pilot.shaping is 0 (it shapes nothing)",
            );
        }
        if self.shaping == 0.0 && self.shaping_potential != ShapingPotential::Cell {
            return bad(
                "pilot.shaping_potential",
                self.shaping_potential.to_string(),
                "\"cell\" (the default) while pilot.shaping is 0 (it shapes nothing)",
            );
        }
        for spec in &self.shaping_potential_ratios {
            let shaped = |r: &Ratio| {
                mapped.contains(r)
                    && (self.shaping_ratios.is_empty()
                        || self.shaping_ratios.iter().any(|s| s.parse() == Ok(*r)))
            };
            match ShapingPotential::parse_for_ratio(spec) {
                Err(why) => {
                    return bad(
                        "pilot.shaping_potential_ratios",
                        format!("{spec:?}"),
                        &format!("RATIO=POTENTIAL, e.g. 1:3=route ({why})"),
                    );
                }
                Ok((ratio, _)) if !shaped(&ratio) => {
                    return bad(
                        "pilot.shaping_potential_ratios",
                        format!("{spec:?}"),
                        "a ratio that pilot.maps names and pilot.shaping_ratios (when set) shapes",
                    );
                }
                Ok(_) => {}
            }
        }
        if self.shaping == 0.0 && !self.shaping_potential_ratios.is_empty() {
            return bad(
                "pilot.shaping_potential_ratios",
                format!("{:?}", self.shaping_potential_ratios),
                "empty while pilot.shaping is 0 (it shapes nothing)",
            );
        }
        if (self.is_on() || self.shaping > 0.0) && self.maps.is_empty() {
            return bad(
                "pilot.maps",
                "[]",
                "at least one RATIO=FILE when a pilot share or pilot.shaping is above 0",
            );
        }
        Ok(())
    }
}
