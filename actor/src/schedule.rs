//! Exploration schedules, the ε-greedy choice and seed derivation: pure functions (given the
//! random stream), so runs are reproducible.

use pedreg_sim::{Action, splitmix64};
use rand::Rng;
use serde::Deserialize;

/// How an actor's ε is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum EpsilonSchedule {
    /// The paper's decay over the fleet's epochs.
    Paper(PaperDecay),
    /// Ape-X's constant ε per actor.
    ApeX(ApeXSpread),
}

/// The paper's: ε = 1 for the first `random_epochs`, then linearly down to `final_epsilon` at
/// `decay_end_epoch`, then constant. Epochs are counted over the whole fleet.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct PaperDecay {
    pub random_epochs: u64,
    pub decay_end_epoch: u64,
    pub final_epsilon: f64,
}

/// Ape-X: a constant ε_i = base^(1 + alpha·i/(N−1)) per actor i of N.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct ApeXSpread {
    pub base: f64,
    pub alpha: f64,
}

impl EpsilonSchedule {
    /// The paper's schedule: 250 random epochs, linear to 0.1 by epoch 500.
    pub const PAPER: Self = Self::Paper(PaperDecay {
        random_epochs: 250,
        decay_end_epoch: 500,
        final_epsilon: 0.1,
    });
    /// Ape-X's: ε = 0.4, α = 7.
    pub const APE_X: Self = Self::ApeX(ApeXSpread {
        base: 0.4,
        alpha: 7.0,
    });

    /// ε for actor `index` of `count` at fleet-wide epoch `epoch`.
    pub fn epsilon(&self, index: u32, count: u32, epoch: u64) -> f64 {
        match self {
            Self::Paper(p) => p.epsilon(epoch),
            Self::ApeX(a) => a.epsilon(index, count),
        }
    }

    /// Refuses values that make no sense, naming the field and the valid range.
    pub fn validate(&self) -> Result<(), String> {
        match self {
            Self::Paper(p) => p.validate(),
            Self::ApeX(a) => a.validate(),
        }
    }
}

impl PaperDecay {
    fn epsilon(&self, epoch: u64) -> f64 {
        if epoch < self.random_epochs {
            1.0
        } else if epoch >= self.decay_end_epoch {
            self.final_epsilon
        } else {
            let span = (self.decay_end_epoch - self.random_epochs) as f64;
            let done = (epoch - self.random_epochs) as f64 / span;
            1.0 + (self.final_epsilon - 1.0) * done
        }
    }

    fn validate(&self) -> Result<(), String> {
        let Self {
            random_epochs,
            decay_end_epoch,
            final_epsilon,
        } = *self;
        if decay_end_epoch < random_epochs {
            return Err(format!(
                "epsilon schedule: decay_end_epoch ({decay_end_epoch}) must be >= random_epochs ({random_epochs})"
            ));
        }
        if !(0.0..=1.0).contains(&final_epsilon) {
            return Err(format!(
                "epsilon schedule: final_epsilon {final_epsilon} must be in [0, 1]"
            ));
        }
        Ok(())
    }
}

impl ApeXSpread {
    fn epsilon(&self, index: u32, count: u32) -> f64 {
        let share = if count <= 1 {
            0.0
        } else {
            index as f64 / (count - 1) as f64
        };
        self.base.powf(1.0 + self.alpha * share)
    }

    fn validate(&self) -> Result<(), String> {
        let Self { base, alpha } = *self;
        if !(base > 0.0 && base <= 1.0) {
            return Err(format!("epsilon schedule: base {base} must be in (0, 1]"));
        }
        if !(alpha >= 0.0 && alpha.is_finite()) {
            return Err(format!(
                "epsilon schedule: alpha {alpha} must be finite and >= 0"
            ));
        }
        Ok(())
    }
}

/// The seed of actor `index` in a run: a pure function of the run seed and the index.
pub fn actor_seed(run_seed: u64, index: u32) -> u64 {
    splitmix64(splitmix64(run_seed) ^ u64::from(index))
}

/// The seed of one environment's episode within an actor.
pub fn episode_seed(actor_seed: u64, env: u32, episode: u64) -> u64 {
    splitmix64(splitmix64(actor_seed ^ (u64::from(env) << 48)) ^ episode)
}

/// ε-greedy on one environment's Q-values. The actor draws an f32 and then the action, not
/// `pedreg_qnet::epsilon_greedy_row`'s f64, so that a seed keeps giving the same actions.
pub(crate) fn select_action(q: &[f32], epsilon: f32, rng: &mut impl Rng) -> Action {
    if rng.random::<f32>() < epsilon {
        Action::ALL[rng.random_range(0..4)]
    } else {
        Action::ALL[pedreg_qnet::argmax(q) as usize]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_schedule_follows_the_paper() {
        let s = EpsilonSchedule::PAPER;
        assert_eq!(s.epsilon(0, 1, 0), 1.0);
        assert_eq!(s.epsilon(0, 1, 249), 1.0);
        assert!((s.epsilon(0, 1, 375) - 0.55).abs() < 1e-12);
        assert!((s.epsilon(0, 1, 500) - 0.1).abs() < 1e-12);
        assert!((s.epsilon(3, 4, 3500) - 0.1).abs() < 1e-12);
        // Monotone non-increasing.
        let values: Vec<f64> = (0..600).map(|e| s.epsilon(0, 1, e)).collect();
        assert!(values.windows(2).all(|w| w[1] <= w[0]));
    }

    #[test]
    fn ape_x_spreads_epsilon_over_actors() {
        let s = EpsilonSchedule::APE_X;
        assert!((s.epsilon(0, 8, 0) - 0.4).abs() < 1e-12);
        assert!((s.epsilon(7, 8, 0) - 0.4f64.powi(8)).abs() < 1e-12);
        assert!(
            (s.epsilon(0, 1, 99) - 0.4).abs() < 1e-12,
            "a single actor gets the base"
        );
        assert!(s.epsilon(3, 8, 0) < s.epsilon(2, 8, 0));
    }

    #[test]
    fn schedules_deserialise_flat_with_a_kind_tag() {
        let paper: EpsilonSchedule = serde_json::from_str(
            r#"{"kind": "paper", "random_epochs": 250, "decay_end_epoch": 500, "final_epsilon": 0.1}"#,
        )
        .unwrap();
        assert_eq!(paper, EpsilonSchedule::PAPER);
        let ape_x: EpsilonSchedule =
            serde_json::from_str(r#"{"kind": "ape-x", "base": 0.4, "alpha": 7.0}"#).unwrap();
        assert_eq!(ape_x, EpsilonSchedule::APE_X);
    }

    #[test]
    fn invalid_schedules_are_refused() {
        let bad = EpsilonSchedule::Paper(PaperDecay {
            random_epochs: 10,
            decay_end_epoch: 5,
            final_epsilon: 0.1,
        });
        assert!(bad.validate().unwrap_err().contains("decay_end_epoch"));
        assert!(
            EpsilonSchedule::ApeX(ApeXSpread {
                base: 0.0,
                alpha: 7.0
            })
            .validate()
            .is_err()
        );
        assert!(
            EpsilonSchedule::ApeX(ApeXSpread {
                base: 0.4,
                alpha: f64::NAN
            })
            .validate()
            .is_err()
        );
        assert!(
            EpsilonSchedule::PAPER.validate().is_ok() && EpsilonSchedule::APE_X.validate().is_ok()
        );
    }

    #[test]
    fn seeds_are_deterministic_and_distinct() {
        assert_eq!(actor_seed(7, 3), actor_seed(7, 3));
        let seeds: std::collections::HashSet<u64> = (0..1000).map(|i| actor_seed(7, i)).collect();
        assert_eq!(seeds.len(), 1000);
        assert_ne!(actor_seed(7, 0), actor_seed(8, 0));
        let episodes: std::collections::HashSet<u64> = (0..4)
            .flat_map(|env| (0..250).map(move |e| episode_seed(11, env, e)))
            .collect();
        assert_eq!(episodes.len(), 1000);
    }
}
