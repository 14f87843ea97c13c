//! Adam with its state in plain tensors: the same arithmetic as PyTorch's Adam, and on the CPU
//! one fused pass per parameter (like PyTorch's `fused=True`), so that the moments can be
//! checkpointed and restored bit-exactly.

use pedreg_qnet::QNet;
use tch::{Device, Kind, Tensor};

use crate::LearnerError;
use crate::config::TrainConfig;

/// Adam with its state in plain tensors.
pub(crate) struct Adam {
    lr: LearningRate,
    beta1: f64,
    beta2: f64,
    eps: f64,
    pub(crate) step: u64,
    /// (parameter, first moment, second moment) in [`pedreg_qnet::TENSOR_NAMES`] order.
    pub(crate) slots: Vec<(Tensor, Tensor, Tensor)>,
    /// The last backward's gradients, in the same order. They come from autograd as fresh
    /// tensors (`torch.autograd.grad`), not accumulated into `.grad`: that saves zeroing every
    /// gradient and an accumulation pass over each one per update.
    grads: Vec<Tensor>,
}

/// Tensors above this many elements are split across threads in the fused CPU step.
const PARALLEL_MIN: usize = 1 << 16;

impl Adam {
    pub(crate) fn new(net: &QNet, config: &TrainConfig) -> Self {
        let slots = net
            .named_tensors()
            .into_iter()
            .map(|(_, p)| {
                let m = p.zeros_like();
                let v = p.zeros_like();
                (p, m, v)
            })
            .collect();
        Self {
            lr: LearningRate {
                start: config.learning_rate,
                end: config.learning_rate_final,
                decay_steps: config.learning_rate_decay_updates,
            },
            beta1: config.adam_beta1,
            beta2: config.adam_beta2,
            eps: config.adam_eps,
            step: 0,
            slots,
            grads: Vec::new(),
        }
    }

    /// d loss / d θ for every parameter, kept for [`Adam::step`].
    pub(crate) fn backward(&mut self, loss: &Tensor) -> Result<(), LearnerError> {
        let params: Vec<&Tensor> = self.slots.iter().map(|(p, _, _)| p).collect();
        self.grads = Tensor::f_run_backward(&[loss], &params, false, false)?;
        Ok(())
    }

    /// Scales the gradients so that their global L2 norm is at most `max`; returns the norm.
    pub(crate) fn clip_grad_norm(&mut self, max: f64) -> f64 {
        let norms: Vec<Tensor> = self
            .grads
            .iter()
            .filter(|g| g.defined())
            .map(|g| g.norm().square())
            .collect();
        if norms.is_empty() {
            return 0.0;
        }
        let total = Tensor::stack(&norms, 0)
            .sum(Kind::Float)
            .sqrt()
            .double_value(&[]);
        if total > max {
            let scale = max / (total + 1e-6);
            tch::no_grad(|| {
                for g in &mut self.grads {
                    if g.defined() {
                        let _ = g.f_mul_scalar_(scale);
                    }
                }
            });
        }
        total
    }

    /// One Adam step with the gradients of the last [`Adam::backward`]: PyTorch's Adam
    /// (lerp the first moment, decay and add g² to the second, p −= lr/(1−β1ᵗ) · m /
    /// (√v / √(1−β2ᵗ) + ε)), in f32.
    pub(crate) fn step(&mut self) -> Result<(), LearnerError> {
        if self.grads.len() != self.slots.len() {
            return Err(LearnerError::Batch("Adam step without gradients".into()));
        }
        let (step_size, bias2_sqrt) = self.advance();
        let fused = self
            .slots
            .iter()
            .zip(&self.grads)
            .all(|((p, m, v), g)| fusable(p, g, m, v));
        if fused {
            self.fused_cpu_step(&self.scalars(step_size, bias2_sqrt));
        } else {
            self.tensor_step(step_size, bias2_sqrt);
        }
        Ok(())
    }

    /// Counts the step; returns lr / (1 − β1ᵗ) and √(1 − β2ᵗ).
    fn advance(&mut self) -> (f64, f64) {
        let lr = self.lr.at(self.step);
        self.step += 1;
        let t = self.step as i32;
        let bias1 = 1.0 - self.beta1.powi(t);
        let bias2_sqrt = (1.0 - self.beta2.powi(t)).sqrt();
        (lr / bias1, bias2_sqrt)
    }

    /// The learning rate the next step uses.
    pub(crate) fn learning_rate(&self) -> f64 {
        self.lr.at(self.step)
    }

    fn scalars(&self, step_size: f64, bias2_sqrt: f64) -> AdamScalars {
        AdamScalars {
            one_minus_beta1: (1.0 - self.beta1) as f32,
            beta2: self.beta2 as f32,
            one_minus_beta2: (1.0 - self.beta2) as f32,
            step_size: step_size as f32,
            bias2_sqrt: bias2_sqrt as f32,
            eps: self.eps as f32,
        }
    }

    /// The step as tensor ops, for a GPU (or an unusual layout).
    fn tensor_step(&mut self, step_size: f64, bias2_sqrt: f64) {
        let (b1, b2) = (self.beta1, self.beta2);
        tch::no_grad(|| {
            for ((p, m, v), g) in self.slots.iter_mut().zip(&self.grads) {
                if !g.defined() {
                    continue;
                }
                let _ = m.lerp_(g, 1.0 - b1);
                let _ = v.f_mul_scalar_(b2);
                let _ = v.addcmul_(g, &(g * (1.0 - b2)));
                let denom = (v.sqrt() / bias2_sqrt) + self.eps;
                let _ = p.addcdiv_(&(&*m * -step_size), &denom);
            }
        });
    }

    /// The step in one pass over each parameter (p, g, m and v read once, p, m and v written
    /// once), split across libtorch's thread count: the tensor-op step makes nine passes and
    /// four temporaries per parameter, which at 200 px (4.3 M weights in fc1) cost more than
    /// the forward of the batch. Elementwise, so the result does not depend on the split.
    fn fused_cpu_step(&self, k: &AdamScalars) {
        let threads = usize::try_from(tch::get_num_threads()).unwrap_or(1).max(1);
        let mut work: Vec<Vec<AdamChunk<'_>>> = (0..threads).map(|_| Vec::new()).collect();
        for ((p, m, v), g) in self.slots.iter().zip(&self.grads) {
            if !g.defined() {
                continue;
            }
            let n = p.numel();
            // SAFETY: `fusable` checked that all four are contiguous f32 CPU tensors of `n`
            // elements with distinct storage; the parameters, moments and gradients belong to
            // this optimizer and its network, which `&mut self` keeps from being used
            // elsewhere while the slices live (they end with this function); no autograd
            // graph holds the parameters (the backward consumed it).
            let (p, g, m, v) = unsafe {
                (
                    std::slice::from_raw_parts_mut(p.data_ptr().cast::<f32>(), n),
                    std::slice::from_raw_parts(g.data_ptr().cast::<f32>().cast_const(), n),
                    std::slice::from_raw_parts_mut(m.data_ptr().cast::<f32>(), n),
                    std::slice::from_raw_parts_mut(v.data_ptr().cast::<f32>(), n),
                )
            };
            if threads == 1 || n < PARALLEL_MIN {
                work[0].push((p, g, m, v));
                continue;
            }
            let chunk = n.div_ceil(threads);
            let chunks = p
                .chunks_mut(chunk)
                .zip(g.chunks(chunk))
                .zip(m.chunks_mut(chunk))
                .zip(v.chunks_mut(chunk));
            for (j, (((p, g), m), v)) in chunks.enumerate() {
                work[j].push((p, g, m, v));
            }
        }
        let mut work = work.into_iter();
        let mine = work.next().unwrap_or_default();
        std::thread::scope(|scope| {
            for chunks in work.filter(|w| !w.is_empty()) {
                scope.spawn(move || chunks.into_iter().for_each(|c| adam_kernel(c, k)));
            }
            mine.into_iter().for_each(|c| adam_kernel(c, k));
        });
    }
}

/// `train.learning_rate`, falling linearly to `train.learning_rate_final` over
/// `train.learning_rate_decay_updates` steps (none: constant).
#[derive(Debug, Clone, Copy)]
struct LearningRate {
    start: f64,
    end: f64,
    decay_steps: u64,
}

impl LearningRate {
    /// The rate of the step after `done` steps; it depends on the checkpointed step count only,
    /// so a resumed run goes on where it stopped.
    fn at(self, done: u64) -> f64 {
        if self.decay_steps == 0 {
            return self.start;
        }
        let progress = (done as f64 / self.decay_steps as f64).min(1.0);
        self.start + (self.end - self.start) * progress
    }
}

/// Adam's per-step constants, in the parameters' precision.
struct AdamScalars {
    one_minus_beta1: f32,
    beta2: f32,
    one_minus_beta2: f32,
    step_size: f32,
    bias2_sqrt: f32,
    eps: f32,
}

/// (parameter, gradient, first moment, second moment), the same range of each.
type AdamChunk<'a> = (&'a mut [f32], &'a [f32], &'a mut [f32], &'a mut [f32]);

fn adam_kernel((p, g, m, v): AdamChunk<'_>, k: &AdamScalars) {
    for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
        *m += k.one_minus_beta1 * (g - *m);
        *v = *v * k.beta2 + k.one_minus_beta2 * g * g;
        *p -= k.step_size * *m / (v.sqrt() / k.bias2_sqrt + k.eps);
    }
}

/// Whether the fused CPU step may run on these tensors (see [`Adam::fused_cpu_step`]).
fn fusable(p: &Tensor, g: &Tensor, m: &Tensor, v: &Tensor) -> bool {
    if !g.defined() {
        return true;
    }
    let all = [p, g, m, v];
    let n = p.numel();
    let mut ptrs: Vec<usize> = all.iter().map(|t| t.data_ptr() as usize).collect();
    ptrs.sort_unstable();
    ptrs.dedup();
    ptrs.len() == all.len()
        && all.iter().all(|t| {
            t.device() == Device::Cpu
                && t.kind() == Kind::Float
                && t.is_contiguous()
                && t.numel() == n
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use pedreg_qnet::{NetConfig, TENSOR_NAMES};

    #[test]
    fn the_fused_cpu_adam_step_matches_the_tensor_op_step() {
        tch::manual_seed(3);
        // 84 px: fc1 has 663 552 weights, so the fused step also splits it across threads.
        let net = QNet::new(NetConfig::paper(84), Device::Cpu).unwrap();
        let mut twin = QNet::new(NetConfig::paper(84), Device::Cpu).unwrap();
        twin.copy_from(&net).unwrap();
        let config = TrainConfig::default();
        let (mut fused, mut plain) = (Adam::new(&net, &config), Adam::new(&twin, &config));
        let initial: Vec<Tensor> = plain.slots.iter().map(|(p, _, _)| p.copy()).collect();
        for _ in 0..3 {
            let grads: Vec<Tensor> = fused
                .slots
                .iter()
                .map(|(p, _, _)| p.randn_like() * 0.01)
                .collect();
            assert!(
                fused
                    .slots
                    .iter()
                    .zip(&grads)
                    .all(|((p, m, v), g)| fusable(p, g, m, v))
            );
            plain.grads = grads.iter().map(Tensor::copy).collect();
            fused.grads = grads;
            let (step_size, bias2_sqrt) = fused.advance();
            fused.fused_cpu_step(&fused.scalars(step_size, bias2_sqrt));
            let (step_size, bias2_sqrt) = plain.advance();
            plain.tensor_step(step_size, bias2_sqrt);
        }
        let max = |t: Tensor| t.abs().max().double_value(&[]);
        for ((name, a), (b, p0)) in TENSOR_NAMES
            .iter()
            .zip(&fused.slots)
            .zip(plain.slots.iter().zip(&initial))
        {
            // Parameters by how far they moved (about lr per step), moments by their size.
            let moved = max(&b.0 - p0);
            assert!(moved > 1e-5, "{name} moved by {moved}");
            for (what, x, y, scale) in [
                ("p", &a.0, &b.0, moved),
                ("m", &a.1, &b.1, max(b.1.shallow_clone())),
                ("v", &a.2, &b.2, max(b.2.shallow_clone())),
            ] {
                let gap = max(x - y);
                assert!(
                    gap <= 1e-4 * scale,
                    "{what} of {name}: fused and tensor-op Adam differ by {gap} (scale {scale})"
                );
            }
        }
    }

    #[test]
    fn the_learning_rate_falls_linearly_then_holds_and_resumes_where_it_was() {
        let net = QNet::new(NetConfig::paper(84), Device::Cpu).unwrap();
        let config = TrainConfig {
            learning_rate: 1e-3,
            learning_rate_final: 1e-4,
            learning_rate_decay_updates: 4,
            ..TrainConfig::default()
        };
        let mut adam = Adam::new(&net, &config);
        let mut rates = Vec::new();
        for _ in 0..6 {
            rates.push(adam.learning_rate());
            let (step_size, _) = adam.advance();
            let bias1 = 1.0 - config.adam_beta1.powi(adam.step as i32);
            assert!((step_size * bias1 - rates.last().unwrap()).abs() < 1e-15);
        }
        let expected = [1e-3, 7.75e-4, 5.5e-4, 3.25e-4, 1e-4, 1e-4];
        for (got, want) in rates.iter().zip(expected) {
            assert!((got - want).abs() < 1e-12, "{rates:?}");
        }
        let mut resumed = Adam::new(&net, &config);
        resumed.step = 2;
        assert_eq!(resumed.learning_rate(), rates[2]);
        let constant = Adam::new(&net, &TrainConfig::default());
        assert_eq!(
            constant.learning_rate(),
            TrainConfig::default().learning_rate
        );
    }
}
