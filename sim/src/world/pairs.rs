//! The pair kernel: the social force between every two pedestrians in range, in three passes over
//! struct-of-arrays buffers, bit-identical to a single loop over the pairs (its property test).
//! On x86-64 with AVX2 (detected at run time) the collection and the force terms run eight pairs
//! at a time; every lane does the scalar arithmetic, so both kernels give the same bits.

/// Which instructions the pair kernel uses. Both give bit-identical results (tested); the choice
/// only changes the speed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Kernel {
    /// Plain Rust, on every target.
    #[default]
    Scalar,
    /// x86-64 AVX2, eight lanes (only where the CPU has it).
    Avx2,
}

impl Kernel {
    /// Every kernel, whether this CPU runs it or not.
    pub const ALL: [Kernel; 2] = [Kernel::Scalar, Kernel::Avx2];

    /// The kernel of this name (`name`), if there is one.
    pub fn from_name(name: &str) -> Option<Kernel> {
        Kernel::ALL.into_iter().find(|k| k.name() == name)
    }

    /// The fastest kernel this CPU runs.
    pub fn fastest() -> Kernel {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            return Kernel::Avx2;
        }
        Kernel::Scalar
    }

    /// Whether this CPU can run the kernel.
    pub fn available(self) -> bool {
        match self {
            Kernel::Scalar => true,
            Kernel::Avx2 => Kernel::fastest() == Kernel::Avx2,
        }
    }

    /// Its name on command lines and in benchmark output.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Scalar => "scalar",
            Kernel::Avx2 => "avx2",
        }
    }

    /// Runs a pass compiled for this kernel: under Avx2 inside a function with AVX2 enabled, so
    /// the `#[inline(always)]` loop the pass calls is vectorised eight lanes wide, with the same
    /// operations per lane (no FMA, so no rounding changes).
    #[inline(always)]
    pub(super) fn run(self, pass: impl FnOnce()) {
        match self {
            Kernel::Scalar => pass(),
            // SAFETY: `World::set_kernel` admits Avx2 only where the CPU has it.
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => unsafe { with_avx2(pass) },
            #[cfg(not(target_arch = "x86_64"))]
            Kernel::Avx2 => unreachable!("World::set_kernel admits Avx2 on x86-64 only"),
        }
    }
}

/// `pass` compiled with AVX2 (it and what it inlines).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn with_avx2(pass: impl FnOnce()) {
    pass()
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

/// The social force's terms for a body at (dx, dy) from the other's centre or surface point,
/// `rij` the radii it stands off by: P = c (I − n nᵀ) + kn n nᵀ and f n, as [P11, P12, P22, fx,
/// fy]. Branch-free (selects), so loops over it vectorise; `coincident` is n where d ≈ 0.
#[inline(always)]
pub(super) fn contact_terms(
    dx: f32,
    dy: f32,
    rij: f32,
    coincident: (f32, f32),
    law: PairLaw,
) -> [f32; 5] {
    let d = (dx * dx + dy * dy).sqrt();
    let apart = d > 1e-6;
    let nx = if apart { dx / d } else { coincident.0 };
    let ny = if apart { dy / d } else { coincident.1 };
    let gap = d - rij;
    let e = fast_exp(-gap * law.inv_b);
    let touching = gap < 0.0;
    let f = law.a * (e - law.e_cut);
    let f = if touching { f - law.k * gap } else { f };
    let kn = law.kn_exp * e;
    let kn = if touching { kn + law.kn_body } else { kn };
    let c = if touching { -law.kappa * gap } else { 0.0 };
    let s = kn - c;
    [
        c + s * nx * nx,
        s * nx * ny,
        c + s * ny * ny,
        f * nx,
        f * ny,
    ]
}

/// The neighbour pairs of one step in three passes, struct of arrays: `collect` keeps the pairs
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
    /// The agents i and j of each kept pair; a pair's i is the agent whose cell-list turn found
    /// it, so the pairs of one i are consecutive.
    pi: Vec<u32>,
    pj: Vec<u32>,
    // Outputs of `compute`: the implicit matrix P and the force f·n of each pair (before it,
    // `collect` leaves each pair's dx, dy and r_i + r_j in fx, fy and p11).
    p11: Vec<f32>,
    p12: Vec<f32>,
    p22: Vec<f32>,
    fx: Vec<f32>,
    fy: Vec<f32>,
}

/// The cell list as `collect` walks it: agents sorted by cell, their x, y, r in that order, and
/// per cell the two runs of the half stencil.
pub(super) struct CellList<'a> {
    /// Per cell, where its agents start in `sorted` (one more entry than cells).
    pub(super) cell_start: &'a [u32],
    /// Per cell c, cell ranges of the half stencil, each one contiguous run of `sorted`: the
    /// agents after the current one up to the end of cell `[0]` − 1 (c and its east neighbour),
    /// and cells `[1] .. [2]` (the row above: north-west, north, north-east).
    pub(super) stencil: &'a [[u32; 3]],
    pub(super) sorted: &'a [u32],
    pub(super) x: &'a [f32],
    pub(super) y: &'a [f32],
    pub(super) r: &'a [f32],
}

/// Lanes a vector step may write past the kept pairs (the compressed store writes all eight).
const SLACK: usize = 8;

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

    /// Room for `more` candidates beyond the kept ones, plus the vector store's slack.
    #[inline(always)]
    fn reserve(&mut self, more: usize) {
        let need = self.len + more + SLACK;
        if need > self.pi.len() {
            let size = need.max(2 * self.pi.len()).max(1024);
            self.pi.resize(size, 0);
            self.pj.resize(size, 0);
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

    /// Replaces the pairs with those of the cell list inside the interaction range, in the order
    /// of a walk over the cells, their agents, and each agent's half stencil.
    #[inline(never)]
    pub(super) fn collect(&mut self, kernel: Kernel, cells: &CellList<'_>, cutoff: f32) {
        match kernel {
            Kernel::Scalar => self.collect_with::<false>(cells, cutoff),
            Kernel::Avx2 => kernel.run(|| self.collect_with::<true>(cells, cutoff)),
        }
    }

    #[inline(always)]
    fn collect_with<const AVX2: bool>(&mut self, cells: &CellList<'_>, cutoff: f32) {
        self.len = 0;
        let start = |c: u32| cells.cell_start[c as usize] as usize;
        for (c, &[own_end, up_first, up_end]) in cells.stencil.iter().enumerate() {
            let (s, e) = (start(c as u32), start(c as u32 + 1));
            let own_end = start(own_end);
            let (u0, u1) = (start(up_first), start(up_end));
            for a in s..e {
                self.reserve(own_end - a - 1 + u1 - u0);
                let me = (cells.sorted[a], [cells.x[a], cells.y[a], cells.r[a]]);
                for run in [a + 1..own_end, u0..u1] {
                    #[cfg(target_arch = "x86_64")]
                    if AVX2 {
                        // SAFETY: only reached under Kernel::Avx2, which `World::set_kernel`
                        // admits only where the CPU has it; `reserve` left SLACK lanes.
                        unsafe { self.push_run_avx2(me, cells, run, cutoff) };
                        continue;
                    }
                    self.push_run(me, cells, run, cutoff);
                }
            }
        }
    }

    /// Appends agent `i` (x, y, r) paired with each agent of a run of the cell-sorted order,
    /// keeping the pairs inside the interaction range.
    #[inline(always)]
    fn push_run(
        &mut self,
        (i, me): (u32, [f32; 3]),
        cells: &CellList<'_>,
        run: std::ops::Range<usize>,
        cutoff: f32,
    ) {
        let base = self.len;
        let (xs, ys, rs) = (
            &cells.x[run.clone()],
            &cells.y[run.clone()],
            &cells.r[run.clone()],
        );
        let js = &cells.sorted[run];
        let (pi, pj) = (&mut self.pi[base..], &mut self.pj[base..]);
        let (gx, gy, gr) = (
            &mut self.fx[base..],
            &mut self.fy[base..],
            &mut self.p11[base..],
        );
        let mut kept = 0;
        for k in 0..xs.len() {
            let dx = me[0] - xs[k];
            let dy = me[1] - ys[k];
            let rij = me[2] + rs[k];
            let reach = rij + cutoff;
            let d2 = dx * dx + dy * dy;
            (pi[kept], pj[kept]) = (i, js[k]);
            (gx[kept], gy[kept], gr[kept]) = (dx, dy, rij);
            kept += usize::from(d2 < reach * reach);
        }
        self.len = base + kept;
    }

    /// `push_run` eight candidates at a time: the same test per lane, the kept lanes packed by a
    /// permutation and stored whole (up to SLACK lanes past the kept pairs are overwritten later).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    #[inline]
    fn push_run_avx2(
        &mut self,
        (i, me): (u32, [f32; 3]),
        cells: &CellList<'_>,
        run: std::ops::Range<usize>,
        cutoff: f32,
    ) {
        use std::arch::x86_64::*;
        let (xi, yi, ri) = (
            _mm256_set1_ps(me[0]),
            _mm256_set1_ps(me[1]),
            _mm256_set1_ps(me[2]),
        );
        let cut = _mm256_set1_ps(cutoff);
        let vi = _mm256_set1_epi32(i as i32);
        let mut kept = self.len;
        assert!(kept + SLACK <= self.pi.len() && run.end <= cells.x.len());
        assert!(cells.y.len() == cells.x.len() && cells.r.len() == cells.x.len());
        assert!(cells.sorted.len() == cells.x.len());
        let mut k = run.start;
        while k < run.end {
            let left = run.end - k;
            // SAFETY: lanes at or past `run.end` are masked out of the loads (no access), and
            // `kept + SLACK` stays inside the buffers: `reserve` counted every candidate.
            unsafe {
                let mask = _mm256_loadu_si256(TAIL_MASK[left.min(8)].as_ptr().cast());
                let xs = _mm256_maskload_ps(cells.x.as_ptr().add(k), mask);
                let ys = _mm256_maskload_ps(cells.y.as_ptr().add(k), mask);
                let rs = _mm256_maskload_ps(cells.r.as_ptr().add(k), mask);
                let js = _mm256_maskload_epi32(cells.sorted.as_ptr().add(k).cast(), mask);
                let dx = _mm256_sub_ps(xi, xs);
                let dy = _mm256_sub_ps(yi, ys);
                let rij = _mm256_add_ps(ri, rs);
                let reach = _mm256_add_ps(rij, cut);
                let d2 = _mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy));
                let inside = _mm256_cmp_ps::<_CMP_LT_OQ>(d2, _mm256_mul_ps(reach, reach));
                let lanes = (_mm256_movemask_ps(inside) as usize) & ((1 << left.min(8)) - 1);
                let order = _mm256_loadu_si256(COMPRESS[lanes].as_ptr().cast());
                let packed = _mm256_permutevar8x32_epi32(js, order);
                _mm256_storeu_si256(self.pj.as_mut_ptr().add(kept).cast(), packed);
                _mm256_storeu_si256(self.pi.as_mut_ptr().add(kept).cast(), vi);
                for (out, v) in [(&mut self.fx, dx), (&mut self.fy, dy), (&mut self.p11, rij)] {
                    let packed = _mm256_permutevar8x32_ps(v, order);
                    _mm256_storeu_ps(out.as_mut_ptr().add(kept), packed);
                }
                kept += lanes.count_ones() as usize;
            }
            k += 8;
        }
        self.len = kept;
    }

    /// Force terms of every kept pair: P = c (I − n nᵀ) + kn n nᵀ and f n, from the dx, dy and
    /// r_i + r_j that `collect` left in fx, fy and p11.
    #[inline(never)]
    pub(super) fn compute(&mut self, kernel: Kernel, law: PairLaw) {
        kernel.run(|| self.compute_with(law));
    }

    #[inline(always)]
    fn compute_with(&mut self, law: PairLaw) {
        let n = self.len;
        let (p11, p12, p22) = (&mut self.p11[..n], &mut self.p12[..n], &mut self.p22[..n]);
        let (fx, fy) = (&mut self.fx[..n], &mut self.fy[..n]);
        for q in 0..n {
            // Coincident centres: a fixed direction keeps this deterministic.
            [p11[q], p12[q], p22[q], fx[q], fy[q]] =
                contact_terms(fx[q], fy[q], p11[q], (1.0, 0.0), law);
        }
    }

    /// Adds every kept pair's terms to both of its agents, in pair order. Agent i's sums stay in
    /// registers over its consecutive pairs (no pair of them touches i as its j), which is the
    /// same sequence of additions as going through memory.
    #[inline(never)]
    pub(super) fn scatter(&self, cols: &[[f32; 5]], acc: &mut [[f32; 5]]) {
        let n = self.len;
        let (pi, pj) = (&self.pi[..n], &self.pj[..n]);
        let (p11, p12, p22) = (&self.p11[..n], &self.p12[..n], &self.p22[..n]);
        let (fx, fy) = (&self.fx[..n], &self.fy[..n]);
        let mut q = 0;
        while q < n {
            let i = pi[q] as usize;
            let ci = cols[i];
            let mut ai = acc[i];
            while q < n && pi[q] as usize == i {
                let j = pj[q] as usize;
                let (p11, p12, p22, fx, fy) = (p11[q], p12[q], p22[q], fx[q], fy[q]);
                let cj = &cols[j];
                ai[0] += p11;
                ai[1] += p12;
                ai[2] += p22;
                ai[3] += fx + p11 * cj[2] + p12 * cj[3];
                ai[4] += fy + p12 * cj[2] + p22 * cj[3];
                let aj = &mut acc[j];
                aj[0] += p11;
                aj[1] += p12;
                aj[2] += p22;
                aj[3] += -fx + p11 * ci[2] + p12 * ci[3];
                aj[4] += -fy + p12 * ci[2] + p22 * ci[3];
                q += 1;
            }
            acc[i] = ai;
        }
    }
}

/// Lane masks for a run's last vector: `TAIL_MASK[k]` enables the first k lanes.
const TAIL_MASK: [[i32; 8]; 9] = {
    let mut t = [[0; 8]; 9];
    let mut k = 0;
    while k <= 8 {
        let mut lane = 0;
        while lane < k {
            t[k][lane] = -1;
            lane += 1;
        }
        k += 1;
    }
    t
};

/// `COMPRESS[m]`: the indices of the set bits of m, lowest first: the permutation that packs
/// the kept lanes of a vector to its front.
const COMPRESS: [[u32; 8]; 256] = {
    let mut t = [[0; 8]; 256];
    let mut m = 0;
    while m < 256 {
        let (mut bit, mut k) = (0, 0);
        while bit < 8 {
            if (m >> bit) & 1 == 1 {
                t[m][k] = bit as u32;
                k += 1;
            }
            bit += 1;
        }
        m += 1;
    }
    t
};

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
        /// a bit of any agent's sums, in any crowd, with any kernel.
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
            let start = w.acc[..n].to_vec();
            let mut expected = start.clone();
            single_loop_pairs(&w, law, &mut expected);
            for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
                w.acc[..n].copy_from_slice(&start);
                w.set_kernel(kernel);
                w.pair_forces(law);
                prop_assert!(w.pairs.len > n, "too few pairs to test: {} for {n} agents", w.pairs.len);
                for (i, (got, want)) in w.acc[..n].iter().zip(&expected).enumerate() {
                    prop_assert_eq!(
                        got.map(f32::to_bits), want.map(f32::to_bits),
                        "agent {} with the {} kernel", i, kernel.name()
                    );
                }
            }
        }
    }

    #[test]
    fn compress_packs_the_set_lanes_to_the_front() {
        assert_eq!(COMPRESS[0b1010_0110][..4], [1, 2, 5, 7]);
        assert_eq!(COMPRESS[0xFF], [0, 1, 2, 3, 4, 5, 6, 7]);
        assert_eq!(TAIL_MASK[3], [-1, -1, -1, 0, 0, 0, 0, 0]);
    }

    #[test]
    fn kernels_are_found_by_name() {
        for kernel in Kernel::ALL {
            assert_eq!(Kernel::from_name(kernel.name()), Some(kernel));
        }
        assert_eq!(Kernel::from_name("avx512"), None);
        assert!(Kernel::fastest().available() && Kernel::Scalar.available());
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
