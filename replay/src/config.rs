//! The store's configuration: one validated struct, embeddable in the learner's TOML as `[replay]`.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::ReplayError;

/// The shape of every stored frame: `channels x size x size` u8 values, CHW.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameShape {
    pub channels: u32,
    pub size: u32,
}

impl FrameShape {
    /// Bytes of one uncompressed frame.
    pub fn bytes(&self) -> usize {
        self.channels as usize * self.size as usize * self.size as usize
    }
}

impl Default for FrameShape {
    /// The paper's 3 x 200 x 200.
    fn default() -> Self {
        Self {
            channels: 3,
            size: 200,
        }
    }
}

/// Proportional prioritized replay (Schaul et al. 2016, as used by Ape-X).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Prioritized {
    /// Priority exponent: P(i) = p_i^alpha / sum_k p_k^alpha. 0 is uniform.
    pub alpha: f32,
    /// Importance-sampling exponent: w_i = (N P(i))^-beta / max_j w_j.
    pub beta: f32,
    /// Added to every updated priority so no transition becomes unsampleable.
    pub eps: f32,
}

impl Default for Prioritized {
    /// Ape-X's values.
    fn default() -> Self {
        Self {
            alpha: 0.6,
            beta: 0.4,
            eps: 1e-6,
        }
    }
}

/// Configuration of a [`crate::ReplayStore`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReplayConfig {
    /// Transitions kept; the oldest is evicted first (FIFO).
    pub capacity: usize,
    /// Hard cap on bytes held by frames and metadata; the oldest are evicted to stay under it.
    pub max_bytes: u64,
    /// Shape every inserted frame must have.
    pub frame: FrameShape,
    /// `None`: uniform sampling (the paper). `Some`: proportional prioritized sampling.
    pub prioritized: Option<Prioritized>,
    /// Rate limiter: sampled transitions per inserted transition. `None`: no ratio limit.
    pub samples_per_insert: Option<f64>,
    /// How far (in sampled transitions) the ratio may drift either way before one side blocks.
    pub spi_tolerance: f64,
    /// Samples wait until the store holds this many transitions.
    pub min_size_to_sample: usize,
    /// Longest an insert blocks on the rate limiter before it fails with a timeout.
    #[serde(with = "secs")]
    pub insert_timeout: Duration,
    /// Longest a sample blocks on the rate limiter before it fails with a timeout.
    #[serde(with = "secs")]
    pub sample_timeout: Duration,
    /// Valid actor ids are `0..max_actors`.
    pub max_actors: u32,
    /// Valid environment ids are `0..max_envs_per_actor`.
    pub max_envs_per_actor: u32,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self {
            capacity: 100_000,
            max_bytes: 4 << 30,
            frame: FrameShape::default(),
            prioritized: None,
            samples_per_insert: None,
            spi_tolerance: 3200.0,
            min_size_to_sample: 1000,
            insert_timeout: Duration::from_secs(30),
            sample_timeout: Duration::from_secs(30),
            max_actors: 256,
            max_envs_per_actor: 64,
        }
    }
}

impl ReplayConfig {
    /// Checks every value against its valid range; the error names the field, value and range.
    pub fn validate(&self) -> Result<(), ReplayError> {
        if self.capacity == 0 || self.capacity > 100_000_000 {
            return Err(ReplayError::config(
                "capacity",
                format!("{} is outside 1 ..= 100000000", self.capacity),
            ));
        }
        if self.max_bytes < 1 << 20 {
            return Err(ReplayError::config(
                "max_bytes",
                format!("{} is below the minimum of 1 MiB (1048576)", self.max_bytes),
            ));
        }
        if self.frame.channels == 0 || self.frame.channels > 16 {
            return Err(ReplayError::config(
                "frame.channels",
                format!("{} is outside 1 ..= 16", self.frame.channels),
            ));
        }
        if self.frame.size == 0 || self.frame.size > 1024 {
            return Err(ReplayError::config(
                "frame.size",
                format!("{} is outside 1 ..= 1024", self.frame.size),
            ));
        }
        if let Some(p) = self.prioritized {
            if !(p.alpha.is_finite() && (0.0..=1.0).contains(&p.alpha)) {
                return Err(ReplayError::config(
                    "prioritized.alpha",
                    format!("{} is outside 0 ..= 1", p.alpha),
                ));
            }
            if !(p.beta.is_finite() && (0.0..=1.0).contains(&p.beta)) {
                return Err(ReplayError::config(
                    "prioritized.beta",
                    format!("{} is outside 0 ..= 1", p.beta),
                ));
            }
            if !(p.eps.is_finite() && p.eps > 0.0 && p.eps <= 1.0) {
                return Err(ReplayError::config(
                    "prioritized.eps",
                    format!("{} is outside (0, 1]", p.eps),
                ));
            }
        }
        if let Some(spi) = self.samples_per_insert
            && !(spi.is_finite() && spi > 0.0 && spi <= 10_000.0)
        {
            return Err(ReplayError::config(
                "samples_per_insert",
                format!("{spi} is outside (0, 10000]"),
            ));
        }
        if !(self.spi_tolerance.is_finite() && self.spi_tolerance >= 1.0) {
            return Err(ReplayError::config(
                "spi_tolerance",
                format!(
                    "{} must be finite and at least 1 (sampled transitions)",
                    self.spi_tolerance
                ),
            ));
        }
        if self.min_size_to_sample == 0 || self.min_size_to_sample > self.capacity {
            return Err(ReplayError::config(
                "min_size_to_sample",
                format!(
                    "{} is outside 1 ..= capacity ({})",
                    self.min_size_to_sample, self.capacity
                ),
            ));
        }
        for (field, d) in [
            ("insert_timeout", self.insert_timeout),
            ("sample_timeout", self.sample_timeout),
        ] {
            if d.is_zero() || d > Duration::from_secs(24 * 3600) {
                return Err(ReplayError::config(
                    field,
                    format!("{d:?} is outside (0 s, 24 h]: a blocked call must end"),
                ));
            }
        }
        if self.max_actors == 0 || self.max_actors > 65_536 {
            return Err(ReplayError::config(
                "max_actors",
                format!("{} is outside 1 ..= 65536", self.max_actors),
            ));
        }
        if self.max_envs_per_actor == 0 || self.max_envs_per_actor > 4096 {
            return Err(ReplayError::config(
                "max_envs_per_actor",
                format!("{} is outside 1 ..= 4096", self.max_envs_per_actor),
            ));
        }
        Ok(())
    }
}

/// Durations as (fractional) seconds in TOML/JSON: `insert_timeout = 30.0`.
mod secs {
    use std::time::Duration;

    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(d: &Duration, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_f64(d.as_secs_f64())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Duration, D::Error> {
        let v = f64::deserialize(d)?;
        Duration::try_from_secs_f64(v).map_err(|e| {
            serde::de::Error::custom(format!("{v} is not a valid number of seconds: {e}"))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_valid_and_toml_round_trips() {
        let c = ReplayConfig::default();
        c.validate().unwrap();
        let text = toml::to_string(&c).unwrap();
        let back: ReplayConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, c);
        let partial: ReplayConfig =
            toml::from_str("capacity = 500\nmin_size_to_sample = 10\ninsert_timeout = 0.5\n")
                .unwrap();
        assert_eq!(partial.capacity, 500);
        assert_eq!(partial.insert_timeout, Duration::from_millis(500));
        partial.validate().unwrap();
    }

    #[test]
    fn bad_values_name_the_field() {
        let bad = |f: fn(&mut ReplayConfig), field: &str| {
            let mut c = ReplayConfig::default();
            f(&mut c);
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        };
        bad(|c| c.capacity = 0, "capacity");
        bad(|c| c.min_size_to_sample = 200_000, "min_size_to_sample");
        bad(
            |c| c.samples_per_insert = Some(f64::NAN),
            "samples_per_insert",
        );
        bad(|c| c.insert_timeout = Duration::ZERO, "insert_timeout");
        bad(|c| c.max_bytes = 10, "max_bytes");
        bad(
            |c| {
                c.prioritized = Some(Prioritized {
                    alpha: 2.0,
                    ..Default::default()
                })
            },
            "prioritized.alpha",
        );
    }
}
