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

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::geometry::{EXIT_X, Geometry};
use crate::{Injection, Navigation, Ratio, SimParams};

/// The desired direction of a pedestrian of `flow` at (x, y) under the navigation rule.
#[inline(always)]
fn heading(nav: Navigation, geom: &Geometry, x: f32, y: f32, flow: Flow) -> (f32, f32) {
    // The corridor starts at x = 4; below y = 4 is the branch channel.
    match (nav, flow) {
        (Navigation::Geodesic, _) | (Navigation::Waypoint { .. }, Flow::A) => geom.direction(x, y),
        (Navigation::Headings { .. }, Flow::A) => {
            if y < 4.0 {
                (0.0, 1.0)
            } else {
                (1.0, 0.0)
            }
        }
        (Navigation::Headings { turn_y }, Flow::B) => {
            if y < turn_y && x < 4.0 {
                (0.0, 1.0)
            } else {
                (1.0, 0.0)
            }
        }
        (Navigation::Target { x: tx, y: ty }, _) => {
            let (dx, dy) = (tx - x, ty - y);
            let d = (dx * dx + dy * dy).sqrt();
            if x < tx && d > 1e-3 {
                (dx / d, dy / d)
            } else {
                (1.0, 0.0)
            }
        }
        (Navigation::Waypoint { x: wx, y: wy }, Flow::B) => {
            let (dx, dy) = (wx - x, wy - y);
            let d = (dx * dx + dy * dy).sqrt();
            if y < wy && x < 4.0 && d > 1e-3 {
                (dx / d, dy / d)
            } else {
                geom.direction(x, y)
            }
        }
    }
}

/// e^x to about 3·10⁻⁶ relative error for x ∈ [−80, 80], deterministic and branch-free
/// (2^k by exponent bits, 2^f for f ∈ [−0.5, 0.5] by its degree-6 Taylor polynomial). The
/// exponential repulsion is evaluated for every pair in range, and libm's expf measured at 12% of
/// the step.
#[inline(always)]
pub(crate) fn fast_exp(x: f32) -> f32 {
    let t = x.clamp(-80.0, 80.0) * std::f32::consts::LOG2_E;
    // Round to nearest without a libm call: truncation of a positive number is its floor.
    let k = (t + 128.5) as i32 - 128;
    let f = t - k as f32;
    const C1: f32 = std::f32::consts::LN_2;
    const C2: f32 = 0.240_226_5;
    const C3: f32 = 0.055_504_11;
    const C4: f32 = 0.009_618_129;
    const C5: f32 = 0.001_333_355_8;
    const C6: f32 = 0.000_154_035_3;
    let p = 1.0 + f * (C1 + f * (C2 + f * (C3 + f * (C4 + f * (C5 + f * C6)))));
    f32::from_bits(((k + 127) as u32) << 23) * p
}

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
    sorted_xyr: Vec<[f32; 3]>,
    grid: Grid,
    /// Grid cell → index among the cells that touch the walkable area (u32::MAX: none).
    compact: Vec<u32>,
    /// Per compact cell: its forward half-stencil neighbours E, NW, N, NE (u32::MAX: none).
    fwd: Vec<[u32; 4]>,
    /// The step's neighbour pairs (see `PairBuf`).
    pairs: PairBuf,
    /// Grid cell → bit set of the walls whose reach can touch a point of the cell (every wall in
    /// the grid's border cells, where clamped positions land).
    wall_cells: Vec<u32>,
}

/// Distance beyond a pedestrian's radius within which the position guard checks walls: more
/// than one step's travel (`max_speed · dt` ≤ 0.12 m) plus the largest robot-guard push (the
/// same travel plus the robot's own 0.2 m/s · dt).
const GUARD_REACH: f32 = 0.3;

/// The neighbour pairs of one step in three passes, struct of arrays: `push_run` keeps the pairs
/// in interaction range (branch-free), `compute` evaluates the force terms of all of them in one
/// loop the compiler vectorises, `scatter` adds them to both agents in the original pair order.
/// Every pair's arithmetic is the scalar expression, and every agent's sums are taken in the same
/// order as a single loop over the pairs would take them, so the results are bit-identical to it
/// (the published HRI maps depend on that).
///
/// The buffers grow to the largest pair count seen and are then reused: no allocation in a
/// steady-state step.
#[derive(Debug, Clone, Default)]
struct PairBuf {
    len: usize,
    /// The agents (i, j) of each kept pair.
    ij: Vec<[u32; 2]>,
    // Outputs of `compute`: the implicit matrix P and the force f·n of each pair.
    p11: Vec<f32>,
    p12: Vec<f32>,
    p22: Vec<f32>,
    fx: Vec<f32>,
    fy: Vec<f32>,
}

/// The force-law constants the pair terms need.
#[derive(Debug, Clone, Copy)]
struct PairLaw {
    a: f32,
    k: f32,
    kappa: f32,
    inv_b: f32,
    e_cut: f32,
    kn_exp: f32,
    kn_body: f32,
}

impl PairBuf {
    /// Room for `more` candidates beyond the kept ones (one slot of slack for the branch-free
    /// append, which writes before it knows whether to keep).
    #[inline]
    fn reserve(&mut self, more: usize) {
        let need = self.len + more + 1;
        if need > self.ij.len() {
            let size = need.max(2 * self.ij.len()).max(1024);
            self.ij.resize(size, [0; 2]);
            for v in [
                &mut self.p11,
                &mut self.p12,
                &mut self.p22,
                &mut self.fx,
                &mut self.fy,
            ] {
                v.resize(size, 0.0);
            }
        }
    }

    /// Appends agent `i` (x, y, r) paired with each agent of a run of the cell-sorted order,
    /// keeping the pairs inside the interaction range.
    #[inline(always)]
    fn push_run(&mut self, i: usize, xyr: [f32; 3], run: &[[f32; 3]], ids: &[u32], cutoff: f32) {
        let ij = &mut self.ij[self.len..self.len + run.len() + 1];
        let mut kept = 0;
        for (other, &j) in run.iter().zip(ids) {
            let dx = xyr[0] - other[0];
            let dy = xyr[1] - other[1];
            let reach = xyr[2] + other[2] + cutoff;
            let d2 = dx * dx + dy * dy;
            ij[kept] = [i as u32, j];
            kept += usize::from(d2 < reach * reach);
        }
        self.len += kept;
    }

    /// Force terms of every kept pair: P = c (I − n nᵀ) + kn n nᵀ and f n.
    #[inline(never)]
    fn compute(&mut self, cols: &[[f32; 5]], law: PairLaw) {
        let n = self.len;
        let (p11, p12, p22) = (&mut self.p11[..n], &mut self.p12[..n], &mut self.p22[..n]);
        let (fx, fy) = (&mut self.fx[..n], &mut self.fy[..n]);
        // Gather dx, dy (into fx, fy) and r_i + r_j (into p11) first, so that the arithmetic
        // below runs over plain arrays and vectorises.
        for (q, &[i, j]) in self.ij[..n].iter().enumerate() {
            let (ci, cj) = (&cols[i as usize], &cols[j as usize]);
            fx[q] = ci[0] - cj[0];
            fy[q] = ci[1] - cj[1];
            p11[q] = ci[4] + cj[4];
        }
        for q in 0..n {
            let (dx, dy, rij) = (fx[q], fy[q], p11[q]);
            let d = (dx * dx + dy * dy).sqrt();
            // Coincident centres: a fixed direction keeps this deterministic.
            let apart = d > 1e-6;
            let nx = if apart { dx / d } else { 1.0 };
            let ny = if apart { dy / d } else { 0.0 };
            let gap = d - rij;
            let e = fast_exp(-gap * law.inv_b);
            let touching = gap < 0.0;
            let f = law.a * (e - law.e_cut);
            let f = if touching { f - law.k * gap } else { f };
            let kn = law.kn_exp * e;
            let kn = if touching { kn + law.kn_body } else { kn };
            let c = if touching { -law.kappa * gap } else { 0.0 };
            let s = kn - c;
            p11[q] = c + s * nx * nx;
            p12[q] = s * nx * ny;
            p22[q] = c + s * ny * ny;
            fx[q] = f * nx;
            fy[q] = f * ny;
        }
    }

    /// Adds every kept pair's terms to both of its agents, in pair order.
    #[inline(never)]
    fn scatter(&self, cols: &[[f32; 5]], acc: &mut [[f32; 5]]) {
        for q in 0..self.len {
            let (i, j) = (self.ij[q][0] as usize, self.ij[q][1] as usize);
            let (p11, p12, p22) = (self.p11[q], self.p12[q], self.p22[q]);
            let (fx, fy) = (self.fx[q], self.fy[q]);
            acc[i][0] += p11;
            acc[i][1] += p12;
            acc[i][2] += p22;
            acc[j][0] += p11;
            acc[j][1] += p12;
            acc[j][2] += p22;
            acc[i][3] += fx + p11 * cols[j][2] + p12 * cols[j][3];
            acc[i][4] += fy + p12 * cols[j][2] + p22 * cols[j][3];
            acc[j][3] += -fx + p11 * cols[i][2] + p12 * cols[i][3];
            acc[j][4] += -fy + p12 * cols[i][2] + p22 * cols[i][3];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The single loop over the pairs that `PairBuf`'s three passes replaced: the reference they
    /// must match bit for bit.
    fn single_loop_pairs(w: &World, law: PairLaw, acc: &mut [[f32; 5]]) {
        let cols = &w.cols;
        let mut pair = |i: usize, j: usize| {
            let dx = cols[i][0] - cols[j][0];
            let dy = cols[i][1] - cols[j][1];
            let rij = cols[i][4] + cols[j][4];
            let reach = rij + w.p.cutoff_gap;
            let d2 = dx * dx + dy * dy;
            if d2 >= reach * reach {
                return;
            }
            let d = d2.sqrt();
            let (nx, ny) = if d > 1e-6 {
                (dx / d, dy / d)
            } else {
                (1.0, 0.0)
            };
            let gap = d - rij;
            let e = fast_exp(-gap * law.inv_b);
            let mut f = law.a * (e - law.e_cut);
            let mut kn = law.kn_exp * e;
            let mut c = 0.0;
            if gap < 0.0 {
                f -= law.k * gap;
                kn += law.kn_body;
                c = -law.kappa * gap;
            }
            let q = kn - c;
            let (p11, p12, p22) = (c + q * nx * nx, q * nx * ny, c + q * ny * ny);
            for k in [i, j] {
                acc[k][0] += p11;
                acc[k][1] += p12;
                acc[k][2] += p22;
            }
            acc[i][3] += f * nx + p11 * cols[j][2] + p12 * cols[j][3];
            acc[i][4] += f * ny + p12 * cols[j][2] + p22 * cols[j][3];
            acc[j][3] += -f * nx + p11 * cols[i][2] + p12 * cols[i][3];
            acc[j][4] += -f * ny + p12 * cols[i][2] + p22 * cols[i][3];
        };
        let cell = |c: usize| w.cell_start[c] as usize..w.cell_start[c + 1] as usize;
        for (c, fwd) in w.fwd.iter().enumerate() {
            for a in cell(c) {
                let i = w.sorted[a] as usize;
                for &j in &w.sorted[a + 1..cell(c).end] {
                    pair(i, j as usize);
                }
                for &q in fwd.iter().filter(|&&q| q != u32::MAX) {
                    for &j in &w.sorted[cell(q as usize)] {
                        pair(i, j as usize);
                    }
                }
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(12))]
        /// The published HRI maps were computed with the single loop: the passes must not change
        /// a bit of any agent's sums, in any crowd.
        #[test]
        fn pair_passes_match_the_single_loop(
            seed in 0u64..10_000,
            ratio in 0..Ratio::TRAINING.len(),
            // From 3 s on: before that too few have entered to pair up.
            steps in 300usize..8000,
        ) {
            // The legacy calibration: the rule for the walking direction is not what is tested.
            let mut w = World::new(crate::Calibration::GeodesicV3.params());
            w.reset(seed, Ratio::TRAINING[ratio], Some((2.0, 3.0)));
            for _ in 0..steps {
                w.substep();
            }
            let law = w.prepare_forces();
            let n = w.len();
            let mut expected = w.acc[..n].to_vec();
            single_loop_pairs(&w, law, &mut expected);
            w.pair_forces(law);
            prop_assert!(w.pairs.len > n, "too few pairs to test: {} for {n} agents", w.pairs.len);
            for (i, (got, want)) in w.acc[..n].iter().zip(&expected).enumerate() {
                prop_assert_eq!(got.map(f32::to_bits), want.map(f32::to_bits), "agent {}", i);
            }
        }
    }

    #[test]
    fn headings_send_flow_b_up_its_channel_and_the_field_cuts_the_corner() {
        let g = Geometry::new(&SimParams::default());
        let b_at = |nav, x, y| heading(nav, &g, x, y, Flow::B);
        let headings = Navigation::Headings { turn_y: 4.5 };
        // Below the turn, flow B walks straight up; above it, east; flow A always east.
        assert_eq!(b_at(headings, 1.0, 3.0), (0.0, 1.0));
        assert_eq!(b_at(headings, 1.0, 4.6), (1.0, 0.0));
        assert_eq!(heading(headings, &g, -2.0, 5.0, Flow::A), (1.0, 0.0));
        // The geodesic field turns flow B toward the inner corner (4, 4) before it gets there.
        let (ex, ey) = b_at(Navigation::Geodesic, 1.0, 3.0);
        assert!(ex > 0.5 && ey > 0.0, "({ex}, {ey})");
        // The waypoint rule aims at the waypoint until level with it, then follows the field.
        let wp = Navigation::Waypoint { x: 2.0, y: 6.0 };
        let (ex, ey) = b_at(wp, 1.0, 3.0);
        assert!((ex - 1.0 / 10f32.sqrt()).abs() < 1e-5 && (ey - 3.0 / 10f32.sqrt()).abs() < 1e-5);
        assert_eq!(b_at(wp, 1.0, 6.5), g.direction(1.0, 6.5));
        // The target rule: both flows aim at the point, then walk east past it.
        let target = Navigation::Target { x: 4.0, y: 6.0 };
        let (ex, ey) = heading(target, &g, 1.0, 2.0, Flow::B);
        assert!(
            (ex - 0.6).abs() < 1e-5 && (ey - 0.8).abs() < 1e-5,
            "({ex}, {ey})"
        );
        assert_eq!(heading(target, &g, 5.0, 7.0, Flow::A), (1.0, 0.0));
    }

    #[test]
    fn fast_exp_is_accurate() {
        let mut worst = 0.0f64;
        let mut x = -10.0f32;
        while x < 5.0 {
            let e = f64::from(super::fast_exp(x));
            let r = f64::from(x).exp();
            worst = worst.max((e - r).abs() / r);
            x += 0.001;
        }
        assert!(worst < 5e-6, "{worst}");
    }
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
                    let touches = ax <= w.a.0.max(w.b.0) + far
                        && ax + cs >= w.a.0.min(w.b.0) - far
                        && ay <= w.a.1.max(w.b.1) + far
                        && ay + cs >= w.a.1.min(w.b.1) - far;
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
            pairs: PairBuf::default(),
            wall_cells,
            sorted: vec![0; cap],
            sorted_xyr: vec![[0.0; 3]; cap],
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
            fwd,
            pairs,
            sorted_xyr,
            ..
        } = &mut *self;
        let cols = &cols[..n];
        // x, y, r in cell-sorted order, so that each cell's agents are one contiguous run.
        for (slot, &i) in sorted_xyr[..n].iter_mut().zip(&sorted[..n]) {
            let c = &cols[i as usize];
            *slot = [c[0], c[1], c[4]];
        }
        let xyr = &sorted_xyr[..n];
        pairs.len = 0;
        let cell = |c: u32| {
            (
                cell_start[c as usize] as usize,
                cell_start[c as usize + 1] as usize,
            )
        };
        for (c, fwd) in fwd.iter().enumerate() {
            let (s, e) = (cell_start[c] as usize, cell_start[c + 1] as usize);
            if s == e {
                continue;
            }
            // The forward cells' runs (empty where there is no cell) and how many agents they hold.
            let mut stencil = [(0usize, 0usize); 4];
            let mut in_stencil = 0;
            for (slot, &q) in stencil.iter_mut().zip(fwd) {
                if q != u32::MAX {
                    *slot = cell(q);
                    in_stencil += slot.1 - slot.0;
                }
            }
            for a in s..e {
                pairs.reserve(e - a - 1 + in_stencil);
                let i = sorted[a] as usize;
                pairs.push_run(i, xyr[a], &xyr[a + 1..e], &sorted[a + 1..e], cutoff);
                for &(qs, qe) in &stencil {
                    pairs.push_run(i, xyr[a], &xyr[qs..qe], &sorted[qs..qe], cutoff);
                }
            }
        }
        pairs.compute(cols, law);
        pairs.scatter(cols, &mut acc[..n]);
        self.counters.pairs += self.pairs.len as u64;
    }

    /// Walls (static) and the robot (moving, passive): their terms and the near-wall flags.
    #[inline(never)]
    fn boundary_forces(&mut self, law: PairLaw) {
        let n = self.len();
        let p = self.p;
        let dt = p.dt;
        let PairLaw {
            inv_b,
            e_cut,
            kn_exp,
            kn_body,
            ..
        } = law;
        for i in 0..n {
            let (px, py, ri) = (self.x[i], self.y[i], self.r[i]);
            let reach = ri + p.cutoff_gap;
            let guard_reach = ri + GUARD_REACH;
            let mut near = false;
            let far = reach.max(guard_reach);
            // Only the walls that can be in reach from its cell, in wall order.
            let mut candidates = self.wall_cells[self.grid_of[i] as usize];
            while candidates != 0 {
                let w = &self.geom.walls[candidates.trailing_zeros() as usize];
                candidates &= candidates - 1;
                // Cheap reject by the wall's bounding box.
                if px < w.a.0.min(w.b.0) - far
                    || px > w.a.0.max(w.b.0) + far
                    || py < w.a.1.min(w.b.1) - far
                    || py > w.a.1.max(w.b.1) + far
                {
                    continue;
                }
                let (cx, cy, _) = w.closest(px, py);
                let (dx, dy) = (px - cx, py - cy);
                let d2 = dx * dx + dy * dy;
                near |= d2 < guard_reach * guard_reach;
                if d2 >= reach * reach {
                    continue;
                }
                let d = d2.sqrt();
                let (nx, ny) = if d > 1e-6 { (dx / d, dy / d) } else { w.normal };
                let gap = d - ri;
                let e = fast_exp(-gap * inv_b);
                let mut f = p.a * (e - e_cut);
                let mut kn = kn_exp * e;
                let mut c = 0.0;
                if gap < 0.0 {
                    f -= p.k * gap;
                    kn += kn_body;
                    c = -p.kappa * gap;
                }
                let q = kn - c;
                self.acc[i][0] += c + q * nx * nx;
                self.acc[i][1] += q * nx * ny;
                self.acc[i][2] += c + q * ny * ny;
                self.acc[i][3] += f * nx;
                self.acc[i][4] += f * ny;
            }
            self.near_wall[i] = near;
            if let Some(rb) = self.robot {
                let (dx, dy) = (px - rb.x, py - rb.y);
                let rij = ri + p.robot_radius;
                let reach = rij + p.robot_cutoff_gap;
                let d2 = dx * dx + dy * dy;
                if d2 < reach * reach {
                    let d = d2.sqrt();
                    let (nx, ny) = if d > 1e-6 {
                        (dx / d, dy / d)
                    } else {
                        (1.0, 0.0)
                    };
                    let gap = d - rij;
                    let inv_rb = 1.0 / p.robot_b;
                    let e = fast_exp(-gap * inv_rb);
                    let mut f = p.robot_a * (e - (-p.robot_cutoff_gap * inv_rb).exp());
                    let mut kn = if p.implicit_contact {
                        dt * p.robot_a * inv_rb * e
                    } else {
                        0.0
                    };
                    let mut c = 0.0;
                    if gap < 0.0 {
                        f -= p.k * gap;
                        kn += kn_body;
                        c = -p.kappa * gap;
                    }
                    let q = kn - c;
                    let (p11, p12, p22) = (c + q * nx * nx, q * nx * ny, c + q * ny * ny);
                    self.acc[i][0] += p11;
                    self.acc[i][1] += p12;
                    self.acc[i][2] += p22;
                    self.acc[i][3] += f * nx + p11 * rb.vx + p12 * rb.vy;
                    self.acc[i][4] += f * ny + p12 * rb.vx + p22 * rb.vy;
                }
            }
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
                    let (nx, ny) = if d > 1e-6 {
                        (dx / d, dy / d)
                    } else {
                        (1.0, 0.0)
                    };
                    px = rb.x + nx * min;
                    py = rb.y + ny * min;
                    let vn = (vx - rb.vx) * nx + (vy - rb.vy) * ny;
                    if vn < 0.0 {
                        vx -= vn * nx;
                        vy -= vn * ny;
                    }
                    self.counters.robot_guards += 1;
                }
            }
            let min = p.guard_fraction * self.r[i];
            // A pedestrian farther than GUARD_REACH beyond its radius from every wall at the
            // start of the step cannot reach its guard distance in one step.
            let walls: &[crate::Wall] = if self.near_wall[i] {
                &self.geom.walls
            } else {
                &[]
            };
            for w in walls {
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
                    if vn < 0.0 {
                        vx -= vn * nx;
                        vy -= vn * ny;
                    }
                    self.counters.wall_guards += 1;
                }
            }
            let corners: &[(f32, f32)] = if walls.is_empty() {
                &[]
            } else {
                &self.geom.corners
            };
            for &(cx, cy) in corners {
                let (dx, dy) = (px - cx, py - cy);
                let d2 = dx * dx + dy * dy;
                if d2 < min * min && self.geom.walkable(px, py) {
                    let d = d2.sqrt();
                    let (nx, ny) = if d > 1e-6 {
                        (dx / d, dy / d)
                    } else {
                        (
                            std::f32::consts::FRAC_1_SQRT_2,
                            std::f32::consts::FRAC_1_SQRT_2,
                        )
                    };
                    px = cx + nx * min;
                    py = cy + ny * min;
                    let vn = vx * nx + vy * ny;
                    if vn < 0.0 {
                        vx -= vn * nx;
                        vy -= vn * ny;
                    }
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

    fn next_flow(&self) -> Flow {
        let Ratio { a, b } = self.ratio;
        // A is due while its share is not ahead of the ratio (b == 0: always A).
        if a == 0 || (b > 0 && self.spawned[0] * u64::from(b) > self.spawned[1] * u64::from(a)) {
            Flow::B
        } else {
            Flow::A
        }
    }

    #[inline(never)]
    fn spawn(&mut self) {
        let p = self.p;
        // The first `max_pedestrians` enter as a queue does; from then on the population is closed.
        if p.injection == Injection::Recirculate && self.entered >= u64::from(p.max_pedestrians) {
            while self.len() < p.max_pedestrians as usize {
                let flow = self.next_flow();
                self.place_anyway(flow);
                self.spawned[flow as usize] += 1;
                self.entered += 1;
            }
            return;
        }
        self.credit = (self.credit + f64::from(p.demand_rate * p.dt)).min(4.0);
        while self.credit >= 1.0 && self.len() < p.max_pedestrians as usize {
            let flow = self.next_flow();
            if !self.place(flow) {
                self.counters.spawn_waits += 1;
                break;
            }
            self.credit -= 1.0;
            self.spawned[flow as usize] += 1;
            self.entered += 1;
        }
    }

    /// Tries to place one pedestrian of `flow` without overlap: in the paper's spawn box, else in
    /// the entrance channel behind it (where the queue waits when the box is full).
    fn place(&mut self, flow: Flow) -> bool {
        let p = self.p;
        let r = self.rng.random_range(p.radius_min..=p.radius_max);
        let l = self.geom.length;
        let flow = self.entering(flow);
        let (bx0, by0, bx1, by1) = match flow {
            Flow::A => SPAWN_A,
            Flow::B => SPAWN_B,
        };
        let behind = match flow {
            Flow::A => (-l + p.radius_max, by0, bx0, by1),
            Flow::B => (bx0, -l + p.radius_max, bx1, by0),
        };
        let mut regions = [(bx0, by0, bx1, by1), behind];
        if behind.0 >= behind.2 || behind.1 >= behind.3 {
            regions[1] = regions[0];
        }
        for (x0, y0, x1, y1) in regions {
            for _ in 0..p.spawn_tries {
                let px = self.rng.random_range(x0..=x1);
                let py = self.rng.random_range(y0..=y1);
                if self.free(px, py, r) {
                    self.push(px, py, r, flow);
                    return true;
                }
            }
        }
        false
    }

    /// The flow a newcomer due for `flow` joins: the validation bottleneck has flow A only.
    fn entering(&self, flow: Flow) -> Flow {
        match self.p.layout {
            crate::Layout::Merge => flow,
            crate::Layout::Bottleneck { .. } => Flow::A,
        }
    }

    /// Places one pedestrian of `flow` in its spawn box at the freest of `4 · spawn_tries` points,
    /// overlapping or not (a re-entry of `Injection::Recirculate`).
    fn place_anyway(&mut self, flow: Flow) {
        let p = self.p;
        let r = self.rng.random_range(p.radius_min..=p.radius_max);
        let flow = self.entering(flow);
        let (x0, y0, x1, y1) = match flow {
            Flow::A => SPAWN_A,
            Flow::B => SPAWN_B,
        };
        let mut best = (f32::NEG_INFINITY, x0, y0);
        // More candidates than a queued spawn tries: the box is usually full, and the deeper the
        // overlap the harder the contact force kicks the newcomer out.
        for _ in 0..4 * p.spawn_tries {
            let px = self.rng.random_range(x0..=x1);
            let py = self.rng.random_range(y0..=y1);
            let gap = self.clearance(px, py, r);
            if gap > best.0 {
                best = (gap, px, py);
            }
        }
        self.push(best.1, best.2, r, flow);
    }

    /// Appends a pedestrian at (px, py) moving at the initial speed along its heading.
    fn push(&mut self, px: f32, py: f32, r: f32, flow: Flow) {
        let p = self.p;
        let v0 = self.desired_speed();
        let (ex, ey) = heading(p.navigation, &self.geom, px, py, flow);
        self.x.push(px);
        self.y.push(py);
        self.vx.push(p.initial_speed * ex);
        self.vy.push(p.initial_speed * ey);
        self.r.push(r);
        self.v0.push(v0);
        self.flow.push(flow);
    }

    /// The smallest gap between a disc of radius r at (px, py) and anyone present, m (negative:
    /// overlap; +∞ when nobody is present).
    fn clearance(&self, px: f32, py: f32, r: f32) -> f32 {
        (0..self.len())
            .map(|j| {
                let (dx, dy) = (self.x[j] - px, self.y[j] - py);
                (dx * dx + dy * dy).sqrt() - self.r[j] - r
            })
            .fold(f32::INFINITY, f32::min)
    }

    fn free(&self, px: f32, py: f32, r: f32) -> bool {
        (0..self.len()).all(|j| {
            let (dx, dy) = (self.x[j] - px, self.y[j] - py);
            let s = self.r[j] + r;
            dx * dx + dy * dy >= s * s
        })
    }

    fn desired_speed(&mut self) -> f32 {
        let p = self.p;
        if p.desired_speed_sd <= 0.0 {
            return p.desired_speed_mean;
        }
        // Box–Muller, clipped at ±3 sd.
        let u1: f32 = self.rng.random_range(f32::EPSILON..1.0);
        let u2: f32 = self.rng.random();
        let z = (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos();
        (p.desired_speed_mean + p.desired_speed_sd * z.clamp(-3.0, 3.0)).max(0.1)
    }
}
