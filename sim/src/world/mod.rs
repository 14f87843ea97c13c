//! The pedestrian world: struct-of-arrays state, the social force, the integrator, spawning and
//! exits. One `substep` is one integration step of `dt`.
//!
//! Integration (per step, all agents at once, two phases over the columns):
//! 1. forces and per-agent 2×2 implicit matrices are accumulated over neighbour pairs (cell list,
//!    half stencil), walls and the robot;
//! 2. each agent solves `(m/dt + m/τ + Σ P) v' = m/dt v + m v0 e/τ + F + Σ P v_other`, then
//!    `x' = x + dt v'`, then the position guard.
//!
//! `P = c t tᵀ + dt k_n n nᵀ` holds the sliding friction (`c = κ·overlap`, always implicit, with the
//! dissipative sign at walls and the robot) and, when `implicit_contact` is on, the linearised
//! normal stiffness (`k_n = k·[overlap > 0] + (A/B) e^{(r−d)/B}`). The other body's velocity enters
//! explicitly (a block-Jacobi step): for one pair the relative velocity is multiplied by
//! `(m/dt − p)/(m/dt + p)`, of magnitude below one for every overlap, which is what keeps the
//! stiff friction stable at dt = 0.01 s where the explicit form needs overlaps below m/(κ·dt).

use std::f32::consts::FRAC_1_SQRT_2;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::geometry::{EXIT_X, Geometry};
use crate::{Ratio, SimParams};

mod navigation;
mod pairs;
mod spawn;
mod walls;

use navigation::heading;
pub use pairs::Kernel;
use pairs::{CellList, PairBuf, PairLaw, fast_exp};
use walls::{Pedestrians, WallBuf};

/// Which flow a pedestrian belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Flow {
    /// The main flow, from the west.
    A = 0,
    /// The branch flow, from the south.
    B = 1,
}

/// Spawn box of flow A (the paper's): x ~ U(−5, −3), y ~ U(4.5, 7.5).
pub const SPAWN_A: (f32, f32, f32, f32) = (-5.0, 4.5, -3.0, 7.5);
/// Spawn box of flow B (the paper's): x ~ U(0.5, 3.5), y ~ U(−5, −3).
pub const SPAWN_B: (f32, f32, f32, f32) = (0.5, -5.0, 3.5, -3.0);

/// Plain counters of what the step did, read once per episode (never logged inside the step).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    /// Integration steps since reset.
    pub steps: u64,
    /// Σ over steps of the pedestrians present (agent-steps).
    pub agent_steps: u64,
    /// Neighbour pairs inside the interaction range, summed over steps.
    pub pairs: u64,
    /// Times the wall guard moved a pedestrian back to its minimum clearance.
    pub wall_guards: u64,
    /// Times the robot guard moved a pedestrian back to its minimum clearance.
    pub robot_guards: u64,
    /// Times a speed above `max_speed` was clamped.
    pub speed_clamps: u64,
    /// Times a non-finite velocity was caught (the agent then keeps its place and stops).
    pub nonfinite: u64,
    /// Steps in which a due spawn had to wait for room.
    pub spawn_waits: u64,
}

/// The robot's kinematic state (it is passive: nothing pushes it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct RobotState {
    pub x: f32,
    pub y: f32,
    pub vx: f32,
    pub vy: f32,
}

/// The simulated crowd and its scratch buffers.
#[derive(Debug, Clone)]
pub(crate) struct World {
    pub p: SimParams,
    pub geom: Geometry,
    // State, struct of arrays.
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub vx: Vec<f32>,
    pub vy: Vec<f32>,
    pub r: Vec<f32>,
    pub v0: Vec<f32>,
    pub flow: Vec<Flow>,
    pub robot: Option<RobotState>,
    // Demand.
    rng: ChaCha8Rng,
    ratio: Ratio,
    spawned: [u64; 2],
    credit: f64,
    // Accounting.
    pub entered: u64,
    pub exited: u64,
    pub exits_pending: u32,
    pub counters: Counters,
    // Scratch (sized once to the cap; never reallocated in the step).
    /// Per agent: x, y, vx, vy, r, copied for the pair kernel.
    cols: Vec<[f32; 5]>,
    /// Per agent: the implicit 2×2 matrix (m11, m12, m22) and right-hand side (bx, by).
    acc: Vec<[f32; 5]>,
    cell_of: Vec<u32>,
    /// Per agent: its grid cell (not compacted) at the start of the step, for the wall lookup.
    grid_of: Vec<u32>,
    near_wall: Vec<bool>,
    cell_start: Vec<u32>,
    cursor: Vec<u32>,
    sorted: Vec<u32>,
    /// x, y, r of the agents in `sorted` order.
    sorted_x: Vec<f32>,
    sorted_y: Vec<f32>,
    sorted_r: Vec<f32>,
    grid: Grid,
    /// Grid cell → index among the cells that touch the walkable area (u32::MAX: none).
    compact: Vec<u32>,
    /// Per compact cell: its forward half-stencil neighbours E, NW, N, NE (u32::MAX: none).
    fwd: Vec<[u32; 4]>,
    /// Per compact cell: the same half stencil as two contiguous runs (see `CellList`).
    stencil: Vec<[u32; 3]>,
    /// The step's neighbour pairs (see `PairBuf`).
    pairs: PairBuf,
    /// The step's (pedestrian, wall) pairs in force range (see `WallBuf`).
    walls: WallBuf,
    /// The instructions of the pair passes (every kernel gives the same bits).
    kernel: Kernel,
    /// Grid cell → bit set of the walls whose reach can touch a point of the cell (every wall in
    /// the grid's border cells, where clamped positions land).
    wall_cells: Vec<u32>,
}

/// Distance beyond a pedestrian's radius within which the position guard checks walls: more
/// than one step's travel (`max_speed · dt` ≤ 0.12 m) plus the largest robot-guard push (the
/// same travel plus the robot's own 0.2 m/s · dt).
const GUARD_REACH: f32 = 0.3;

/// The unit vector along (dx, dy) of length d, or `coincident` when the points coincide (a fixed
/// direction keeps that case deterministic).
#[inline(always)]
fn unit_normal(dx: f32, dy: f32, d: f32, coincident: (f32, f32)) -> (f32, f32) {
    if d > 1e-6 {
        (dx / d, dy / d)
    } else {
        coincident
    }
}

/// A repulsion term (force f, stiffness kn) with body contact added when the bodies overlap (gap
/// < 0): the normal spring −k·gap, its stiffness, and the sliding friction coefficient c = −κ·gap.
#[inline(always)]
fn with_contact(f: f32, kn: f32, gap: f32, k: f32, kappa: f32, kn_body: f32) -> (f32, f32, f32) {
    if gap < 0.0 {
        (f - k * gap, kn + kn_body, -kappa * gap)
    } else {
        (f, kn, 0.0)
    }
}

/// The velocity without its component into a surface of normal n, where `vn` is the velocity
/// relative to the surface along n: what the position guard does after pushing someone out.
#[inline(always)]
fn cancel_inward(vx: f32, vy: f32, nx: f32, ny: f32, vn: f32) -> (f32, f32) {
    if vn < 0.0 {
        (vx - vn * nx, vy - vn * ny)
    } else {
        (vx, vy)
    }
}

/// The forward half stencil (E, NW, N, NE per cell; u32::MAX where absent) as two cell ranges
/// per cell c, `[c, own_end)` and `[up_first, up_end)`. Cells are numbered in row-major order
/// over the cells that exist, so c's east neighbour is c + 1 and the row above's existing cells
/// are consecutive: the ranges hold exactly the stencil's cells, in the stencil's order.
fn merged_stencil(fwd: &[[u32; 4]]) -> Vec<[u32; 3]> {
    fwd.iter()
        .enumerate()
        .map(|(c, &[east, nw, n, ne])| {
            let c = c as u32;
            let own_end = if east == u32::MAX {
                c + 1
            } else {
                assert_eq!(
                    east,
                    c + 1,
                    "east neighbour of cell {c} is not the next cell"
                );
                c + 2
            };
            let above: Vec<u32> = [nw, n, ne].into_iter().filter(|&q| q != u32::MAX).collect();
            let (first, end) = match (above.first(), above.last()) {
                (Some(&f), Some(&l)) => (f, l + 1),
                _ => (c, c),
            };
            assert_eq!(
                end - first,
                above.len() as u32,
                "row above cell {c} is not contiguous"
            );
            [own_end, first, end]
        })
        .collect()
}

#[derive(Debug, Clone, Copy)]
struct Grid {
    x0: f32,
    y0: f32,
    inv: f32,
    nx: usize,
    ny: usize,
}

impl Grid {
    /// Index of the cell holding (x, y); points beyond the grid land in its border cells.
    #[inline(always)]
    fn cell(&self, x: f32, y: f32) -> usize {
        let cx = (((x - self.x0) * self.inv) as usize).min(self.nx - 1);
        let cy = (((y - self.y0) * self.inv) as usize).min(self.ny - 1);
        cy * self.nx + cx
    }
}

impl World {
    pub fn new(p: SimParams) -> World {
        let geom = Geometry::new(&p);
        let cap = p.max_pedestrians as usize;
        let (x0, y0, x1, y1) = geom.bounds();
        let cs = (2.0 * p.radius_max + p.cutoff_gap).max(0.3);
        let (x0, y0) = (x0 - 1.0, y0 - 1.0);
        let nx = ((x1 + 1.0 - x0) / cs).ceil() as usize + 1;
        let ny = ((y1 + 1.0 - y0) / cs).ceil() as usize + 1;
        let v = || Vec::with_capacity(cap);
        // Only cells that touch the walkable area (with a margin) take part in the cell list.
        let mut compact = vec![u32::MAX; nx * ny];
        let mut ncompact = 0u32;
        for cy in 0..ny {
            for cx in 0..nx {
                let (ax, ay) = (x0 + cx as f32 * cs, y0 + cy as f32 * cs);
                let touches = geom.rects.iter().any(|&(rx0, ry0, rx1, ry1)| {
                    ax <= rx1 + 0.2
                        && ax + cs >= rx0 - 0.2
                        && ay <= ry1 + 0.2
                        && ay + cs >= ry0 - 0.2
                });
                if touches {
                    compact[cy * nx + cx] = ncompact;
                    ncompact += 1;
                }
            }
        }
        let mut fwd = vec![[u32::MAX; 4]; ncompact as usize];
        for cy in 0..ny {
            for cx in 0..nx {
                let c = compact[cy * nx + cx];
                if c == u32::MAX {
                    continue;
                }
                for (k, (ox, oy)) in [(1isize, 0isize), (-1, 1), (0, 1), (1, 1)]
                    .into_iter()
                    .enumerate()
                {
                    let (qx, qy) = (cx as isize + ox, cy as isize + oy);
                    if qx >= 0 && (qx as usize) < nx && (qy as usize) < ny {
                        fwd[c as usize][k] = compact[qy as usize * nx + qx as usize];
                    }
                }
            }
        }
        let ncompact = ncompact as usize;
        let stencil = merged_stencil(&fwd);
        assert!(
            geom.walls.len() <= 32,
            "wall bit sets hold at most 32 walls"
        );
        // The farthest a pedestrian's wall test reaches, with a margin for rounding.
        let far = p.radius_max + p.cutoff_gap.max(GUARD_REACH) + 0.05;
        let mut wall_cells = vec![0u32; nx * ny];
        for cy in 0..ny {
            for cx in 0..nx {
                let (ax, ay) = (x0 + cx as f32 * cs, y0 + cy as f32 * cs);
                let border = cx == 0 || cy == 0 || cx == nx - 1 || cy == ny - 1;
                for (k, w) in geom.walls.iter().enumerate() {
                    let touches = ax <= w.hi.0 + far
                        && ax + cs >= w.lo.0 - far
                        && ay <= w.hi.1 + far
                        && ay + cs >= w.lo.1 - far;
                    if border || touches {
                        wall_cells[cy * nx + cx] |= 1 << k;
                    }
                }
            }
        }
        World {
            p,
            geom,
            x: v(),
            y: v(),
            vx: v(),
            vy: v(),
            r: v(),
            v0: v(),
            flow: Vec::with_capacity(cap),
            robot: None,
            rng: ChaCha8Rng::seed_from_u64(0),
            ratio: Ratio { a: 1, b: 1 },
            spawned: [0; 2],
            credit: 0.0,
            entered: 0,
            exited: 0,
            exits_pending: 0,
            counters: Counters::default(),
            cols: vec![[0.0; 5]; cap],
            acc: vec![[0.0; 5]; cap],
            cell_of: vec![0; cap],
            grid_of: vec![0; cap],
            near_wall: vec![false; cap],
            cell_start: vec![0; ncompact + 1],
            cursor: vec![0; ncompact],
            compact,
            fwd,
            stencil,
            pairs: PairBuf::default(),
            walls: WallBuf::default(),
            kernel: Kernel::fastest(),
            wall_cells,
            sorted: vec![0; cap],
            sorted_x: vec![0.0; cap],
            sorted_y: vec![0.0; cap],
            sorted_r: vec![0.0; cap],
            grid: Grid {
                x0,
                y0,
                inv: 1.0 / cs,
                nx,
                ny,
            },
        }
    }

    pub fn reset(&mut self, seed: u64, ratio: Ratio, robot: Option<(f32, f32)>) {
        self.x.clear();
        self.y.clear();
        self.vx.clear();
        self.vy.clear();
        self.r.clear();
        self.v0.clear();
        self.flow.clear();
        self.robot = robot.map(|(x, y)| RobotState {
            x,
            y,
            vx: 0.0,
            vy: 0.0,
        });
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        self.ratio = ratio;
        self.spawned = [0; 2];
        self.credit = 0.0;
        self.entered = 0;
        self.exited = 0;
        self.exits_pending = 0;
        self.counters = Counters::default();
    }

    pub fn set_ratio(&mut self, ratio: Ratio) {
        if ratio != self.ratio {
            self.ratio = ratio;
            self.spawned = [0; 2];
        }
    }

    pub fn len(&self) -> usize {
        self.x.len()
    }

    /// One integration step of `dt`.
    pub fn substep(&mut self) {
        self.forces();
        self.integrate();
        self.remove_exited();
        self.spawn();
        self.counters.steps += 1;
        self.counters.agent_steps += self.len() as u64;
    }

    #[inline(never)]
    fn build_cells(&mut self) {
        let n = self.len();
        let g = self.grid;
        let nc = self.fwd.len();
        self.cell_start.fill(0);
        for i in 0..n {
            let cell = g.cell(self.x[i], self.y[i]);
            self.grid_of[i] = cell as u32;
            // Every pedestrian stands on the walkable area, whose cells are all in the table.
            let c = self.compact[cell];
            let c = if c == u32::MAX { 0 } else { c as usize };
            self.cell_of[i] = c as u32;
            self.cell_start[c + 1] += 1;
        }
        for c in 0..nc {
            self.cell_start[c + 1] += self.cell_start[c];
        }
        self.cursor.copy_from_slice(&self.cell_start[..nc]);
        for i in 0..n {
            let c = self.cell_of[i] as usize;
            self.sorted[self.cursor[c] as usize] = i as u32;
            self.cursor[c] += 1;
        }
    }

    #[inline(never)]
    fn forces(&mut self) {
        let law = self.prepare_forces();
        self.pair_forces(law);
        self.boundary_forces(law);
    }

    /// Builds the cell list, starts every agent's implicit system with its own terms (inertia,
    /// drive) and returns the force-law constants.
    fn prepare_forces(&mut self) -> PairLaw {
        self.build_cells();
        let n = self.len();
        let p = self.p;
        let dt = p.dt;
        let m_dt = p.mass / dt;
        let m_tau = p.mass / p.tau;
        let diag = m_dt + m_tau;
        let nav = p.navigation;
        for i in 0..n {
            let (ex, ey) = heading(nav, &self.geom, self.x[i], self.y[i], self.flow[i]);
            self.acc[i] = [
                diag,
                0.0,
                diag,
                m_dt * self.vx[i] + m_tau * self.v0[i] * ex,
                m_dt * self.vy[i] + m_tau * self.v0[i] * ey,
            ];
            self.cols[i] = [self.x[i], self.y[i], self.vx[i], self.vy[i], self.r[i]];
        }
        let inv_b = 1.0 / p.b;
        let e_cut = (-p.cutoff_gap * inv_b).exp();
        let kn_exp = if p.implicit_contact {
            dt * p.a * inv_b
        } else {
            0.0
        };
        let kn_body = if p.implicit_contact { dt * p.k } else { 0.0 };
        PairLaw {
            a: p.a,
            k: p.k,
            kappa: p.kappa,
            inv_b,
            e_cut,
            kn_exp,
            kn_body,
        }
    }

    /// Adds the pair terms of every neighbour pair to `acc` (the cell list must be current).
    #[inline(never)]
    fn pair_forces(&mut self, law: PairLaw) {
        let n = self.len();
        let cutoff = self.p.cutoff_gap;
        let World {
            cols,
            acc,
            cell_start,
            sorted,
            stencil,
            pairs,
            sorted_x,
            sorted_y,
            sorted_r,
            kernel,
            ..
        } = &mut *self;
        let cols = &cols[..n];
        // x, y, r in cell-sorted order, so that each cell's agents are one contiguous run.
        for (k, &i) in sorted[..n].iter().enumerate() {
            let c = &cols[i as usize];
            (sorted_x[k], sorted_y[k], sorted_r[k]) = (c[0], c[1], c[4]);
        }
        let cells = CellList {
            cell_start,
            stencil,
            sorted: &sorted[..n],
            x: &sorted_x[..n],
            y: &sorted_y[..n],
            r: &sorted_r[..n],
        };
        pairs.collect(*kernel, &cells, cutoff);
        pairs.compute(*kernel, law);
        pairs.scatter(cols, &mut acc[..n]);
        self.counters.pairs += self.pairs.len() as u64;
    }

    /// Selects the kernel of the pair passes (every kernel gives the same bits;
    /// `Kernel::fastest` by default).
    pub fn set_kernel(&mut self, kernel: Kernel) {
        assert!(
            kernel.available(),
            "{} kernel on a CPU without it",
            kernel.name()
        );
        self.kernel = kernel;
    }

    /// Walls (static) and the robot (moving, passive): their terms and the near-wall flags.
    #[inline(never)]
    fn boundary_forces(&mut self, law: PairLaw) {
        let n = self.len();
        let peds = Pedestrians {
            x: &self.x,
            y: &self.y,
            r: &self.r,
            grid_of: &self.grid_of[..n],
        };
        let reach = (self.p.cutoff_gap, GUARD_REACH);
        let walls = &self.geom.walls;
        self.walls.collect(
            &peds,
            walls,
            &self.wall_cells,
            reach,
            &mut self.near_wall[..n],
        );
        self.walls.compute(self.kernel, law);
        self.walls.scatter(&mut self.acc[..n]);
        self.robot_forces(law);
    }

    /// The robot's terms (after the walls': each pedestrian's sums in the order they had).
    fn robot_forces(&mut self, law: PairLaw) {
        let Some(rb) = self.robot else { return };
        let p = self.p;
        let inv_rb = 1.0 / p.robot_b;
        let e_cut = (-p.robot_cutoff_gap * inv_rb).exp();
        let kn_exp = if p.implicit_contact {
            p.dt * p.robot_a * inv_rb
        } else {
            0.0
        };
        for i in 0..self.len() {
            let (dx, dy) = (self.x[i] - rb.x, self.y[i] - rb.y);
            let rij = self.r[i] + p.robot_radius;
            let reach = rij + p.robot_cutoff_gap;
            let d2 = dx * dx + dy * dy;
            if d2 >= reach * reach {
                continue;
            }
            let d = d2.sqrt();
            let (nx, ny) = unit_normal(dx, dy, d, (1.0, 0.0));
            let gap = d - rij;
            let e = fast_exp(-gap * inv_rb);
            let f = p.robot_a * (e - e_cut);
            let kn = kn_exp * e;
            let (f, kn, c) = with_contact(f, kn, gap, p.k, p.kappa, law.kn_body);
            let q = kn - c;
            let (p11, p12, p22) = (c + q * nx * nx, q * nx * ny, c + q * ny * ny);
            let a = &mut self.acc[i];
            a[0] += p11;
            a[1] += p12;
            a[2] += p22;
            a[3] += f * nx + p11 * rb.vx + p12 * rb.vy;
            a[4] += f * ny + p12 * rb.vx + p22 * rb.vy;
        }
    }

    #[inline(never)]
    fn integrate(&mut self) {
        let n = self.len();
        let p = self.p;
        let dt = p.dt;
        let vmax2 = p.max_speed * p.max_speed;
        for i in 0..n {
            let (a, b, c) = (self.acc[i][0], self.acc[i][1], self.acc[i][2]);
            let det = a * c - b * b;
            let mut vx = (c * self.acc[i][3] - b * self.acc[i][4]) / det;
            let mut vy = (a * self.acc[i][4] - b * self.acc[i][3]) / det;
            if !(vx.is_finite() && vy.is_finite()) {
                self.counters.nonfinite += 1;
                self.vx[i] = 0.0;
                self.vy[i] = 0.0;
                continue;
            }
            let s2 = vx * vx + vy * vy;
            if s2 > vmax2 {
                let k = p.max_speed / s2.sqrt();
                vx *= k;
                vy *= k;
                self.counters.speed_clamps += 1;
            }
            let (ox, oy) = (self.x[i], self.y[i]);
            let mut px = ox + dt * vx;
            let mut py = oy + dt * vy;
            // Position guard: the robot first, then the walls (walls win).
            if let Some(rb) = self.robot {
                let (dx, dy) = (px - rb.x, py - rb.y);
                let min = p.guard_fraction * (self.r[i] + p.robot_radius);
                let d2 = dx * dx + dy * dy;
                if d2 < min * min {
                    let d = d2.sqrt();
                    let (nx, ny) = unit_normal(dx, dy, d, (1.0, 0.0));
                    px = rb.x + nx * min;
                    py = rb.y + ny * min;
                    let vn = (vx - rb.vx) * nx + (vy - rb.vy) * ny;
                    (vx, vy) = cancel_inward(vx, vy, nx, ny, vn);
                    self.counters.robot_guards += 1;
                }
            }
            let min = p.guard_fraction * self.r[i];
            // A pedestrian farther than GUARD_REACH beyond its radius from every wall at the
            // start of the step cannot reach its guard distance in one step, nor any wall that
            // is not a candidate of its cell (they are farther still), in wall order as before.
            let mut candidates = if self.near_wall[i] {
                self.wall_cells[self.grid_of[i] as usize]
            } else {
                0
            };
            while candidates != 0 {
                let w = &self.geom.walls[candidates.trailing_zeros() as usize];
                candidates &= candidates - 1;
                let (_, _, t) = w.closest(px, py);
                if !(0.0..=1.0).contains(&t) {
                    continue;
                }
                let (nx, ny) = w.normal;
                let s = (px - w.a.0) * nx + (py - w.a.1) * ny;
                if s < min && s > -crate::geometry::GUARD_DEPTH {
                    px += (min - s) * nx;
                    py += (min - s) * ny;
                    let vn = vx * nx + vy * ny;
                    (vx, vy) = cancel_inward(vx, vy, nx, ny, vn);
                    self.counters.wall_guards += 1;
                }
            }
            let corners: &[(f32, f32)] = if self.near_wall[i] {
                &self.geom.corners
            } else {
                &[]
            };
            for &(cx, cy) in corners {
                let (dx, dy) = (px - cx, py - cy);
                let d2 = dx * dx + dy * dy;
                if d2 < min * min && self.geom.walkable(px, py) {
                    let d = d2.sqrt();
                    let (nx, ny) = unit_normal(dx, dy, d, (FRAC_1_SQRT_2, FRAC_1_SQRT_2));
                    px = cx + nx * min;
                    py = cy + ny * min;
                    let vn = vx * nx + vy * ny;
                    (vx, vy) = cancel_inward(vx, vy, nx, ny, vn);
                    self.counters.wall_guards += 1;
                }
            }
            if !self.geom.walkable(px, py) {
                // Cannot happen with the guard above; kept as the last line of defence.
                px = ox;
                py = oy;
                vx = 0.0;
                vy = 0.0;
                self.counters.wall_guards += 1;
            }
            self.x[i] = px;
            self.y[i] = py;
            self.vx[i] = vx;
            self.vy[i] = vy;
        }
    }

    #[inline(never)]
    fn remove_exited(&mut self) {
        let mut i = 0;
        while i < self.len() {
            if self.x[i] >= EXIT_X {
                self.x.swap_remove(i);
                self.y.swap_remove(i);
                self.vx.swap_remove(i);
                self.vy.swap_remove(i);
                self.r.swap_remove(i);
                self.v0.swap_remove(i);
                self.flow.swap_remove(i);
                self.exited += 1;
                self.exits_pending += 1;
            } else {
                i += 1;
            }
        }
    }
}
