//! Actions, inflow ratios, robot modes and scenarios.

use std::fmt;
use std::str::FromStr;

use crate::SimError;

/// One robot decision: a move of one grid cell (0.2 m).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum Action {
    /// +y.
    Up = 0,
    /// −y.
    Down = 1,
    /// −x.
    Left = 2,
    /// +x.
    Right = 3,
}

impl Action {
    /// All actions in index order.
    pub const ALL: [Action; 4] = [Action::Up, Action::Down, Action::Left, Action::Right];

    /// The action with this index (0..4).
    pub fn from_index(i: u32) -> Option<Action> {
        Self::ALL.get(i as usize).copied()
    }

    /// This action's index.
    pub fn index(self) -> u32 {
        self as u32
    }

    /// The move in grid cells (dx, dy).
    pub fn delta(self) -> (i32, i32) {
        match self {
            Action::Up => (0, 1),
            Action::Down => (0, -1),
            Action::Left => (-1, 0),
            Action::Right => (1, 0),
        }
    }
}

/// Inflow ratio q1:q2 of flow A (main, from the west) to flow B (branch, from the south).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Ratio {
    /// Share of flow A.
    pub a: u32,
    /// Share of flow B.
    pub b: u32,
}

impl Ratio {
    /// The ratios training draws from (SPEC §3).
    pub const TRAINING: [Ratio; 6] = [
        Ratio { a: 5, b: 1 },
        Ratio { a: 2, b: 1 },
        Ratio { a: 1, b: 1 },
        Ratio { a: 1, b: 2 },
        Ratio { a: 1, b: 3 },
        Ratio { a: 1, b: 11 },
    ];

    /// A checked ratio: refuses 0:0 and shares above 1000.
    pub fn new(a: u32, b: u32) -> Result<Ratio, SimError> {
        if a + b == 0 || a > 1000 || b > 1000 {
            return Err(SimError::InvalidRatio {
                value: format!("{a}:{b}"),
            });
        }
        Ok(Ratio { a, b })
    }

    /// Share of flow A in (0..=1).
    pub fn share_a(self) -> f64 {
        f64::from(self.a) / f64::from(self.a + self.b)
    }
}

impl FromStr for Ratio {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Ratio, SimError> {
        let bad = || SimError::InvalidRatio {
            value: s.to_string(),
        };
        let (a, b) = s.trim().split_once(':').ok_or_else(bad)?;
        let a: u32 = a.trim().parse().map_err(|_| bad())?;
        let b: u32 = b.trim().parse().map_err(|_| bad())?;
        Ratio::new(a, b).map_err(|_| bad())
    }
}

impl fmt::Display for Ratio {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}", self.a, self.b)
    }
}

/// Whether and how the robot takes part. Positions in metres, on the 0.2 m grid of
/// x ∈ [0, 4], y ∈ [0, 8].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RobotMode {
    /// No robot.
    Absent,
    /// A robot that stays where it is put; actions are ignored.
    Fixed {
        /// x, m.
        x: f32,
        /// y, m.
        y: f32,
    },
    /// A robot that starts here and follows the actions.
    Controlled {
        /// x, m.
        x: f32,
        /// y, m.
        y: f32,
    },
}

/// Robot grid: spacing in metres and the largest indices.
pub const GRID: f32 = 0.2;
/// Largest x index of the robot grid (x = 4 m).
pub const GRID_MAX_X: i32 = 20;
/// Largest y index of the robot grid (y = 8 m).
pub const GRID_MAX_Y: i32 = 40;
/// The paper's two robot starts as grid cells: [0.4, 2] and [3.4, 7.4] (its Section V-D/E).
pub const PAPER_START_CELLS: [(i32, i32); 2] = [(2, 10), (17, 37)];

/// The coordinate of grid index `g`, m (exactly the nearest f32 to g/5).
pub fn grid_pos(g: i32) -> f32 {
    g as f32 / 5.0
}

/// Converts a position to its grid cell, refusing positions off the workspace or off the grid.
pub fn grid_cell(x: f32, y: f32) -> Result<(i32, i32), SimError> {
    let err = SimError::RobotOutside { x, y };
    if !x.is_finite() || !y.is_finite() {
        return Err(err);
    }
    let gx = (x / GRID).round();
    let gy = (y / GRID).round();
    let on_grid = (gx * GRID - x).abs() < 1e-3 && (gy * GRID - y).abs() < 1e-3;
    let (gx, gy) = (gx as i32, gy as i32);
    if !on_grid || !(0..=GRID_MAX_X).contains(&gx) || !(0..=GRID_MAX_Y).contains(&gy) {
        return Err(err);
    }
    Ok((gx, gy))
}

impl RobotMode {
    /// Checks that the position (if any) is on the workspace grid.
    pub fn validate(&self) -> Result<(), SimError> {
        match *self {
            RobotMode::Absent => Ok(()),
            RobotMode::Fixed { x, y } | RobotMode::Controlled { x, y } => {
                grid_cell(x, y).map(|_| ())
            }
        }
    }
}

/// One episode's conditions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scenario {
    /// Inflow ratio from the start.
    pub ratio: Ratio,
    /// Optionally, at this second the ratio changes to this one.
    pub switch: Option<(u32, Ratio)>,
    /// Episode length in seconds (= decisions).
    pub seconds: u32,
    /// The robot.
    pub robot: RobotMode,
}

impl Scenario {
    /// The paper's case 1: 1:3, 400 s, no robot.
    pub fn case1() -> Self {
        Self::with_ratio(Ratio { a: 1, b: 3 })
    }

    /// The paper's case 2: 2:1, 400 s, no robot.
    pub fn case2() -> Self {
        Self::with_ratio(Ratio { a: 2, b: 1 })
    }

    /// The paper's case 3: 5:1 switching to 1:11 at 300 s, 600 s, no robot.
    pub fn case3() -> Self {
        Self {
            ratio: Ratio { a: 5, b: 1 },
            switch: Some((300, Ratio { a: 1, b: 11 })),
            seconds: 600,
            robot: RobotMode::Absent,
        }
    }

    /// The inflow ratio as people write it: `2:1`, or `5:1 then 1:11 at 300 s` with a switch.
    pub fn ratio_label(&self) -> String {
        match self.switch {
            None => self.ratio.to_string(),
            Some((at, next)) => format!("{} then {next} at {at} s", self.ratio),
        }
    }

    /// Any ratio, 400 s, no robot.
    pub fn with_ratio(r: Ratio) -> Self {
        Self {
            ratio: r,
            switch: None,
            seconds: 400,
            robot: RobotMode::Absent,
        }
    }

    /// The same scenario with this robot.
    pub fn robot(mut self, m: RobotMode) -> Self {
        self.robot = m;
        self
    }

    /// The same scenario with this length.
    pub fn seconds(mut self, s: u32) -> Self {
        self.seconds = s;
        self
    }

    /// The ratio in force during second `t` (0-based).
    pub fn ratio_at(&self, t: u32) -> Ratio {
        match self.switch {
            Some((at, r)) if t >= at => r,
            _ => self.ratio,
        }
    }

    /// Checks the duration, the switch, the ratios and the robot.
    pub fn validate(&self) -> Result<(), SimError> {
        if !(1..=100_000).contains(&self.seconds) {
            return Err(SimError::InvalidDuration {
                value: i64::from(self.seconds),
            });
        }
        Ratio::new(self.ratio.a, self.ratio.b)?;
        if let Some((at, r)) = self.switch {
            if at == 0 || at >= self.seconds {
                return Err(SimError::InvalidSwitch {
                    at,
                    seconds: self.seconds,
                });
            }
            Ratio::new(r.a, r.b)?;
        }
        self.robot.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ratio_parses_and_refuses() {
        assert_eq!("2:1".parse::<Ratio>().unwrap(), Ratio { a: 2, b: 1 });
        assert_eq!(Ratio { a: 1, b: 11 }.to_string(), "1:11");
        let e = "0:0".parse::<Ratio>().unwrap_err().to_string();
        assert!(e.contains("0:0") && e.contains("A + B > 0"), "{e}");
        assert!("2-1".parse::<Ratio>().is_err());
        assert!("x:1".parse::<Ratio>().is_err());
        assert!("0:1".parse::<Ratio>().is_ok());
    }

    #[test]
    fn actions_round_trip() {
        for a in Action::ALL {
            assert_eq!(Action::from_index(a.index()), Some(a));
        }
        assert_eq!(Action::from_index(4), None);
    }

    #[test]
    fn robot_positions_checked() {
        assert!(RobotMode::Fixed { x: 3.8, y: 7.8 }.validate().is_ok());
        assert!(RobotMode::Fixed { x: 4.0, y: 8.0 }.validate().is_ok());
        let e = RobotMode::Fixed { x: 4.2, y: 1.0 }
            .validate()
            .unwrap_err()
            .to_string();
        assert!(e.contains("4.2") && e.contains("[0, 4]"), "{e}");
        assert!(RobotMode::Controlled { x: 1.1, y: 1.0 }.validate().is_err());
        assert!(RobotMode::Fixed { x: -0.2, y: 1.0 }.validate().is_err());
    }

    #[test]
    fn scenarios() {
        let c3 = Scenario::case3();
        assert_eq!(c3.ratio_at(299), Ratio { a: 5, b: 1 });
        assert_eq!(c3.ratio_at(300), Ratio { a: 1, b: 11 });
        assert_eq!(c3.ratio_label(), "5:1 then 1:11 at 300 s");
        assert_eq!(Scenario::case2().ratio_label(), "2:1");
        c3.validate().unwrap();
        assert!(Scenario::case1().seconds(0).validate().is_err());
    }
}
