//! The wall forces in three passes, like the pair kernel's: `collect` keeps each pedestrian's
//! walls in range (and flags those near enough for the position guard), `compute` evaluates
//! their force terms in one loop the compiler vectorises (an exponential each, which a
//! per-pedestrian loop waits on one at a time), `scatter` adds them in pedestrian and wall order.
//! Every term is the scalar expression and every sum is taken in the order of the loop over the
//! pedestrians and their walls, so the results are bit-identical to it (its property test).

use super::pairs::{Kernel, PairLaw, contact_terms};
use crate::geometry::Wall;

/// The (pedestrian, wall) pairs in force range of one step, struct of arrays. The buffers grow
/// to the largest count seen and are then reused.
#[derive(Debug, Clone, Default)]
pub(super) struct WallBuf {
    agent: Vec<u32>,
    /// From the wall's closest point to the pedestrian's centre.
    dx: Vec<f32>,
    dy: Vec<f32>,
    r: Vec<f32>,
    /// The wall's normal, the direction for a centre on the wall.
    wall_nx: Vec<f32>,
    wall_ny: Vec<f32>,
    /// The terms of each pair: the implicit matrix P and the force f·n.
    p11: Vec<f32>,
    p12: Vec<f32>,
    p22: Vec<f32>,
    fx: Vec<f32>,
    fy: Vec<f32>,
}

/// What `collect` reads of the pedestrians: positions, radii and grid cells.
pub(super) struct Pedestrians<'a> {
    pub(super) x: &'a [f32],
    pub(super) y: &'a [f32],
    pub(super) r: &'a [f32],
    pub(super) grid_of: &'a [u32],
}

impl WallBuf {
    /// Replaces the pairs with each pedestrian's walls inside `cutoff` of its surface, among
    /// those its cell lists in `wall_cells`, in pedestrian and wall order; sets `near` where a
    /// wall is within `guard_reach` of the surface.
    #[inline(never)]
    pub(super) fn collect(
        &mut self,
        peds: &Pedestrians<'_>,
        walls: &[Wall],
        wall_cells: &[u32],
        (cutoff, guard_reach): (f32, f32),
        near: &mut [bool],
    ) {
        self.agent.clear();
        self.dx.clear();
        self.dy.clear();
        self.r.clear();
        self.wall_nx.clear();
        self.wall_ny.clear();
        for (i, near) in near.iter_mut().enumerate().take(peds.x.len()) {
            let (px, py, ri) = (peds.x[i], peds.y[i], peds.r[i]);
            let reach = ri + cutoff;
            let guard = ri + guard_reach;
            let far = reach.max(guard);
            *near = false;
            let mut candidates = wall_cells[peds.grid_of[i] as usize];
            while candidates != 0 {
                let w = &walls[candidates.trailing_zeros() as usize];
                candidates &= candidates - 1;
                // Cheap reject by the wall's bounding box.
                if px < w.lo.0 - far || px > w.hi.0 + far || py < w.lo.1 - far || py > w.hi.1 + far
                {
                    continue;
                }
                let (cx, cy, _) = w.closest(px, py);
                let (dx, dy) = (px - cx, py - cy);
                let d2 = dx * dx + dy * dy;
                *near |= d2 < guard * guard;
                if d2 < reach * reach {
                    self.agent.push(i as u32);
                    self.dx.push(dx);
                    self.dy.push(dy);
                    self.r.push(ri);
                    self.wall_nx.push(w.normal.0);
                    self.wall_ny.push(w.normal.1);
                }
            }
        }
    }

    /// The force terms of every kept pair.
    #[inline(never)]
    pub(super) fn compute(&mut self, kernel: Kernel, law: PairLaw) {
        kernel.run(|| self.compute_with(law));
    }

    #[inline(always)]
    fn compute_with(&mut self, law: PairLaw) {
        let n = self.agent.len();
        for v in [
            &mut self.p11,
            &mut self.p12,
            &mut self.p22,
            &mut self.fx,
            &mut self.fy,
        ] {
            v.resize(n, 0.0);
        }
        let (dx, dy, r) = (&self.dx[..n], &self.dy[..n], &self.r[..n]);
        let (wnx, wny) = (&self.wall_nx[..n], &self.wall_ny[..n]);
        let (p11, p12, p22) = (&mut self.p11[..n], &mut self.p12[..n], &mut self.p22[..n]);
        let (fx, fy) = (&mut self.fx[..n], &mut self.fy[..n]);
        for q in 0..n {
            [p11[q], p12[q], p22[q], fx[q], fy[q]] =
                contact_terms(dx[q], dy[q], r[q], (wnx[q], wny[q]), law);
        }
    }

    /// Adds every pair's terms to its pedestrian's implicit system, in pair order.
    #[inline(never)]
    pub(super) fn scatter(&self, acc: &mut [[f32; 5]]) {
        for (q, &i) in self.agent.iter().enumerate() {
            let a = &mut acc[i as usize];
            a[0] += self.p11[q];
            a[1] += self.p12[q];
            a[2] += self.p22[q];
            a[3] += self.fx[q];
            a[4] += self.fy[q];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Ratio;
    use crate::world::pairs::fast_exp;
    use crate::world::{GUARD_REACH, World, unit_normal, with_contact};
    use proptest::prelude::*;

    /// The per-pedestrian loop the three passes replaced: the reference they must match bit for
    /// bit (the walls' terms added to `acc`, and the near-wall flags).
    fn per_pedestrian_loop(w: &World, law: PairLaw, acc: &mut [[f32; 5]], near: &mut [bool]) {
        let p = w.p;
        for i in 0..w.len() {
            let (px, py, ri) = (w.x[i], w.y[i], w.r[i]);
            let reach = ri + p.cutoff_gap;
            let guard_reach = ri + GUARD_REACH;
            near[i] = false;
            let far = reach.max(guard_reach);
            let mut candidates = w.wall_cells[w.grid_of[i] as usize];
            while candidates != 0 {
                let wall = &w.geom.walls[candidates.trailing_zeros() as usize];
                candidates &= candidates - 1;
                if px < wall.lo.0 - far
                    || px > wall.hi.0 + far
                    || py < wall.lo.1 - far
                    || py > wall.hi.1 + far
                {
                    continue;
                }
                let (cx, cy, _) = wall.closest(px, py);
                let (dx, dy) = (px - cx, py - cy);
                let d2 = dx * dx + dy * dy;
                near[i] |= d2 < guard_reach * guard_reach;
                if d2 >= reach * reach {
                    continue;
                }
                let d = d2.sqrt();
                let (nx, ny) = unit_normal(dx, dy, d, wall.normal);
                let gap = d - ri;
                let e = fast_exp(-gap * law.inv_b);
                let f = p.a * (e - law.e_cut);
                let kn = law.kn_exp * e;
                let (f, kn, c) = with_contact(f, kn, gap, p.k, p.kappa, law.kn_body);
                let q = kn - c;
                acc[i][0] += c + q * nx * nx;
                acc[i][1] += q * nx * ny;
                acc[i][2] += c + q * ny * ny;
                acc[i][3] += f * nx;
                acc[i][4] += f * ny;
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(12))]
        /// The published HRI maps were computed with the per-pedestrian loop: the passes must not
        /// change a bit of any pedestrian's sums or flags, in any crowd, with any kernel.
        #[test]
        fn wall_passes_match_the_per_pedestrian_loop(
            seed in 0u64..10_000,
            ratio in 0..Ratio::TRAINING.len(),
            steps in 300usize..8000,
        ) {
            let mut w = World::new(crate::Calibration::default().params());
            w.reset(seed, Ratio::TRAINING[ratio], Some((2.0, 3.0)));
            for _ in 0..steps {
                w.substep();
            }
            let law = w.prepare_forces();
            let n = w.len();
            let start = w.acc[..n].to_vec();
            let (mut expected, mut near) = (start.clone(), vec![true; n]);
            per_pedestrian_loop(&w, law, &mut expected, &mut near);
            prop_assert!(near.iter().any(|&b| b) && near.iter().any(|&b| !b));
            for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
                w.acc[..n].copy_from_slice(&start);
                w.near_wall[..n].fill(!near[0]);
                w.set_kernel(kernel);
                w.robot = None; // the walls alone
                w.boundary_forces(law);
                prop_assert!(w.walls.agent.len() > n / 10, "too few wall pairs: {}", w.walls.agent.len());
                prop_assert_eq!(&w.near_wall[..n], &near[..], "near flags, {} kernel", kernel.name());
                for (i, (got, want)) in w.acc[..n].iter().zip(&expected).enumerate() {
                    prop_assert_eq!(
                        got.map(f32::to_bits), want.map(f32::to_bits),
                        "pedestrian {} with the {} kernel", i, kernel.name()
                    );
                }
            }
        }
    }
}
