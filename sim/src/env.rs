//! The environment API: `reset(seed, scenario)` / `step(action)`, and the episode helper.

use crate::render::{RgbImage, Scene, render_rgb, render_unchecked};
use crate::scenario::{GRID_MAX_X, GRID_MAX_Y, grid_cell, grid_pos};
use crate::world::{Counters, RobotState, World};
use crate::{Action, Geometry, Kernel, RobotMode, Scenario, SimConfig, SimError, SimParams};

/// What one decision did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    /// Decisions done since reset.
    pub t: u32,
    /// Raw exits during this decision.
    pub exits: u32,
    /// Raw exits since reset.
    pub raw_exits_total: u64,
    /// Σ of the smoothed rewards since reset (the paper's accumulated outflow).
    pub accumulated_outflow: f64,
    /// Pedestrians in the system now.
    pub present: u32,
    /// Pedestrians that entered since reset (= exited + present, always).
    pub entered_total: u64,
    /// The robot's position, if there is one.
    pub robot: Option<(f32, f32)>,
}

/// The result of one decision.
#[derive(Debug)]
pub struct Step<'a> {
    /// The next observation x_{t+1}, 3 × res × res CHW u8.
    pub observation: &'a [u8],
    /// The smoothed reward q_t: mean of the most recent per-second exit counts.
    pub reward: f32,
    /// Whether the episode has reached its length.
    pub done: bool,
    /// Counts.
    pub info: StepInfo,
}

/// The merging-flow environment. Owns its world and scratch buffers; `Send`.
#[derive(Debug, Clone)]
pub struct Env {
    config: SimConfig,
    world: World,
    obs: Vec<u8>,
    scenario: Scenario,
    t: u32,
    window: Vec<u32>,
    raw_total: u64,
    accumulated: f64,
    robot_cell: Option<(i32, i32)>,
    controlled: bool,
    observing: bool,
}

const _: () = {
    const fn assert_send<T: Send>() {}
    assert_send::<Env>();
};

impl Env {
    /// An environment for this configuration (validated).
    pub fn new(config: SimConfig) -> Result<Env, SimError> {
        config.validate()?;
        let res = config.resolution as usize;
        Ok(Env {
            config,
            world: World::new(config.params),
            obs: vec![0; 3 * res * res],
            scenario: Scenario::case2(),
            t: 0,
            window: Vec::with_capacity(config.params.reward_window as usize),
            raw_total: 0,
            accumulated: 0.0,
            robot_cell: None,
            controlled: false,
            observing: true,
        })
    }

    /// Selects the simulator's pair kernel (`Kernel::fastest()` unless set). Every kernel gives
    /// the same bits; this is for benchmarks and checks.
    pub fn set_kernel(&mut self, kernel: Kernel) -> Result<(), SimError> {
        if !kernel.available() {
            return Err(SimError::KernelUnavailable {
                kernel: kernel.name(),
            });
        }
        self.world.set_kernel(kernel);
        Ok(())
    }

    /// Starts an episode: empty corridor, the robot placed, demand at the scenario's ratio.
    /// Returns the first observation x_0.
    pub fn reset(&mut self, seed: u64, scenario: &Scenario) -> Result<&[u8], SimError> {
        scenario.validate()?;
        self.scenario = *scenario;
        let (cell, controlled) = match scenario.robot {
            RobotMode::Absent => (None, false),
            RobotMode::Fixed { x, y } => (Some(grid_cell(x, y)?), false),
            RobotMode::Controlled { x, y } => (Some(grid_cell(x, y)?), true),
        };
        self.robot_cell = cell;
        self.controlled = controlled;
        let pos = cell.map(|(gx, gy)| (grid_pos(gx), grid_pos(gy)));
        self.world.reset(seed, scenario.ratio, pos);
        self.t = 0;
        self.window.clear();
        self.raw_total = 0;
        self.accumulated = 0.0;
        self.render();
        Ok(self.observation())
    }

    /// Whether `reset` and `step` render the observation (on by default). Off, the observation
    /// is empty: for runs that never look at it (HRI maps, fixed-robot baselines), where
    /// rendering costs about 2% of the step. The physics does not change.
    pub fn set_observing(&mut self, on: bool) {
        let was = std::mem::replace(&mut self.observing, on);
        if on && !was {
            // The frame is current from the next call on.
            self.render();
        }
    }

    /// Advances one decision (one simulated second). The action moves a controlled robot one
    /// cell (clamped to the workspace) at constant speed over the second; it is ignored
    /// otherwise. After the episode's end the state no longer changes and `done` stays true.
    pub fn step(&mut self, action: Action) -> Step<'_> {
        if self.t >= self.scenario.seconds {
            return Step {
                observation: self.observation(),
                reward: 0.0,
                done: true,
                info: StepInfo {
                    exits: 0,
                    ..self.info()
                },
            };
        }
        self.world.set_ratio(self.scenario.ratio_at(self.t));
        let n = self.config.params.steps_per_decision();
        let (start, target) = match self.robot_cell {
            Some((gx, gy)) => {
                let (nx, ny) = if self.controlled {
                    let (dx, dy) = action.delta();
                    (
                        (gx + dx).clamp(0, GRID_MAX_X),
                        (gy + dy).clamp(0, GRID_MAX_Y),
                    )
                } else {
                    (gx, gy)
                };
                self.robot_cell = Some((nx, ny));
                (Some((gx, gy)), Some((nx, ny)))
            }
            None => (None, None),
        };
        for s in 0..n {
            if let (Some((ax, ay)), Some((bx, by))) = (start, target) {
                let (ax, ay) = (grid_pos(ax), grid_pos(ay));
                let (bx, by) = (grid_pos(bx), grid_pos(by));
                let f = (s + 1) as f32 / n as f32;
                // Constant velocity over the second (exactly on the target at its end).
                self.world.robot = Some(RobotState {
                    x: if s + 1 == n { bx } else { ax + (bx - ax) * f },
                    y: if s + 1 == n { by } else { ay + (by - ay) * f },
                    vx: bx - ax,
                    vy: by - ay,
                });
            }
            self.world.substep();
        }
        if let Some(rb) = self.world.robot.as_mut() {
            rb.vx = 0.0;
            rb.vy = 0.0;
        }
        let exits = std::mem::take(&mut self.world.exits_pending);
        let w = self.config.params.reward_window as usize;
        if self.window.len() == w {
            self.window.remove(0);
        }
        self.window.push(exits);
        let reward = self.window.iter().map(|&q| q as f32).sum::<f32>() / self.window.len() as f32;
        self.accumulated += f64::from(reward);
        self.raw_total += u64::from(exits);
        self.t += 1;
        self.render();
        let done = self.t >= self.scenario.seconds;
        let info = StepInfo {
            exits,
            ..self.info()
        };
        Step {
            observation: self.observation(),
            reward,
            done,
            info,
        }
    }

    /// The counts now (exits: those of the last decision).
    pub fn info(&self) -> StepInfo {
        StepInfo {
            t: self.t,
            exits: self.window.last().copied().unwrap_or(0),
            raw_exits_total: self.raw_total,
            accumulated_outflow: self.accumulated,
            present: self.world.len() as u32,
            entered_total: self.world.entered,
            robot: self.robot(),
        }
    }

    /// The current observation (empty while not observing).
    pub fn observation(&self) -> &[u8] {
        if self.observing { &self.obs } else { &[] }
    }

    /// The observation's side in pixels.
    pub fn resolution(&self) -> u32 {
        self.config.resolution
    }

    /// The robot's position, if there is one.
    pub fn robot(&self) -> Option<(f32, f32)> {
        self.world.robot.map(|r| (r.x, r.y))
    }

    /// The configuration.
    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// The physical parameters.
    pub fn params(&self) -> &SimParams {
        &self.config.params
    }

    /// The corridor geometry.
    pub fn geometry(&self) -> &Geometry {
        &self.world.geom
    }

    /// Stage counters since reset.
    pub fn counters(&self) -> Counters {
        self.world.counters
    }

    /// Pedestrians exited since reset.
    pub fn exited_total(&self) -> u64 {
        self.world.exited
    }

    /// The pedestrians and the robot as columns (for renderers and checks).
    pub fn scene(&self) -> Scene<'_> {
        Scene {
            x: &self.world.x,
            y: &self.world.y,
            radius: &self.world.r,
            flow: &self.world.flow,
            robot: self.robot(),
        }
    }

    /// Pedestrian velocities (vx, vy) as columns.
    pub fn velocities(&self) -> (&[f32], &[f32]) {
        (&self.world.vx, &self.world.vy)
    }

    /// A figure of the current state (see [`render_rgb`]).
    pub fn snapshot(&self, view: (f32, f32, f32, f32), px_per_m: f32) -> RgbImage {
        render_rgb(&self.scene(), &self.world.geom, view, px_per_m)
    }

    fn render(&mut self) {
        if !self.observing {
            return;
        }
        let frame = Scene {
            x: &self.world.x,
            y: &self.world.y,
            radius: &self.world.r,
            flow: &self.world.flow,
            robot: self.world.robot.map(|r| (r.x, r.y)),
        };
        render_unchecked(&frame, self.config.resolution as usize, &mut self.obs);
    }
}

/// The outcome of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeResult {
    /// Σ of the smoothed rewards.
    pub accumulated_outflow: f64,
    /// Raw exits.
    pub raw_exits: u64,
    /// Raw exits in each second.
    pub outflow_per_second: Vec<f32>,
    /// Robot position after each decision (empty without a robot).
    pub robot_track: Vec<(f32, f32)>,
}

/// Runs one episode with `policy` choosing each action from the observation and the latest
/// counts. For fixed or absent robots the policy's answer is ignored.
pub fn run_episode(
    env: &mut Env,
    seed: u64,
    scenario: &Scenario,
    mut policy: impl FnMut(&[u8], &StepInfo) -> Action,
) -> Result<EpisodeResult, SimError> {
    env.reset(seed, scenario)?;
    let mut info = env.info();
    let mut out = EpisodeResult {
        accumulated_outflow: 0.0,
        raw_exits: 0,
        outflow_per_second: Vec::with_capacity(scenario.seconds as usize),
        robot_track: Vec::new(),
    };
    loop {
        let action = policy(env.observation(), &info);
        let step = env.step(action);
        info = step.info;
        out.outflow_per_second.push(info.exits as f32);
        if let Some(p) = info.robot {
            out.robot_track.push(p);
        }
        if step.done {
            break;
        }
    }
    out.accumulated_outflow = info.accumulated_outflow;
    out.raw_exits = info.raw_exits_total;
    Ok(out)
}
