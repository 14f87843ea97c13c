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
    // Per pair, what `collect` leaves and what `compute` makes of it in the same place:
    //   p11: r_i + r_j → P11        p12: vx_j → P12        p22: vy_j → P22
    //   fix: dx → i's right-hand side x term, f nx + P11 vx_j + P12 vy_j;  fiy: dy → its y term
    //   fjx: vx_i → j's x term, −f nx + P11 vx_i + P12 vy_i;               fjy: vy_i → its y term
    // so that `scatter` only adds.
    p11: Vec<f32>,
    p12: Vec<f32>,
    p22: Vec<f32>,
    fix: Vec<f32>,
    fiy: Vec<f32>,
    fjx: Vec<f32>,
    fjy: Vec<f32>,
}

/// The cell list as `collect` walks it: agents sorted by cell, their x, y, r, vx, vy in that
/// order, and per cell the two runs of the half stencil.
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
    pub(super) vx: &'a [f32],
    pub(super) vy: &'a [f32],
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
                &mut self.fix,
                &mut self.fiy,
                &mut self.fjx,
                &mut self.fjy,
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
            // SAFETY: `World::set_kernel` admits Avx2 only where the CPU has it.
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => unsafe { self.collect_avx2(cells, cutoff) },
            #[cfg(not(target_arch = "x86_64"))]
            Kernel::Avx2 => unreachable!("World::set_kernel admits Avx2 on x86-64 only"),
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn collect_avx2(&mut self, cells: &CellList<'_>, cutoff: f32) {
        self.collect_with::<true>(cells, cutoff);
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
                let me = [cells.x[a], cells.y[a], cells.r[a], cells.vx[a], cells.vy[a]];
                let me = (cells.sorted[a], me);
                for run in [a + 1..own_end, u0..u1] {
                    #[cfg(target_arch = "x86_64")]
                    if AVX2 {
                        // SAFETY: only reached from `collect_avx2`; `reserve` left SLACK lanes.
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
        (i, me): (u32, [f32; 5]),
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
        let (vxs, vys) = (&cells.vx[run.clone()], &cells.vy[run.clone()]);
        let js = &cells.sorted[run];
        let (pi, pj) = (&mut self.pi[base..], &mut self.pj[base..]);
        let (gx, gy, gr) = (
            &mut self.fix[base..],
            &mut self.fiy[base..],
            &mut self.p11[base..],
        );
        let (vjx, vjy) = (&mut self.p12[base..], &mut self.p22[base..]);
        let (vix, viy) = (&mut self.fjx[base..], &mut self.fjy[base..]);
        let mut kept = 0;
        for k in 0..xs.len() {
            let dx = me[0] - xs[k];
            let dy = me[1] - ys[k];
            let rij = me[2] + rs[k];
            let reach = rij + cutoff;
            let d2 = dx * dx + dy * dy;
            (pi[kept], pj[kept]) = (i, js[k]);
            (gx[kept], gy[kept], gr[kept]) = (dx, dy, rij);
            (vjx[kept], vjy[kept], vix[kept], viy[kept]) = (vxs[k], vys[k], me[3], me[4]);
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
        (i, me): (u32, [f32; 5]),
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
        let (vxi, vyi) = (_mm256_set1_ps(me[3]), _mm256_set1_ps(me[4]));
        let cut = _mm256_set1_ps(cutoff);
        let vi = _mm256_set1_epi32(i as i32);
        let mut kept = self.len;
        assert!(kept + SLACK <= self.pi.len() && run.end <= cells.x.len());
        assert!(cells.y.len() == cells.x.len() && cells.r.len() == cells.x.len());
        assert!(cells.vx.len() == cells.x.len() && cells.vy.len() == cells.x.len());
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
                let vxs = _mm256_maskload_ps(cells.vx.as_ptr().add(k), mask);
                let vys = _mm256_maskload_ps(cells.vy.as_ptr().add(k), mask);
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
                for (out, v) in [
                    (&mut self.fix, dx),
                    (&mut self.fiy, dy),
                    (&mut self.p11, rij),
                    (&mut self.p12, vxs),
                    (&mut self.p22, vys),
                ] {
                    let packed = _mm256_permutevar8x32_ps(v, order);
                    _mm256_storeu_ps(out.as_mut_ptr().add(kept), packed);
                }
                _mm256_storeu_ps(self.fjx.as_mut_ptr().add(kept), vxi);
                _mm256_storeu_ps(self.fjy.as_mut_ptr().add(kept), vyi);
                kept += lanes.count_ones() as usize;
            }
            k += 8;
        }
        self.len = kept;
    }

    /// Force terms of every kept pair: P = c (I − n nᵀ) + kn n nᵀ and both agents' right-hand
    /// side terms f n + P v_other, from what `collect` left (see `PairBuf`'s fields).
    #[inline(never)]
    pub(super) fn compute(&mut self, kernel: Kernel, law: PairLaw) {
        match kernel {
            Kernel::Scalar => self.compute_with(law),
            // SAFETY: `World::set_kernel` admits Avx2 only where the CPU has it.
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => unsafe { self.compute_avx2(law) },
            #[cfg(not(target_arch = "x86_64"))]
            Kernel::Avx2 => unreachable!("World::set_kernel admits Avx2 on x86-64 only"),
        }
    }

    /// The same loop compiled for AVX2: eight lanes, the same operations per lane (no FMA, so
    /// no rounding changes).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn compute_avx2(&mut self, law: PairLaw) {
        self.compute_with(law);
    }

    #[inline(always)]
    fn compute_with(&mut self, law: PairLaw) {
        let n = self.len;
        let (p11, p12, p22) = (&mut self.p11[..n], &mut self.p12[..n], &mut self.p22[..n]);
        let (fix, fiy) = (&mut self.fix[..n], &mut self.fiy[..n]);
        let (fjx, fjy) = (&mut self.fjx[..n], &mut self.fjy[..n]);
        for q in 0..n {
            let (dx, dy, rij) = (fix[q], fiy[q], p11[q]);
            let (vxj, vyj, vxi, vyi) = (p12[q], p22[q], fjx[q], fjy[q]);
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
            let (a, b, d) = (c + s * nx * nx, s * nx * ny, c + s * ny * ny);
            let (fx, fy) = (f * nx, f * ny);
            (p11[q], p12[q], p22[q]) = (a, b, d);
            // The other body's velocity enters explicitly (the block-Jacobi step).
            fix[q] = fx + a * vxj + b * vyj;
            fiy[q] = fy + b * vxj + d * vyj;
            fjx[q] = -fx + a * vxi + b * vyi;
            fjy[q] = -fy + b * vxi + d * vyi;
        }
    }

    /// Adds every kept pair's terms to both of its agents, in pair order. Agent i's sums stay in
    /// registers over its consecutive pairs (no pair of them touches i as its j), which is the
    /// same sequence of additions as going through memory.
    #[inline(never)]
    pub(super) fn scatter(&self, kernel: Kernel, acc: &mut [System]) {
        match kernel {
            Kernel::Scalar => self.scatter_scalar(acc),
            // SAFETY: `World::set_kernel` admits Avx2 only where the CPU has it.
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => unsafe { self.scatter_avx2(acc) },
            #[cfg(not(target_arch = "x86_64"))]
            Kernel::Avx2 => unreachable!("World::set_kernel admits Avx2 on x86-64 only"),
        }
    }

    fn scatter_scalar(&self, acc: &mut [System]) {
        let n = self.len;
        let (pi, pj) = (&self.pi[..n], &self.pj[..n]);
        let (p11, p12, p22) = (&self.p11[..n], &self.p12[..n], &self.p22[..n]);
        let (fix, fiy, fjx, fjy) = (
            &self.fix[..n],
            &self.fiy[..n],
            &self.fjx[..n],
            &self.fjy[..n],
        );
        let mut q = 0;
        while q < n {
            let i = pi[q] as usize;
            let mut ai = acc[i];
            while q < n && pi[q] as usize == i {
                let (p11, p12, p22) = (p11[q], p12[q], p22[q]);
                ai[0] += p11;
                ai[1] += p12;
                ai[2] += p22;
                ai[3] += fix[q];
                ai[4] += fiy[q];
                let aj = &mut acc[pj[q] as usize];
                aj[0] += p11;
                aj[1] += p12;
                aj[2] += p22;
                aj[3] += fjx[q];
                aj[4] += fjy[q];
                q += 1;
            }
            acc[i] = ai;
        }
    }

    /// `scatter` eight pairs at a time: each pair's terms for i and for j transposed into one
    /// row each, and each row added to its agent's system as one vector, pair by pair in pair
    /// order: the scalar loop's additions, so its bits.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn scatter_avx2(&self, acc: &mut [System]) {
        use std::arch::x86_64::*;
        let n = self.len;
        if n == 0 {
            return;
        }
        // `collect` reserved SLACK lanes past the pairs it kept: every load below is in bounds.
        assert!(n + SLACK <= self.pi.len());
        let (pi, pj) = (&self.pi[..n], &self.pj[..n]);
        let mut current = pi[0] as usize;
        // SAFETY: a `System` is 32-byte aligned (and `acc[current]` is bounds-checked).
        let mut ai = unsafe { _mm256_load_ps(acc[current].0.as_ptr()) };
        let mut q = 0;
        while q < n {
            let left = (n - q).min(8);
            // SAFETY: q + 8 ≤ n + SLACK, inside every buffer.
            let (for_i, for_j) = unsafe {
                let load = |v: &[f32]| _mm256_loadu_ps(v.as_ptr().add(q));
                let (p11, p12, p22) = (load(&self.p11), load(&self.p12), load(&self.p22));
                (
                    rows_of(p11, p12, p22, load(&self.fix), load(&self.fiy)),
                    rows_of(p11, p12, p22, load(&self.fjx), load(&self.fjy)),
                )
            };
            let pairs = pi[q..q + left].iter().zip(&pj[q..q + left]);
            for ((&i, &j), (row_i, row_j)) in pairs.zip(for_i.iter().zip(&for_j)) {
                let (i, j) = (i as usize, j as usize);
                // SAFETY: aligned, and the indexing is bounds-checked.
                unsafe {
                    if i != current {
                        _mm256_store_ps(acc[current].0.as_mut_ptr(), ai);
                        current = i;
                        ai = _mm256_load_ps(acc[i].0.as_ptr());
                    }
                    ai = _mm256_add_ps(ai, *row_i);
                    let aj = acc[j].0.as_mut_ptr();
                    _mm256_store_ps(aj, _mm256_add_ps(_mm256_load_ps(aj), *row_j));
                }
            }
            q += 8;
        }
        // SAFETY: as above.
        unsafe { _mm256_store_ps(acc[current].0.as_mut_ptr(), ai) };
    }
}

/// Eight rows (a, b, c, d, e, 0, 0, 0), one per lane of the five vectors: an 8×8 transpose with
/// three zero vectors.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
fn rows_of(
    a: std::arch::x86_64::__m256,
    b: std::arch::x86_64::__m256,
    c: std::arch::x86_64::__m256,
    d: std::arch::x86_64::__m256,
    e: std::arch::x86_64::__m256,
) -> [std::arch::x86_64::__m256; 8] {
    use std::arch::x86_64::*;
    let z = _mm256_setzero_ps();
    // Per 128-bit half: lanes 0, 1 (lo) and 2, 3 (hi) of each half, interleaved.
    let (ab_lo, ab_hi) = (_mm256_unpacklo_ps(a, b), _mm256_unpackhi_ps(a, b));
    let (cd_lo, cd_hi) = (_mm256_unpacklo_ps(c, d), _mm256_unpackhi_ps(c, d));
    let (e_lo, e_hi) = (_mm256_unpacklo_ps(e, z), _mm256_unpackhi_ps(e, z));
    // (a, b, c, d) of lanes 0, 1, 2, 3 in the low halves and 4, 5, 6, 7 in the high ones.
    let abcd = [
        _mm256_shuffle_ps::<0x44>(ab_lo, cd_lo),
        _mm256_shuffle_ps::<0xEE>(ab_lo, cd_lo),
        _mm256_shuffle_ps::<0x44>(ab_hi, cd_hi),
        _mm256_shuffle_ps::<0xEE>(ab_hi, cd_hi),
    ];
    let e0 = [
        _mm256_shuffle_ps::<0x44>(e_lo, z),
        _mm256_shuffle_ps::<0xEE>(e_lo, z),
        _mm256_shuffle_ps::<0x44>(e_hi, z),
        _mm256_shuffle_ps::<0xEE>(e_hi, z),
    ];
    let low = |m: usize| _mm256_permute2f128_ps::<0x20>(abcd[m], e0[m]);
    let high = |m: usize| _mm256_permute2f128_ps::<0x31>(abcd[m], e0[m]);
    [
        low(0),
        low(1),
        low(2),
        low(3),
        high(0),
        high(1),
        high(2),
        high(3),
    ]
}

/// One agent's implicit system: the 2×2 matrix (m11, m12, m22) and the right-hand side (bx, by),
/// padded to eight lanes and aligned so that the AVX2 scatter adds a pair's terms to it as one
/// vector (the padding stays zero).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
#[repr(C, align(32))]
pub(super) struct System(pub(super) [f32; 8]);

impl std::ops::Deref for System {
    type Target = [f32; 8];
    fn deref(&self) -> &[f32; 8] {
        &self.0
    }
}

impl std::ops::DerefMut for System {
    fn deref_mut(&mut self) -> &mut [f32; 8] {
        &mut self.0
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
    fn single_loop_pairs(w: &World, law: PairLaw, acc: &mut [System]) {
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
