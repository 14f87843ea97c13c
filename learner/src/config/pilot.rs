//! The pilot's demonstrations in the actors `learner serve` starts.

use serde::{Deserialize, Serialize};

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
    /// ε of the pilot's episodes (0..=1; `actor --pilot-epsilon`). Unset: the actors' schedule,
    /// whose first 250 episodes are all random, the pilot's too.
    pub epsilon: Option<f64>,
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
            epsilon: None,
        }
    }
}

impl PilotConfig {
    /// The flags that turn the pilot on in the actors `learner serve` starts. Empty when the
    /// share is 0, or when a map is missing (the run goes on without demonstrations and says so once,
    /// as the evaluation does without its maps).
    pub(crate) fn actor_args(&self) -> Vec<String> {
        if self.share == 0.0 {
            return Vec::new();
        }
        let missing = crate::evaluation::missing_maps(&self.maps);
        if !missing.is_empty() {
            tracing::warn!(
                "no pilot demonstrations: pilot.maps names no such file: {} (run from the project's root or give other maps; pilot.share = 0 silences this)",
                missing.join(", ")
            );
            return Vec::new();
        }
        let mut args = vec![format!("--pilot-share={}", self.share)];
        args.extend(self.maps.iter().map(|m| format!("--pilot-map={m}")));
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
        for spec in &self.maps {
            let ratio = spec
                .split_once('=')
                .map(|(r, _)| r.parse::<pedreg_sim::Ratio>());
            if !matches!(ratio, Some(Ok(_))) {
                return bad(
                    "pilot.maps",
                    format!("{spec:?}"),
                    "RATIO=FILE, e.g. 2:1=docs/hri/2-1/map.csv",
                );
            }
        }
        if self.share > 0.0 && self.maps.is_empty() {
            return bad(
                "pilot.maps",
                "[]",
                "at least one RATIO=FILE when pilot.share > 0",
            );
        }
        Ok(())
    }
}
