//! The social-force merging-flow simulator and its renderer: pure, synchronous, no I/O.
//!
//! Two pedestrian flows (A from the west, B from the south) merge in front of a 4 m exit
//! corridor; a passive robot on the 0.2 m grid of x ∈ [0, 4], y ∈ [0, 8] changes how the crowd
//! packs into it. Pedestrians follow the Helbing–Farkas–Vicsek (2000) social force model with
//! walls and the robot as a disc; the stiff sliding friction is integrated implicitly.
//!
//! ```
//! use pedreg_sim::{Action, Env, Ratio, RobotMode, Scenario, SimConfig};
//!
//! let mut env = Env::new(SimConfig { resolution: 84, ..SimConfig::default() })?;
//! let scenario = Scenario::with_ratio("2:1".parse::<Ratio>()?)
//!     .robot(RobotMode::Controlled { x: 2.0, y: 2.0 })
//!     .seconds(5);
//! let x0 = env.reset(7, &scenario)?;
//! assert_eq!(x0.len(), 3 * 84 * 84);
//! let step = env.step(Action::Up);
//! assert_eq!(step.info.robot, Some((2.0, 2.2)));
//! assert_eq!(step.info.entered_total, step.info.raw_exits_total + u64::from(step.info.present));
//! # Ok::<(), pedreg_sim::SimError>(())
//! ```

mod env;
mod error;
mod geometry;
mod hri_row;
mod params;
mod pilot;
mod render;
mod scenario;
mod seed;
mod world;

pub use env::{Env, EpisodeResult, Step, StepInfo, run_episode};
pub use error::SimError;
pub use geometry::{EXIT_X, GUARD_DEPTH, Geometry, Layout, Wall};
pub use hri_row::HriRow;
pub use params::{Calibration, Injection, Navigation, SimConfig, SimParams};
pub use pilot::{CellScores, Pilot, ShapingPotential};
pub use render::{ROBOT_HALF_SIDE, RgbImage, Scene, VIEW, render_into, render_rgb};
pub use scenario::{
    Action, GRID, GRID_MAX_X, GRID_MAX_Y, PAPER_START_CELLS, Ratio, RobotMode, Scenario, grid_cell,
    grid_pos,
};
pub use seed::splitmix64;
pub use world::{Counters, Flow, Kernel, SPAWN_A, SPAWN_B};

#[cfg(test)]
mod tests;
