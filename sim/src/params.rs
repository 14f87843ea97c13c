//! Every physical and numerical parameter, in one `Copy + Default` struct, the rules the study of
//! `docs/sim-parameters.md` compares, and the named calibrations.

use std::fmt;
use std::str::FromStr;

use crate::{Layout, SimError};

/// How a pedestrian chooses its desired direction e.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Navigation {
    /// The steepest descent of the geodesic distance to the exit (the shortest path, as in most
    /// SFM implementations, e.g. Helbing et al. 2000's evacuation scenes): flow B cuts the inner
    /// corner (4, 4) and slides along flow A's lower edge.
    Geodesic,
    /// Fixed headings per flow, the "desired direction" of a corridor in Helbing & Molnár 1995:
    /// flow A east; flow B north up its channel until `turn_y`, then east. Flow B then crosses
    /// flow A in the merge square (a T-junction conflict, as in the T-junction experiments of Zhang,
    /// Klingsch, Schadschneider & Seyfried, J. Stat. Mech. 2011, P06004), instead of hugging the
    /// inner corner.
    Headings {
        /// The height above which flow B turns east, m (4 = the merge square's lower edge).
        turn_y: f32,
    },
    /// Flow B heads for a waypoint in the merge square until it is level with it, then follows
    /// the geodesic field; flow A follows the field. A route choice through the middle of the
    /// junction instead of its inner corner.
    Waypoint {
        /// The waypoint's x, m (inside the merge square, 0..4).
        x: f32,
        /// The waypoint's y, m (inside the merge square, 4..8).
        y: f32,
    },
    /// Every pedestrian heads for one point until it is level with it (x), then east: the
    /// desired direction "toward the exit" of Helbing, Farkas & Vicsek 2000's escape simulations,
    /// here the middle of the corridor's mouth. Both flows converge on it, so the corridor's
    /// entrance becomes the bottleneck the paper describes.
    Target {
        /// The target's x, m (4 = the corridor's mouth).
        x: f32,
        /// The target's y, m (4..8; 6 = the middle of the corridor).
        y: f32,
    },
}

/// How pedestrians enter the system.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Injection {
    /// At `demand_rate`, each newcomer placed only where it overlaps no one: in its flow's spawn
    /// box, else in the entrance channel behind it, where the queue waits.
    Queue,
    /// A fixed population of `max_pedestrians`: every pedestrian who exits re-enters at once in
    /// its flow's spawn box (the flow due by the ratio), at the freest of `4 · spawn_tries` points
    /// even when that one overlaps someone (the contact force then separates them). The paper's
    /// "300 pedestrians" read as a closed population pressing on the merge.
    Recirculate,
}

/// Every parameter of the simulation. Defaults are the SPEC's (Helbing, Farkas & Vicsek 2000 for
/// the social force; the paper for geometry, initial speed and the 300-pedestrian cap); every
/// change of default is documented in `docs/sim-parameters.md` with the measurement behind it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimParams {
    /// Pedestrian mass m, kg.
    pub mass: f32,
    /// Relaxation time τ, s.
    pub tau: f32,
    /// Social repulsion strength A between pedestrians and from walls, N.
    pub a: f32,
    /// Social repulsion range B, m.
    pub b: f32,
    /// Body (contact) stiffness k, kg/s².
    pub k: f32,
    /// Sliding friction κ, kg/(m·s).
    pub kappa: f32,
    /// Smallest pedestrian radius, m (radius ~ U(min, max)).
    pub radius_min: f32,
    /// Largest pedestrian radius, m.
    pub radius_max: f32,
    /// Speed at which a pedestrian enters, m/s (the paper: 2).
    pub initial_speed: f32,
    /// Mean desired speed v0, m/s.
    pub desired_speed_mean: f32,
    /// Standard deviation of the desired speed (normal, clipped at ±3 sd), m/s.
    pub desired_speed_sd: f32,
    /// Robot disc radius, m (the paper: 0.2).
    pub robot_radius: f32,
    /// Repulsion strength of the robot on a pedestrian, N.
    pub robot_a: f32,
    /// Repulsion range of the robot, m.
    pub robot_b: f32,
    /// The robot's repulsion is cut off beyond this gap between surfaces, m.
    pub robot_cutoff_gap: f32,
    /// Interactions are cut off beyond this gap between surfaces, m (forces shifted to be
    /// continuous there).
    pub cutoff_gap: f32,
    /// Integration step, s. One decision is `round(1 / dt)` steps.
    pub dt: f32,
    /// Length L of the two entrance channels beyond the merge square, m (SPEC: L ≥ 6).
    pub channel_length: f32,
    /// Most pedestrians in the system at once (the paper: 300).
    pub max_pedestrians: u32,
    /// Demand: pedestrians per second that try to enter (both flows together).
    pub demand_rate: f32,
    /// Placement tries per spawn in a region before the spawn waits.
    pub spawn_tries: u32,
    /// A pedestrian's centre is kept at least this fraction of its radius from a wall, and this
    /// fraction of (its radius + the robot's) from the robot (the position guard).
    pub guard_fraction: f32,
    /// Safety cap on speed, m/s (counted in `Counters::speed_clamps`; never reached in tests).
    pub max_speed: f32,
    /// Treat the contact and repulsion stiffness linearly implicitly (per agent, with the
    /// neighbours' velocities explicit). Friction is always implicit.
    pub implicit_contact: bool,
    /// Cell size of the navigation field, m.
    pub nav_cell: f32,
    /// Within this distance of a wall the navigation field's path costs more, m (0 = pure
    /// geodesic distance).
    pub nav_wall_clearance: f32,
    /// Extra relative path cost at a wall (falls linearly to 0 at `nav_wall_clearance`).
    pub nav_wall_penalty: f32,
    /// Number of most recent per-second exit counts averaged into the reward (the paper: 5).
    pub reward_window: u32,
    /// The corridor: the SPEC's merge, or a straight bottleneck for validation.
    pub layout: Layout,
    /// How pedestrians choose their desired direction.
    pub navigation: Navigation,
    /// How pedestrians enter.
    pub injection: Injection,
}

impl Default for SimParams {
    /// The default calibration's parameters (`Calibration::default()`).
    fn default() -> Self {
        Calibration::default().params()
    }
}

/// A named set of parameters: the name is what maps, presets and evaluations record, so that a
/// figure can be traced to the physics it came from (`docs/sim-parameters.md` has the study).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Calibration {
    /// The parameters of every map and run before the fidelity study (v0 3 m/s, the geodesic
    /// field, the queue): the published maps under `docs/hri/` reproduce bit for bit with it.
    GeodesicV3,
    /// The fidelity study's choice (`docs/sim-parameters.md`): the paper's 300 pedestrians as a
    /// closed population that re-enters its spawn box as soon as it exits, in the SPEC's shortest
    /// entrance channels (6 m), flow B on fixed headings (north, then east from y = 4.5), and the
    /// SPEC's desired speed of 2 m/s.
    #[default]
    ClosedV2,
}

impl Calibration {
    /// Every calibration, oldest first.
    pub const ALL: [Calibration; 2] = [Calibration::GeodesicV3, Calibration::ClosedV2];

    /// The name used on command lines, in configs and in `meta.txt`.
    pub fn name(self) -> &'static str {
        match self {
            Calibration::GeodesicV3 => "geodesic-v3",
            Calibration::ClosedV2 => "closed-v2",
        }
    }

    /// Its parameters.
    pub fn params(self) -> SimParams {
        let legacy = SimParams {
            mass: 80.0,
            tau: 0.5,
            a: 2000.0,
            b: 0.08,
            k: 1.2e5,
            kappa: 2.4e5,
            radius_min: 0.25,
            radius_max: 0.35,
            initial_speed: 2.0,
            // SPEC: "around 2"; 3.0 is the documented decision of docs/sim-parameters.md (the
            // regulation effect needs the pressure-driven clogging that appears only there).
            desired_speed_mean: 3.0,
            desired_speed_sd: 0.2,
            robot_radius: 0.2,
            robot_a: 2000.0,
            robot_b: 0.08,
            robot_cutoff_gap: 0.5,
            cutoff_gap: 0.5,
            dt: 0.01,
            // Long enough for the waiting queue to hold the system near its 300 cap
            // (docs/sim-parameters.md).
            channel_length: 30.0,
            max_pedestrians: 300,
            demand_rate: 40.0,
            spawn_tries: 8,
            guard_fraction: 0.5,
            max_speed: 10.0,
            implicit_contact: true,
            nav_cell: 0.1,
            nav_wall_clearance: 0.0,
            nav_wall_penalty: 0.0,
            reward_window: 5,
            layout: Layout::Merge,
            navigation: Navigation::Geodesic,
            injection: Injection::Queue,
        };
        match self {
            Calibration::GeodesicV3 => legacy,
            Calibration::ClosedV2 => SimParams {
                desired_speed_mean: 2.0,
                channel_length: 6.0,
                navigation: Navigation::Headings { turn_y: 4.5 },
                injection: Injection::Recirculate,
                ..legacy
            },
        }
    }
}

impl fmt::Display for Calibration {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Calibration {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, SimError> {
        Calibration::ALL
            .into_iter()
            .find(|c| c.name() == s.trim())
            .ok_or_else(|| SimError::UnknownCalibration {
                value: s.to_string(),
                known: Calibration::ALL.map(Calibration::name).join(", "),
            })
    }
}

fn check(name: &'static str, value: f64, min: f64, max: f64) -> Result<(), SimError> {
    if value.is_finite() && value >= min && value <= max {
        Ok(())
    } else {
        Err(SimError::InvalidParam {
            name,
            value,
            min,
            max,
        })
    }
}

impl SimParams {
    /// Checks every field against its valid range.
    pub fn validate(&self) -> Result<(), SimError> {
        // Through the shortest decimal form, so that messages show 0.01 rather than 0.0099999.
        let f = |v: f32| v.to_string().parse::<f64>().unwrap_or(f64::NAN);
        check("mass", f(self.mass), 1.0, 1000.0)?;
        check("tau", f(self.tau), 0.01, 10.0)?;
        check("a", f(self.a), 0.0, 1e5)?;
        check("b", f(self.b), 0.005, 2.0)?;
        check("k", f(self.k), 0.0, 1e7)?;
        check("kappa", f(self.kappa), 0.0, 1e7)?;
        check("radius_min", f(self.radius_min), 0.05, 1.0)?;
        check("radius_max", f(self.radius_max), f(self.radius_min), 1.0)?;
        check("initial_speed", f(self.initial_speed), 0.0, 10.0)?;
        check("desired_speed_mean", f(self.desired_speed_mean), 0.1, 10.0)?;
        check("desired_speed_sd", f(self.desired_speed_sd), 0.0, 2.0)?;
        check("robot_radius", f(self.robot_radius), 0.05, 1.0)?;
        check("robot_a", f(self.robot_a), 0.0, 1e5)?;
        check("robot_b", f(self.robot_b), 0.005, 2.0)?;
        check("cutoff_gap", f(self.cutoff_gap), 0.0, 3.0)?;
        check("robot_cutoff_gap", f(self.robot_cutoff_gap), 0.0, 5.0)?;
        check("dt", f(self.dt), 1e-4, 0.05)?;
        check("channel_length", f(self.channel_length), 6.0, 100.0)?;
        check(
            "max_pedestrians",
            f64::from(self.max_pedestrians),
            1.0,
            10000.0,
        )?;
        check("demand_rate", f(self.demand_rate), 0.0, 1000.0)?;
        check("spawn_tries", f64::from(self.spawn_tries), 1.0, 1000.0)?;
        check("guard_fraction", f(self.guard_fraction), 0.0, 1.0)?;
        check("max_speed", f(self.max_speed), 0.5, 100.0)?;
        check("nav_cell", f(self.nav_cell), 0.02, 0.5)?;
        check("nav_wall_clearance", f(self.nav_wall_clearance), 0.0, 2.0)?;
        check("nav_wall_penalty", f(self.nav_wall_penalty), 0.0, 100.0)?;
        check("reward_window", f64::from(self.reward_window), 1.0, 1000.0)?;
        check(
            "max_speed * dt (travel per step, m)",
            f(self.max_speed * self.dt),
            0.0,
            0.12,
        )?;
        if let Layout::Bottleneck { width } = self.layout {
            check("layout.width", f(width), 0.4, 4.0)?;
        }
        match self.navigation {
            Navigation::Geodesic => {}
            Navigation::Headings { turn_y } => check("nav_turn_y", f(turn_y), 4.0, 7.5)?,
            Navigation::Waypoint { x, y } => {
                check("nav_waypoint_x", f(x), 0.0, 4.0)?;
                check("nav_waypoint_y", f(y), 4.0, 8.0)?;
            }
            Navigation::Target { x, y } => {
                check("nav_target_x", f(x), 2.0, 8.0)?;
                check("nav_target_y", f(y), 4.5, 7.5)?;
            }
        }
        let steps = (1.0 / f64::from(self.dt)).round();
        check(
            "dt (1/dt must be close to an integer)",
            (steps * f64::from(self.dt) - 1.0).abs(),
            0.0,
            1e-3,
        )?;
        Ok(())
    }

    /// Integration steps per one-second decision.
    pub fn steps_per_decision(&self) -> u32 {
        (1.0 / f64::from(self.dt)).round() as u32
    }
}

/// The environment's configuration: the physics and the observation resolution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimConfig {
    /// Physical and numerical parameters.
    pub params: SimParams,
    /// Side of the square observation in pixels (the paper: 200).
    pub resolution: u32,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            params: SimParams::default(),
            resolution: 200,
        }
    }
}

impl SimConfig {
    /// Checks the parameters and the resolution.
    pub fn validate(&self) -> Result<(), SimError> {
        if !(8..=1024).contains(&self.resolution) {
            return Err(SimError::InvalidResolution {
                value: self.resolution,
            });
        }
        self.params.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid() {
        SimConfig::default().validate().unwrap();
    }

    #[test]
    fn bad_values_are_named() {
        let c = SimConfig {
            resolution: 0,
            ..SimConfig::default()
        };
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains('0') && e.contains("8..=1024"), "{e}");
        let mut p = SimParams {
            dt: -0.01,
            ..SimParams::default()
        };
        let e = p.validate().unwrap_err().to_string();
        assert!(e.contains("dt") && e.contains("-0.01"), "{e}");
        p = SimParams::default();
        p.channel_length = 3.0;
        assert!(
            p.validate()
                .unwrap_err()
                .to_string()
                .contains("channel_length")
        );
    }
}
