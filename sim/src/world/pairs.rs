//! The pair kernel: the social force between every two pedestrians in range, in three passes over
//! struct-of-arrays buffers, bit-identical to a single loop over the pairs (its property test).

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
pub(super) struct PairBuf {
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
pub(super) struct PairLaw {
    pub(super) a: f32,
    pub(super) k: f32,
    pub(super) kappa: f32,
    pub(super) inv_b: f32,
    pub(super) e_cut: f32,
    pub(super) kn_exp: f32,
    pub(super) kn_body: f32,
}

impl PairBuf {
    /// The kept pairs of the current step.
    pub(super) fn len(&self) -> usize {
        self.len
    }

    /// Starts a new step (the buffers are kept).
    pub(super) fn clear(&mut self) {
        self.len = 0;
    }

    /// Room for `more` candidates beyond the kept ones (one slot of slack for the branch-free
    /// append, which writes before it knows whether to keep).
    #[inline]
    pub(super) fn reserve(&mut self, more: usize) {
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
    pub(super) fn push_run(
        &mut self,
        i: usize,
        xyr: [f32; 3],
        run: &[[f32; 3]],
        ids: &[u32],
        cutoff: f32,
    ) {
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
    pub(super) fn compute(&mut self, cols: &[[f32; 5]], law: PairLaw) {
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
    pub(super) fn scatter(&self, cols: &[[f32; 5]], acc: &mut [[f32; 5]]) {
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
    use crate::Ratio;
    use crate::world::{World, unit_normal, with_contact};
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
            let (nx, ny) = unit_normal(dx, dy, d, (1.0, 0.0));
            let gap = d - rij;
            let e = fast_exp(-gap * law.inv_b);
            let f = law.a * (e - law.e_cut);
            let kn = law.kn_exp * e;
            let (f, kn, c) = with_contact(f, kn, gap, law.k, law.kappa, law.kn_body);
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
    fn fast_exp_is_accurate() {
        let mut worst = 0.0f64;
        let mut x = -10.0f32;
        while x < 5.0 {
            let e = f64::from(fast_exp(x));
            let r = f64::from(x).exp();
            worst = worst.max((e - r).abs() / r);
            x += 0.001;
        }
        assert!(worst < 5e-6, "{worst}");
    }
}
