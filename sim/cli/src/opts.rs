//! Flag parsing shared by the subcommands: raw strings turned into validated values.

use anyhow::{Result, bail};
use pedreg_sim::{Calibration, Injection, Navigation, Ratio, Scenario, SimConfig, SimParams};

/// Physics overrides common to every subcommand.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct PhysicsArgs {
    /// Observation resolution in pixels (8..=1024).
    #[arg(
        long,
        default_value_t = 200,
        env = "PEDREG_RESOLUTION",
        allow_hyphen_values = true
    )]
    pub resolution: i64,
    /// The named parameter set to start from (geodesic-v3: every map and run before the fidelity
    /// study; closed-v2: the default). `--set` overrides apply on top.
    #[arg(long, default_value_t = Calibration::default(), env = "PEDREG_CALIBRATION")]
    pub calibration: Calibration,
    /// Override a physical parameter: NAME=VALUE (a field of SimParams, e.g. dt=0.005,
    /// desired_speed_mean=2.5). Repeatable.
    #[arg(long = "set", value_name = "NAME=VALUE")]
    pub set: Vec<String>,
}

impl PhysicsArgs {
    /// The validated configuration.
    pub fn config(&self) -> Result<SimConfig> {
        if !(8..=1024).contains(&self.resolution) {
            bail!(
                "invalid resolution {}: must be in 8..=1024 pixels",
                self.resolution
            );
        }
        let mut params = self.calibration.params();
        for s in &self.set {
            let Some((k, v)) = s.split_once('=') else {
                bail!("invalid --set {s:?}: expected NAME=VALUE");
            };
            set_param(&mut params, k.trim(), v.trim())?;
        }
        let c = SimConfig {
            params,
            resolution: self.resolution as u32,
        };
        c.validate()?;
        Ok(c)
    }
}

/// Sets one field of `SimParams` by name.
pub fn set_param(p: &mut SimParams, k: &str, v: &str) -> Result<()> {
    let f = || -> Result<f32> {
        v.parse::<f32>()
            .map_err(|_| anyhow::anyhow!("invalid value {v:?} for {k}: expected a number"))
    };
    let u = || -> Result<u32> {
        v.parse::<u32>().map_err(|_| {
            anyhow::anyhow!("invalid value {v:?} for {k}: expected a whole number >= 0")
        })
    };
    match k {
        "mass" => p.mass = f()?,
        "tau" => p.tau = f()?,
        "a" => p.a = f()?,
        "b" => p.b = f()?,
        "k" => p.k = f()?,
        "kappa" => p.kappa = f()?,
        "radius_min" => p.radius_min = f()?,
        "radius_max" => p.radius_max = f()?,
        "initial_speed" => p.initial_speed = f()?,
        "desired_speed_mean" | "v0" => p.desired_speed_mean = f()?,
        "desired_speed_sd" => p.desired_speed_sd = f()?,
        "robot_radius" => p.robot_radius = f()?,
        "robot_a" => p.robot_a = f()?,
        "robot_b" => p.robot_b = f()?,
        "cutoff_gap" => p.cutoff_gap = f()?,
        "robot_cutoff_gap" => p.robot_cutoff_gap = f()?,
        "dt" => p.dt = f()?,
        "channel_length" => p.channel_length = f()?,
        "max_pedestrians" => p.max_pedestrians = u()?,
        "demand_rate" => p.demand_rate = f()?,
        "spawn_tries" => p.spawn_tries = u()?,
        "guard_fraction" => p.guard_fraction = f()?,
        "max_speed" => p.max_speed = f()?,
        "implicit_contact" => {
            p.implicit_contact = match v {
                "true" | "1" => true,
                "false" | "0" => false,
                _ => bail!("invalid value {v:?} for implicit_contact: expected true or false"),
            }
        }
        "nav_cell" => p.nav_cell = f()?,
        "nav_wall_clearance" => p.nav_wall_clearance = f()?,
        "nav_wall_penalty" => p.nav_wall_penalty = f()?,
        "reward_window" => p.reward_window = u()?,
        "bottleneck_width" => p.layout = pedreg_sim::Layout::Bottleneck { width: f()? },
        "navigation" => {
            p.navigation = match v {
                "geodesic" => Navigation::Geodesic,
                "headings" => Navigation::Headings { turn_y: 4.5 },
                "waypoint" => Navigation::Waypoint { x: 2.0, y: 6.0 },
                "target" => Navigation::Target { x: 4.0, y: 6.0 },
                _ => bail!(
                    "invalid value {v:?} for navigation: expected geodesic, headings, waypoint or target"
                ),
            }
        }
        "nav_turn_y" => p.navigation = Navigation::Headings { turn_y: f()? },
        "nav_waypoint_x" | "nav_waypoint_y" => {
            let point = match p.navigation {
                Navigation::Waypoint { x, y } => (x, y),
                _ => (2.0, 6.0),
            };
            let (x, y) = with_coordinate(point, k, f()?);
            p.navigation = Navigation::Waypoint { x, y };
        }
        "nav_target_x" | "nav_target_y" => {
            let point = match p.navigation {
                Navigation::Target { x, y } => (x, y),
                _ => (4.0, 6.0),
            };
            let (x, y) = with_coordinate(point, k, f()?);
            p.navigation = Navigation::Target { x, y };
        }
        "injection" => {
            p.injection = match v {
                "queue" => Injection::Queue,
                "recirculate" => Injection::Recirculate,
                _ => bail!("invalid value {v:?} for injection: expected queue or recirculate"),
            }
        }
        _ => bail!("unknown parameter {k:?}: expected a field of SimParams (see `sim run --help`)"),
    }
    Ok(())
}

/// `point` with the coordinate that the key names (`..._x` or `..._y`) set to `v`.
fn with_coordinate((x, y): (f32, f32), key: &str, v: f32) -> (f32, f32) {
    if key.ends_with("_x") { (v, y) } else { (x, v) }
}

/// A ratio "A:B" or a named case (case1, case2, case3).
pub fn parse_scenario(s: &str) -> Result<Scenario> {
    Ok(match s {
        "case1" => Scenario::case1(),
        "case2" => Scenario::case2(),
        "case3" => Scenario::case3(),
        _ => Scenario::with_ratio(s.parse::<Ratio>()?),
    })
}

/// A duration in whole seconds, 1..=100000.
pub fn parse_seconds(s: &str) -> Result<u32> {
    match s.trim().parse::<i64>() {
        Ok(v) if (1..=100_000).contains(&v) => Ok(v as u32),
        Ok(v) => bail!("invalid duration {v} s: must be in 1..=100000 s"),
        Err(_) => bail!("invalid duration {s:?}: expected whole seconds in 1..=100000"),
    }
}

/// A robot position "X,Y" in metres on the workspace grid.
pub fn parse_robot(s: &str) -> Result<(f32, f32)> {
    let Some((x, y)) = s.split_once(',') else {
        bail!("invalid robot position {s:?}: expected X,Y in metres with x in [0, 4], y in [0, 8]");
    };
    let (Ok(x), Ok(y)) = (x.trim().parse::<f32>(), y.trim().parse::<f32>()) else {
        bail!("invalid robot position {s:?}: expected X,Y in metres with x in [0, 4], y in [0, 8]");
    };
    pedreg_sim::grid_cell(x, y)?;
    Ok((x, y))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_input_is_refused_with_the_value_and_range() {
        let e = parse_scenario("0:0").unwrap_err().to_string();
        assert!(e.contains("0:0"), "{e}");
        let e = parse_robot("5,1").unwrap_err().to_string();
        assert!(e.contains('5') && e.contains("[0, 4]"), "{e}");
        let e = parse_seconds("-3").unwrap_err().to_string();
        assert!(e.contains("-3") && e.contains("1..=100000"), "{e}");
        let e = PhysicsArgs {
            resolution: 0,
            calibration: Calibration::default(),
            set: vec![],
        }
        .config()
        .unwrap_err()
        .to_string();
        assert!(e.contains("resolution 0") && e.contains("8..=1024"), "{e}");
        let e = PhysicsArgs {
            resolution: 200,
            calibration: Calibration::default(),
            set: vec!["dt=-1".into()],
        }
        .config()
        .unwrap_err()
        .to_string();
        assert!(e.contains("dt") && e.contains("-1"), "{e}");
        assert!(parse_robot("3.8,7.8").is_ok());
    }

    #[test]
    fn rules_are_set_by_name_and_bad_ones_refused() {
        let config = |calibration, set: &[&str]| {
            PhysicsArgs {
                resolution: 84,
                calibration,
                set: set.iter().map(|s| s.to_string()).collect(),
            }
            .config()
        };
        let c = config(
            Calibration::GeodesicV3,
            &[
                "navigation=target",
                "nav_target_y=5.5",
                "injection=recirculate",
            ],
        )
        .unwrap();
        assert_eq!(c.params.navigation, Navigation::Target { x: 4.0, y: 5.5 });
        assert_eq!(c.params.injection, Injection::Recirculate);
        let c = config(Calibration::ClosedV2, &["nav_waypoint_x=1"]).unwrap();
        assert_eq!(c.params.navigation, Navigation::Waypoint { x: 1.0, y: 6.0 });
        assert_eq!(
            c.params.desired_speed_mean, 2.0,
            "the calibration is the base"
        );
        let e = config(Calibration::ClosedV2, &["navigation=north"]).unwrap_err();
        assert!(e.to_string().contains("geodesic, headings"), "{e}");
        let e = config(Calibration::ClosedV2, &["nav_turn_y=3"]).unwrap_err();
        assert!(
            e.to_string().contains("nav_turn_y") && e.to_string().contains("[4, 7.5]"),
            "{e}"
        );
    }
}
