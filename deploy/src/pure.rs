//! The pure-Rust backend: the paper network's forward pass without libtorch, for robots.
//!
//! Convolutions run as im2col followed by one sgemm (`matrixmultiply`, which picks AVX2/FMA or
//! AVX-512 kernels at run time); the fully connected layers at batch 1 are matrix–vector products
//! over contiguous rows, which this file writes with independent accumulators so that the
//! compiler vectorises them. All buffers are allocated once per network.

use crate::DeployError;
use crate::weights::check_image;
use pedreg_proto::{NetConfig, Weights};
use std::sync::Arc;

/// A network ready to plan: shared weights plus this planner's own scratch buffers.
#[derive(Debug, Clone)]
pub struct PureNet {
    weights: Arc<Weights>,
    /// fc1's weights transposed to `[flat, hidden]`, so that the zeros ReLU leaves in the conv 2
    /// output skip whole rows of weights (shared between clones).
    fc1_t: Arc<Vec<f32>>,
    cols1: Vec<f32>,
    map1: Vec<f32>,
    cols2: Vec<f32>,
    map2: Vec<f32>,
    hidden: Vec<f32>,
    /// The last layer's outputs (the advantages and the value of a dueling head).
    head: Vec<f32>,
}

/// u8 → f32 / 255, as `qnet` scales images (a table gives exactly the division's values).
fn scale_table() -> [f32; 256] {
    std::array::from_fn(|i| i as f32 / 255.0)
}

impl PureNet {
    /// Allocates the scratch buffers for `weights`' shape. Clone a `PureNet` (cheap: the weights
    /// are shared) to plan on several threads.
    pub fn new(weights: Arc<Weights>) -> Self {
        let c = *weights.config();
        let (side1, side2) = weights.map_sizes();
        let (p1, p2) = (side1 * side1, side2 * side2);
        let k1 = (c.input_channels * c.conv1_kernel * c.conv1_kernel) as usize;
        let k2 = (c.conv1_filters * c.conv2_kernel * c.conv2_kernel) as usize;
        let (hidden, flat) = (c.hidden as usize, c.flat_features() as usize);
        let fc1 = weights.tensor(4);
        let mut fc1_t = vec![0.0; hidden * flat];
        for (h, row) in fc1.chunks_exact(flat).enumerate() {
            for (i, &w) in row.iter().enumerate() {
                fc1_t[i * hidden + h] = w;
            }
        }
        Self {
            fc1_t: Arc::new(fc1_t),
            cols1: vec![0.0; k1 * p1],
            map1: vec![0.0; c.conv1_filters as usize * p1],
            cols2: vec![0.0; k2 * p2],
            map2: vec![0.0; flat],
            hidden: vec![0.0; c.hidden as usize],
            head: vec![0.0; c.outputs() as usize],
            weights,
        }
    }

    pub fn weights(&self) -> &Arc<Weights> {
        &self.weights
    }

    pub fn config(&self) -> &NetConfig {
        self.weights.config()
    }

    /// Q-values, one per action, for one CHW u8 image (scaled by 1/255 inside).
    pub fn q_values(&mut self, image: &[u8]) -> Result<Vec<f32>, DeployError> {
        let mut out = vec![0.0; self.config().actions as usize];
        self.q_values_into(image, &mut out)?;
        Ok(out)
    }

    /// As [`Self::q_values`], into a caller's buffer of `actions` values.
    pub fn q_values_into(&mut self, image: &[u8], out: &mut [f32]) -> Result<(), DeployError> {
        let c = *self.config();
        check_image(&c, image)?;
        let (side1, side2) = self.weights.map_sizes();
        assert_eq!(out.len(), c.actions as usize, "one output per action");
        let w = &self.weights;
        let table = scale_table();
        let size = c.input_size as usize;
        im2col(
            image,
            |v| table[v as usize],
            Conv {
                channels: c.input_channels as usize,
                side: size,
                kernel: c.conv1_kernel as usize,
                stride: c.conv1_stride as usize,
                out_side: side1,
            },
            &mut self.cols1,
        );
        let p1 = side1 * side1;
        let k1 = (c.input_channels * c.conv1_kernel * c.conv1_kernel) as usize;
        gemm(
            c.conv1_filters as usize,
            k1,
            p1,
            w.tensor(0),
            &self.cols1,
            &mut self.map1,
        );
        bias_relu(&mut self.map1, w.tensor(1), p1);

        im2col(
            &self.map1,
            |v| v,
            Conv {
                channels: c.conv1_filters as usize,
                side: side1,
                kernel: c.conv2_kernel as usize,
                stride: c.conv2_stride as usize,
                out_side: side2,
            },
            &mut self.cols2,
        );
        let p2 = side2 * side2;
        let k2 = (c.conv1_filters * c.conv2_kernel * c.conv2_kernel) as usize;
        gemm(
            c.conv2_filters as usize,
            k2,
            p2,
            w.tensor(2),
            &self.cols2,
            &mut self.map2,
        );
        bias_relu(&mut self.map2, w.tensor(3), p2);

        self.hidden.copy_from_slice(w.tensor(5));
        sparse_axpy(&self.fc1_t, &self.map2, &mut self.hidden);
        for h in &mut self.hidden {
            *h = h.max(0.0);
        }
        if c.dueling {
            dense(w.tensor(6), w.tensor(7), &self.hidden, &mut self.head);
            pedreg_proto::dueling_q(&self.head, out);
        } else {
            dense(w.tensor(6), w.tensor(7), &self.hidden, out);
        }
        Ok(())
    }
}

#[derive(Clone, Copy)]
struct Conv {
    channels: usize,
    side: usize,
    kernel: usize,
    stride: usize,
    out_side: usize,
}

/// Unfolds a CHW input into `[channels·k·k, out_side²]` rows (PyTorch's weight order).
fn im2col<T: Copy>(src: &[T], to_f32: impl Fn(T) -> f32, conv: Conv, dst: &mut [f32]) {
    let Conv {
        channels,
        side,
        kernel,
        stride,
        out_side,
    } = conv;
    let positions = out_side * out_side;
    debug_assert_eq!(dst.len(), channels * kernel * kernel * positions);
    let mut rows = dst.chunks_exact_mut(positions);
    for c in 0..channels {
        let plane = &src[c * side * side..(c + 1) * side * side];
        for ky in 0..kernel {
            for kx in 0..kernel {
                let row = rows.next().expect("one row per (c, ky, kx)");
                for oy in 0..out_side {
                    let line = &plane[(oy * stride + ky) * side..][..side];
                    let out = &mut row[oy * out_side..(oy + 1) * out_side];
                    for (ox, o) in out.iter_mut().enumerate() {
                        *o = to_f32(line[ox * stride + kx]);
                    }
                }
            }
        }
    }
}

/// C (m×n) = A (m×k) · B (k×n), all row-major and contiguous.
fn gemm(m: usize, k: usize, n: usize, a: &[f32], b: &[f32], c: &mut [f32]) {
    assert!(a.len() == m * k && b.len() == k * n && c.len() == m * n);
    // SAFETY: the three slices hold exactly m×k, k×n and m×n values (asserted above), and the
    // strides describe dense row-major matrices inside them; `c` does not alias `a` or `b`.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            k as isize,
            1,
            b.as_ptr(),
            n as isize,
            1,
            0.0,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

/// Adds one bias per row of `width` values and applies ReLU.
fn bias_relu(maps: &mut [f32], bias: &[f32], width: usize) {
    for (row, b) in maps.chunks_exact_mut(width).zip(bias) {
        for v in row {
            *v = (*v + b).max(0.0);
        }
    }
}

/// out += Wᵀ x for a row-major `wt` of `x.len()` rows of `out.len()` values, skipping x's zeros.
fn sparse_axpy(wt: &[f32], x: &[f32], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { sparse_axpy_avx2(wt, x, out) };
        }
    }
    sparse_axpy_portable(wt, x, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn sparse_axpy_avx2(wt: &[f32], x: &[f32], out: &mut [f32]) {
    sparse_axpy_portable(wt, x, out);
}

#[inline(always)]
fn sparse_axpy_portable(wt: &[f32], x: &[f32], out: &mut [f32]) {
    let n = out.len();
    for (row, &v) in wt.chunks_exact(n).zip(x) {
        if v != 0.0 {
            for (o, w) in out.iter_mut().zip(row) {
                *o += v * w;
            }
        }
    }
}

/// out = W x + b for a row-major W of `out.len()` rows.
fn dense(weight: &[f32], bias: &[f32], x: &[f32], out: &mut [f32]) {
    for ((o, row), b) in out.iter_mut().zip(weight.chunks_exact(x.len())).zip(bias) {
        *o = dot(row, x) + b;
    }
}

/// Dot product; dispatches to an AVX2 build of the same code where the CPU has it.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { dot_avx2(a, b) };
        }
    }
    dot_portable(a, b)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
    dot_portable(a, b)
}

/// Sixteen independent partial sums, which the compiler keeps in vector registers.
#[inline(always)]
fn dot_portable(a: &[f32], b: &[f32]) -> f32 {
    const LANES: usize = 16;
    let mut acc = [0.0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..LANES {
            acc[i] += x[i] * y[i];
        }
    }
    let mut tail = 0.0;
    for (x, y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    acc.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::random_weights;

    /// A direct (loop-nest) evaluation of the same network, to check im2col + gemm against.
    fn reference(weights: &Weights, image: &[u8]) -> Vec<f32> {
        let c = weights.config();
        let (side1, side2) = weights.map_sizes();
        let conv = |input: &[f32],
                    cin: usize,
                    side: usize,
                    w: &[f32],
                    b: &[f32],
                    f: usize,
                    k: usize,
                    s: usize,
                    os: usize| {
            let mut out = vec![0.0f32; f * os * os];
            for o in 0..f {
                for oy in 0..os {
                    for ox in 0..os {
                        let mut sum = b[o] as f64;
                        for ci in 0..cin {
                            for ky in 0..k {
                                for kx in 0..k {
                                    let x = input
                                        [ci * side * side + (oy * s + ky) * side + ox * s + kx];
                                    sum += (w[((o * cin + ci) * k + ky) * k + kx] * x) as f64;
                                }
                            }
                        }
                        out[(o * os + oy) * os + ox] = (sum as f32).max(0.0);
                    }
                }
            }
            out
        };
        let x: Vec<f32> = image.iter().map(|&v| v as f32 / 255.0).collect();
        let m1 = conv(
            &x,
            c.input_channels as usize,
            c.input_size as usize,
            weights.tensor(0),
            weights.tensor(1),
            c.conv1_filters as usize,
            c.conv1_kernel as usize,
            c.conv1_stride as usize,
            side1,
        );
        let m2 = conv(
            &m1,
            c.conv1_filters as usize,
            side1,
            weights.tensor(2),
            weights.tensor(3),
            c.conv2_filters as usize,
            c.conv2_kernel as usize,
            c.conv2_stride as usize,
            side2,
        );
        let lin = |x: &[f32], w: &[f32], b: &[f32], relu: bool| -> Vec<f32> {
            w.chunks_exact(x.len())
                .zip(b)
                .map(|(row, b)| {
                    let v = row.iter().zip(x).map(|(a, b)| (a * b) as f64).sum::<f64>() as f32 + b;
                    if relu { v.max(0.0) } else { v }
                })
                .collect()
        };
        let h = lin(&m2, weights.tensor(4), weights.tensor(5), true);
        lin(&h, weights.tensor(6), weights.tensor(7), false)
    }

    #[test]
    fn matches_a_direct_loop_nest() {
        for (size, seed) in [(36u32, 1u64), (52, 2)] {
            let weights = Arc::new(random_weights(NetConfig::paper(size), seed).unwrap());
            let mut net = PureNet::new(weights.clone());
            let image: Vec<u8> = (0..3 * size * size)
                .map(|i| ((i * 37 + seed as u32) % 256) as u8)
                .collect();
            let got = net.q_values(&image).unwrap();
            let want = reference(&weights, &image);
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() < 1e-5, "{got:?} vs {want:?}");
            }
            // Scratch reuse gives the same answer.
            assert_eq!(net.q_values(&image).unwrap(), got);
        }
    }

    #[test]
    fn wrong_image_size_is_an_error() {
        let weights = Arc::new(random_weights(NetConfig::paper(36), 1).unwrap());
        let err = PureNet::new(weights)
            .q_values(&[0; 17])
            .unwrap_err()
            .to_string();
        assert!(err.contains("17 bytes") && err.contains("3x36x36"), "{err}");
    }

    #[test]
    fn dot_handles_remainders() {
        let a: Vec<f32> = (0..37).map(|i| i as f32).collect();
        let b = vec![2.0; 37];
        assert_eq!(dot(&a, &b), 2.0 * (0..37).sum::<i32>() as f32);
    }
}
