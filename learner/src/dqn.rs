//! The double-DQN update (paper Algorithm 1, lines 14–18) with Adam, written against `tch`.
//!
//! y = q + γ (1 − done) Q(x', argmax_u Q(x', u; θ); θ̄), computed under `no_grad` (optionally
//! over n-step returns, with the advantage-learning correction, or replaced by the Munchausen
//! target: see [`DoubleDqn::td_target`]; the (1 − done) is dropped with
//! `bootstrap_at_time_limit`); the loss is the importance-weighted mean of the squared (or
//! Huber) TD error; θ̄ ← θ every S updates.
//! Adam is pedreg's own ([`crate::adam`]), so that its moments can be checkpointed and restored
//! bit-exactly.

use std::collections::HashMap;

use pedreg_qnet::{QNet, TENSOR_NAMES, tensor_to_vec};
use tch::{Device, Kind, Reduction, Tensor};

use crate::config::{Loss, TrainConfig};
use pedreg_replay::Batch;

use crate::LearnerError;
use crate::adam::Adam;
use crate::average::WeightAverage;
use crate::source::check_batch;

/// Which weights are the policy: θ, or θ's running mean once `train.average_from` has given it a
/// sample (as evaluations record it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Policy {
    Theta,
    Average,
}

/// A batch on the training device: images already scaled to [0, 1].
pub struct DeviceBatch {
    pub observations: Tensor,
    pub next_observations: Tensor,
    /// i64 `[B]`.
    pub actions: Tensor,
    pub rewards: Tensor,
    /// 1 − done, f32 `[B]`.
    pub not_done: Tensor,
    /// The decisions each reward covers, i64 `[B]`.
    pub steps: Tensor,
    /// Importance-sampling weights, f32 `[B]`.
    pub weights: Tensor,
    /// 1 where the pilot chose the action, else 0, f32 `[B]`.
    pub demonstrations: Tensor,
    pub keys: Vec<u64>,
    pub weights_versions: Vec<u64>,
    pub len: usize,
}

impl DeviceBatch {
    /// Moves a host batch to `device` (the prefetch thread does this, off the update path).
    pub fn from_host(batch: &Batch, device: Device) -> Result<Self, LearnerError> {
        check_batch(batch)?;
        let n = batch.len();
        let (channels, size) = (batch.shape.channels as i64, batch.shape.size as i64);
        let shape = [n as i64, channels, size, size];
        let images = |bytes: &[u8]| pedreg_qnet::u8_bytes_to_input(bytes, shape, device);
        let actions: Vec<i64> = batch.actions.iter().map(|&a| a as i64).collect();
        let steps: Vec<i64> = batch.steps.iter().map(|&k| i64::from(k)).collect();
        let not_done: Vec<f32> = batch
            .dones
            .iter()
            .map(|&d| if d { 0.0 } else { 1.0 })
            .collect();
        let demonstrations: Vec<f32> = batch
            .demonstrations
            .iter()
            .map(|&d| f32::from(u8::from(d)))
            .collect();
        Ok(Self {
            observations: images(&batch.observations)?,
            next_observations: images(&batch.next_observations)?,
            actions: Tensor::from_slice(&actions).to_device(device),
            rewards: Tensor::from_slice(&batch.rewards).to_device(device),
            not_done: Tensor::from_slice(&not_done).to_device(device),
            steps: Tensor::from_slice(&steps).to_device(device),
            weights: Tensor::from_slice(&batch.weights).to_device(device),
            demonstrations: Tensor::from_slice(&demonstrations).to_device(device),
            keys: batch.keys.clone(),
            weights_versions: batch.weights_versions.clone(),
            len: n,
        })
    }
}

/// What one update measured.
#[derive(Debug, Clone, PartialEq)]
pub struct UpdateStats {
    pub loss: f64,
    /// Mean of Q(x, u; θ) over the batch.
    pub mean_q: f64,
    /// |y − Q(x, u; θ)| per transition (for priorities).
    pub td_abs: Vec<f32>,
    /// The target network was copied from the main one after this update.
    pub target_synced: bool,
    /// Update count after this update.
    pub updates: u64,
    /// The learning rate this update stepped with (`train.learning_rate_decay_updates`).
    pub learning_rate: f64,
    /// Share of the batch whose action the pilot chose (`train.demonstration_loss`).
    pub demonstration_share: f64,
}

/// γ^k and Σ_{j<k} γ^j for k = 0 ..= [`pedreg_replay::MAX_RETURN_STEPS`], computed in f64
/// (exactly γ and 1 at k = 1), as f32 tensors on `device`.
fn return_tables(gamma: f64, device: Device) -> (Tensor, Tensor) {
    let ks = 0..=pedreg_replay::MAX_RETURN_STEPS as i32;
    let discounts: Vec<f32> = ks.clone().map(|k| gamma.powi(k) as f32).collect();
    let weights: Vec<f32> = ks
        .map(|k| (0..k).map(|j| gamma.powi(j)).sum::<f64>() as f32)
        .collect();
    (
        Tensor::from_slice(&discounts).to_device(device),
        Tensor::from_slice(&weights).to_device(device),
    )
}

/// Makes glibc keep freed tensor memory for reuse instead of handing it back to the kernel.
///
/// An update allocates and frees buffers of 5–17 MB at 200 px (the input batches, conv
/// activations, fc1's gradient). glibc serves blocks that large with mmap and returns them on
/// free, or trims the heap top once 2× its adaptive threshold is free, so every update faulted in
/// and zeroed about 47 MB of fresh pages (12 000 page faults, about 9 ms of a 200 px backward on
/// this machine). With blocks up to 32 MB (glibc's maximum) from the heap and 256 MB of slack
/// before a trim, the same memory is reused; the cost is up to 256 MB kept after a peak.
/// Process-wide and idempotent; a no-op outside glibc.
fn keep_freed_tensor_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| {
            // SAFETY: mallopt only changes glibc's allocation thresholds, under its own lock;
            // memory already handed out is unaffected.
            let set = unsafe {
                libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20)
                    & libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20)
            };
            if set != 1 {
                tracing::warn!(
                    "mallopt refused the allocation thresholds; updates will page-fault more"
                );
            }
        });
    }
}

/// The main network θ, the target θ̄, Adam, the counters, and θ's average
/// (`train.average_from`).
pub struct DoubleDqn {
    main: QNet,
    target: QNet,
    adam: Adam,
    average: Option<WeightAverage>,
    config: TrainConfig,
    /// γ^k and Σ_{j<k} γ^j by k = 0 ..= MAX_RETURN_STEPS, on the training device: the
    /// bootstrap's discount and the reward offset's weight in a k-step return.
    discounts: Tensor,
    offset_weights: Tensor,
    updates: u64,
    target_version: u64,
}

/// Counters a checkpoint restores.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct DqnCounters {
    pub updates: u64,
    pub target_version: u64,
    pub adam_step: u64,
    /// Samples in θ's average (0: none yet, or averaging off; absent in older checkpoints).
    #[serde(default)]
    pub average_samples: u64,
}

impl DoubleDqn {
    /// θ freshly initialised, θ̄ = θ (Algorithm 1, lines 1–2).
    pub fn new(main: QNet, config: &TrainConfig) -> Result<Self, LearnerError> {
        keep_freed_tensor_memory();
        let mut target =
            QNet::new(*main.config(), main.device()).map_err(pedreg_qnet::QNetError::from)?;
        target.copy_from(&main)?;
        target.freeze();
        let adam = Adam::new(&main, config);
        let average = match config.average_from {
            0 => None,
            from => Some(WeightAverage::new(&main, from, config.average_every)?),
        };
        let (discounts, offset_weights) = return_tables(config.gamma, main.device());
        Ok(Self {
            main,
            target,
            adam,
            average,
            config: config.clone(),
            discounts,
            offset_weights,
            updates: 0,
            target_version: 0,
        })
    }

    pub fn main(&self) -> &QNet {
        &self.main
    }

    pub fn target(&self) -> &QNet {
        &self.target
    }

    /// The weights to evaluate and ship, and which they are: θ's average once it holds a sample,
    /// else θ.
    pub fn policy(&self) -> (Policy, &QNet) {
        match self.average() {
            Some(average) => (Policy::Average, average),
            None => (Policy::Theta, &self.main),
        }
    }

    /// θ's average, once it holds a sample (`train.average_from`).
    pub fn average(&self) -> Option<&QNet> {
        self.average.as_ref().and_then(WeightAverage::net)
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The update count at the last target sync (0: the initial copy).
    pub fn target_version(&self) -> u64 {
        self.target_version
    }

    pub fn device(&self) -> Device {
        self.main.device()
    }

    pub fn counters(&self) -> DqnCounters {
        DqnCounters {
            updates: self.updates,
            target_version: self.target_version,
            adam_step: self.adam.step,
            average_samples: self.average.as_ref().map_or(0, WeightAverage::samples),
        }
    }

    /// The double-DQN target y for a batch, computed without gradients. A reward R over k
    /// decisions (an n-step return, Σ_{j<k} γ^j q_{t+j}) gives
    /// y = (R − offset Σ_{j<k} γ^j) · scale + γ^k (1 − done) Q(x_{t+k}, …; θ̄): the centring of
    /// each q_{t+j}, summed; k = 1 is the one-step target. With
    /// `advantage_learning` α > 0 it is Bellemare et al.'s (2016) advantage-learning target,
    /// y − α (max_b Q(x, b; θ̄) − Q(x, u; θ̄)): every action but the best one loses α times its
    /// gap to the best, which widens the gaps between actions without changing which is best.
    /// With `munchausen` α > 0 it is the Munchausen target ([`Self::munchausen_target`]).
    pub fn td_target(&self, batch: &DeviceBatch) -> Tensor {
        if self.config.munchausen > 0.0 {
            return self.munchausen_target(batch);
        }
        tch::no_grad(|| {
            let next = &batch.next_observations;
            let best = self.main.forward(next).argmax(1, true);
            let evaluated = self
                .target
                .forward(next)
                .gather(1, &best, false)
                .squeeze_dim(1);
            let y = self.centred_reward(batch) + evaluated * self.bootstrap_discount(batch);
            let alpha = self.config.advantage_learning;
            if alpha == 0.0 {
                return y;
            }
            let q = self.target.forward(&batch.observations);
            let taken = q
                .gather(1, &batch.actions.unsqueeze(1), false)
                .squeeze_dim(1);
            let gap = q.amax(1, false) - taken;
            y - gap * alpha
        })
    }

    /// Vieillard et al.'s (2020) Munchausen target, with π = softmax(Q(·; θ̄) / τ):
    /// y = R' + α · clip(τ log π(u|x), l0, 0)
    ///     + γ^k (1 − done) Σ_b π(b|x') (Q(x', b; θ̄) − τ log π(b|x')),
    /// R' the centred and scaled reward of [`Self::td_target`]. The log-policy term is ≤ 0 and 0
    /// only for an action π is sure of, so every other action's target is lowered: the gaps widen,
    /// as with advantage learning, and the soft bootstrap replaces double DQN's argmax. (With
    /// n-step returns the term is the first decision's only, as in Ape-X's corrections-free n-step.)
    pub fn munchausen_target(&self, batch: &DeviceBatch) -> Tensor {
        tch::no_grad(|| {
            let (tau, alpha) = (self.config.munchausen_tau, self.config.munchausen);
            let q_next = self.target.forward(&batch.next_observations);
            let log_pi_next = (&q_next / tau).log_softmax(1, Kind::Float);
            let soft_next = (log_pi_next.exp() * (q_next - &log_pi_next * tau)).sum_dim_intlist(
                1,
                false,
                Kind::Float,
            );
            let log_pi = (self.target.forward(&batch.observations) / tau)
                .log_softmax(1, Kind::Float)
                .gather(1, &batch.actions.unsqueeze(1), false)
                .squeeze_dim(1);
            let bonus = (log_pi * tau).clamp(self.config.munchausen_clip, 0.0) * alpha;
            self.centred_reward(batch) + bonus + soft_next * self.bootstrap_discount(batch)
        })
    }

    /// (R − offset Σ_{j<k} γ^j) · scale: each decision's outflow centred, then scaled.
    fn centred_reward(&self, batch: &DeviceBatch) -> Tensor {
        let offset = self.offset_weights.index_select(0, &batch.steps) * self.config.reward_offset;
        (&batch.rewards - offset) * self.config.reward_scale
    }

    /// γ^k of each transition's k decisions.
    fn discount(&self, batch: &DeviceBatch) -> Tensor {
        self.discounts.index_select(0, &batch.steps)
    }

    /// What the bootstrapped value is multiplied by: γ^k, and 0 at an episode's end unless
    /// `bootstrap_at_time_limit`.
    fn bootstrap_discount(&self, batch: &DeviceBatch) -> Tensor {
        let discount = self.discount(batch);
        if self.config.bootstrap_at_time_limit {
            discount
        } else {
            discount * &batch.not_done
        }
    }

    /// DQfD's large-margin term per transition, given all actions' Q(x, ·; θ) and the taken
    /// one's: max_a [Q(x, a) + margin · 1(a ≠ u)] − Q(x, u) on demonstrations (≥ 0, and 0 once
    /// u leads every other action by the margin), 0 elsewhere.
    fn demonstration_margin(&self, q_all: &Tensor, q: &Tensor, batch: &DeviceBatch) -> Tensor {
        let margins = q_all
            .full_like(self.config.demonstration_margin)
            .scatter_value(1, &batch.actions.unsqueeze(1), 0.0);
        ((q_all + margins).amax(1, false) - q) * &batch.demonstrations
    }

    /// One gradient step on a batch (Algorithm 1, lines 15–18).
    pub fn update(&mut self, batch: &DeviceBatch) -> Result<UpdateStats, LearnerError> {
        let y = self.td_target(batch);
        let q_all = self.main.forward(&batch.observations);
        let q = q_all
            .gather(1, &batch.actions.unsqueeze(1), false)
            .squeeze_dim(1);
        let td = match self.config.loss {
            Loss::Mse => (&q - &y).square(),
            Loss::Huber => q.huber_loss(&y, Reduction::None, self.config.huber_delta),
        };
        let per_item = if self.config.demonstration_loss > 0.0 {
            td + self.demonstration_margin(&q_all, &q, batch) * self.config.demonstration_loss
        } else {
            td
        };
        let loss = (per_item * &batch.weights).mean(Kind::Float);
        self.adam.backward(&loss)?;
        if self.config.grad_clip_norm > 0.0 {
            self.adam.clip_grad_norm(self.config.grad_clip_norm);
        }
        let learning_rate = self.adam.learning_rate();
        self.adam.step()?;
        self.updates += 1;
        let target_synced = self.updates.is_multiple_of(self.config.target_sync_every);
        if target_synced {
            self.target.copy_from(&self.main)?;
            self.target_version = self.updates;
        }
        if let Some(average) = self.average.as_mut()
            && average.due(self.updates)
        {
            average.add(&self.main)?;
        }
        let td_abs = tensor_to_vec(&(&y - q.detach()).abs())?;
        let stats = Tensor::stack(
            &[
                loss.detach(),
                q.detach().mean(Kind::Float),
                batch.demonstrations.mean(Kind::Float),
            ],
            0,
        );
        let stats = tensor_to_vec(&stats)?;
        Ok(UpdateStats {
            loss: stats[0] as f64,
            mean_q: stats[1] as f64,
            td_abs,
            target_synced,
            updates: self.updates,
            learning_rate,
            demonstration_share: stats[2] as f64,
        })
    }

    /// Adam's moments as named tensors (`m.conv1.weight`, `v.conv1.weight`, …).
    pub fn optimizer_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (name, (_, m, v)) in TENSOR_NAMES.iter().zip(&self.adam.slots) {
            out.push((format!("m.{name}"), m.shallow_clone()));
            out.push((format!("v.{name}"), v.shallow_clone()));
        }
        out
    }

    /// Restores weights, Adam's moments, θ's average and the counters (from a checkpoint).
    /// `average` reads the average's bytes; it is called only when the counters count samples and
    /// the configuration averages (an average it no longer asks for is dropped unread).
    pub fn restore(
        &mut self,
        main: &[u8],
        target: &[u8],
        optimizer: &HashMap<String, Tensor>,
        average: impl FnOnce() -> Result<Vec<u8>, LearnerError>,
        counters: DqnCounters,
    ) -> Result<(), LearnerError> {
        self.main.load_safetensors(main)?;
        self.target.load_safetensors(target)?;
        if let Some(mean) = self.average.as_mut()
            && counters.average_samples > 0
        {
            mean.restore(&average()?, counters.average_samples)?;
        }
        for (name, (_, m, v)) in TENSOR_NAMES.iter().zip(&mut self.adam.slots) {
            for (prefix, slot) in [("m", m), ("v", v)] {
                let key = format!("{prefix}.{name}");
                let source = optimizer.get(&key).ok_or_else(|| {
                    LearnerError::Checkpoint(format!("optimizer state lacks `{key}`"))
                })?;
                if source.size() != slot.size() {
                    return Err(LearnerError::Checkpoint(format!(
                        "optimizer tensor `{key}` has shape {:?}, the network needs {:?}",
                        source.size(),
                        slot.size()
                    )));
                }
                tch::no_grad(|| slot.f_copy_(source))?;
            }
        }
        self.updates = counters.updates;
        self.target_version = counters.target_version;
        self.adam.step = counters.adam_step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pedreg_qnet::NetConfig;
    use pedreg_replay::FrameShape;

    /// A network whose output ignores the image: all weights 0, fc2.bias = `q`.
    fn constant_net(q: [f32; 4]) -> QNet {
        let mut net = QNet::new(NetConfig::paper(36), Device::Cpu).unwrap();
        let mut tensors: HashMap<String, Tensor> = net
            .named_tensors()
            .into_iter()
            .map(|(n, t)| (n, t.zeros_like()))
            .collect();
        tensors.insert("fc2.bias".into(), Tensor::from_slice(&q));
        net.load_named(&tensors).unwrap();
        net
    }

    fn host_batch(rewards: &[f32], dones: &[bool], actions: &[u32]) -> Batch {
        let n = rewards.len();
        let image = 3 * 36 * 36;
        Batch {
            keys: (0..n as u64).collect(),
            observations: (0..n * image).map(|i| (i % 251) as u8).collect(),
            next_observations: (0..n * image).map(|i| (i % 13) as u8).collect(),
            actions: actions.to_vec(),
            rewards: rewards.to_vec(),
            dones: dones.to_vec(),
            steps: vec![1; n],
            weights: vec![1.0; n],
            weights_versions: vec![0; n],
            demonstrations: vec![false; n],
            shape: FrameShape {
                channels: 3,
                size: 36,
            },
        }
    }

    /// θ outputs [1, 5, 2, 0] and θ̄ [10, 20, 30, 40] for every image: argmax under θ is action
    /// 1, which θ̄ evaluates at 20 (its own max is 40). With three transitions (rewards 1, −2,
    /// 0.5; actions 0, 1, 3; the last one terminal).
    fn distinct_target_and_batch(config: &TrainConfig) -> (DoubleDqn, DeviceBatch) {
        let mut dqn = DoubleDqn::new(constant_net([1.0, 5.0, 2.0, 0.0]), config).unwrap();
        dqn.target
            .load_safetensors(&constant_net([10.0, 20.0, 30.0, 40.0]).to_safetensors())
            .unwrap();
        let batch = host_batch(&[1.0, -2.0, 0.5], &[false, false, true], &[0, 1, 3]);
        (dqn, DeviceBatch::from_host(&batch, Device::Cpu).unwrap())
    }

    #[test]
    fn double_dqn_target_and_loss_equal_hand_computed_ones() {
        let config = TrainConfig {
            gamma: 0.5,
            ..TrainConfig::default()
        };
        let (mut dqn, device_batch) = distinct_target_and_batch(&config);
        let y = tensor_to_vec(&dqn.td_target(&device_batch)).unwrap();
        // y = q + γ Q(x', argmax_u Q(x', u; θ); θ̄) = q + 0.5 · 20, and just q when done.
        assert_eq!(y, vec![11.0, 8.0, 0.5]);
        let stats = dqn.update(&device_batch).unwrap();
        // Q(x, u; θ) = [1, 5, 0] for actions 0, 1, 3: errors 10, 3, 0.5.
        let loss = (100.0 + 9.0 + 0.25) / 3.0;
        assert!((stats.loss - loss).abs() < 1e-4, "{} vs {loss}", stats.loss);
        assert!((stats.mean_q - 2.0).abs() < 1e-6);
        assert_eq!(stats.td_abs, vec![10.0, 3.0, 0.5]);
    }

    #[test]
    fn at_the_time_limit_the_target_bootstraps_when_asked() {
        // The last transition (done, reward 0.5, the best action under θ̄) gains γ times the
        // next state's value under θ̄: 20 for double DQN (θ's argmax), and for Munchausen with
        // τ 0.03 its soft value, max_b Q(x', b; θ̄) = 40 to within 1e-6 (the test above).
        for (munchausen, next_value) in [(0.0, 20.0), (0.9, 40.0)] {
            let config = TrainConfig {
                gamma: 0.5,
                munchausen,
                ..TrainConfig::default()
            };
            let (dqn, b) = distinct_target_and_batch(&config);
            let ends = tensor_to_vec(&dqn.td_target(&b)).unwrap();
            let config = TrainConfig {
                bootstrap_at_time_limit: true,
                ..config
            };
            let (dqn, b) = distinct_target_and_batch(&config);
            let bootstraps = tensor_to_vec(&dqn.td_target(&b)).unwrap();
            assert_eq!(ends[..2], bootstraps[..2], "munchausen {munchausen}");
            assert_eq!(ends[2], 0.5, "munchausen {munchausen}");
            let want = 0.5 + 0.5 * next_value;
            assert!(
                (bootstraps[2] - want).abs() < 1e-4,
                "munchausen {munchausen}: {} vs {want}",
                bootstraps[2]
            );
        }
    }

    /// γ 0.5, rewards centred on 20 and scaled by 0.25; θ = θ̄ output [1, 5, 2, 0] everywhere.
    fn centring_dqn() -> DoubleDqn {
        let config = TrainConfig {
            gamma: 0.5,
            reward_offset: 20.0,
            reward_scale: 0.25,
            ..TrainConfig::default()
        };
        DoubleDqn::new(constant_net([1.0, 5.0, 2.0, 0.0]), &config).unwrap()
    }

    #[test]
    fn the_reward_is_centred_and_scaled_in_the_target() {
        let dqn = centring_dqn();
        let batch = host_batch(&[24.0, 16.0], &[false, true], &[0, 1]);
        let b = DeviceBatch::from_host(&batch, Device::Cpu).unwrap();
        let y = tensor_to_vec(&dqn.td_target(&b));
        // (24 − 20) · 0.25 + 0.5 · 5 and (16 − 20) · 0.25 (done).
        assert_eq!(y.unwrap(), vec![3.5, -1.0]);
    }

    #[test]
    fn an_n_step_return_is_centred_per_step_and_bootstrapped_with_gamma_to_the_n() {
        let dqn = centring_dqn();
        // Three decisions of outflow 24: R = 24 + 0.5 · 24 + 0.25 · 24 = 42.
        let mut batch = host_batch(&[42.0, 42.0, 24.0], &[false, true, false], &[0, 1, 2]);
        batch.steps = vec![3, 3, 1];
        let b = DeviceBatch::from_host(&batch, Device::Cpu).unwrap();
        let y = tensor_to_vec(&dqn.td_target(&b)).unwrap();
        // Σ_j 0.5^j (24 − 20) · 0.25 = 1.75, plus 0.5³ · 5 unless done; one step: 1 + 0.5 · 5.
        assert_eq!(y, vec![2.375, 1.75, 3.5]);
        batch.steps = vec![3, 3, 65];
        assert!(DeviceBatch::from_host(&batch, Device::Cpu).is_err());
    }

    #[test]
    fn advantage_learning_lowers_each_action_by_its_gap_to_the_best() {
        let config = TrainConfig {
            gamma: 0.5,
            advantage_learning: 0.5,
            ..TrainConfig::default()
        };
        let (dqn, b) = distinct_target_and_batch(&config);
        let y = tensor_to_vec(&dqn.td_target(&b)).unwrap();
        // The plain targets 11, 8 and 0.5 (the test above) less 0.5 · (40 − Q(x, u; θ̄)) for
        // u = 0, 1, 3: gaps 30, 20 and 0 (the best action keeps its target).
        assert_eq!(y, vec![-4.0, -2.0, 0.5]);
    }

    /// The Munchausen target by hand, in f64, for `distinct_target_and_batch` (θ̄ outputs
    /// [10, 20, 30, 40] everywhere; rewards 1, −2, 0.5; actions 0, 1, 3; the last terminal).
    fn munchausen_by_hand(gamma: f64, alpha: f64, tau: f64, clip: f64) -> Vec<f64> {
        let q = [10.0, 20.0, 30.0, 40.0];
        let top = 40.0 / tau; // log-sum-exp about the largest term, so that τ 0.03 does not overflow
        let lse = top + q.iter().map(|v| (v / tau - top).exp()).sum::<f64>().ln();
        let log_pi = q.map(|v| v / tau - lse);
        let soft: f64 = (0..4)
            .map(|b| log_pi[b].exp() * (q[b] - tau * log_pi[b]))
            .sum();
        [(1.0, 0, 1.0), (-2.0, 1, 1.0), (0.5, 3, 0.0)]
            .iter()
            .map(|&(r, u, not_done)| {
                r + alpha * (tau * log_pi[u]).clamp(clip, 0.0) + gamma * not_done * soft
            })
            .collect()
    }

    #[test]
    fn the_munchausen_target_equals_a_hand_computed_one() {
        // τ 10 makes π spread over the actions (log π = −3.44, −2.44, −1.44, −0.44), and a clip
        // of −100 leaves τ log π unclipped; the default clip −1 then cuts all but the best.
        for (clip, tau) in [(-100.0, 10.0), (-1.0, 10.0), (-1.0, 0.03)] {
            let config = TrainConfig {
                gamma: 0.5,
                munchausen: 0.9,
                munchausen_tau: tau,
                munchausen_clip: clip,
                ..TrainConfig::default()
            };
            let (dqn, b) = distinct_target_and_batch(&config);
            let y = tensor_to_vec(&dqn.td_target(&b)).unwrap();
            let want = munchausen_by_hand(0.5, 0.9, tau, clip);
            for (got, want) in y.iter().zip(&want) {
                assert!(
                    (*got as f64 - want).abs() < 1e-4,
                    "clip {clip}, τ {tau}: {y:?} vs {want:?}"
                );
            }
        }
        // As τ → 0 the soft value is max_b Q(x', b; θ̄) = 40 and every action but the best gets
        // the clip: 1 − 0.9 + 0.5 · 40, −2 − 0.9 + 20, and the best action (3) keeps 0.5.
        let want = munchausen_by_hand(0.5, 0.9, 0.03, -1.0);
        for (w, exact) in want.iter().zip([20.1, 17.1, 0.5]) {
            assert!((w - exact).abs() < 1e-6, "{want:?}");
        }
    }

    #[test]
    fn huber_loss_and_importance_weights_are_applied() {
        let config = TrainConfig {
            gamma: 0.0,
            loss: Loss::Huber,
            huber_delta: 1.0,
            ..TrainConfig::default()
        };
        let mut dqn = DoubleDqn::new(constant_net([0.0; 4]), &config).unwrap();
        let mut batch = host_batch(&[3.0, 0.5], &[false, false], &[0, 0]);
        batch.weights = vec![0.5, 2.0];
        let stats = dqn
            .update(&DeviceBatch::from_host(&batch, Device::Cpu).unwrap())
            .unwrap();
        // Huber(3) = 3 − 0.5 = 2.5; Huber(0.5) = 0.125; weighted mean (1.25 + 0.25) / 2.
        assert!((stats.loss - 0.75).abs() < 1e-6, "{}", stats.loss);
    }

    #[test]
    fn the_demonstration_margin_equals_a_hand_computed_one() {
        let config = TrainConfig {
            gamma: 0.0,
            demonstration_loss: 0.5,
            demonstration_margin: 2.0,
            ..TrainConfig::default()
        };
        // Q = [1, 5, 2, 0] everywhere, rewards equal to Q(x, u): the TD errors are 0, so the
        // loss is the margin term alone.
        let mut dqn = DoubleDqn::new(constant_net([1.0, 5.0, 2.0, 0.0]), &config).unwrap();
        let mut batch = host_batch(&[1.0, 5.0, 2.0], &[true; 3], &[0, 1, 2]);
        batch.demonstrations = vec![true, true, false];
        let b = DeviceBatch::from_host(&batch, Device::Cpu).unwrap();
        let q_all = dqn.main.forward(&b.observations);
        let q = q_all
            .gather(1, &b.actions.unsqueeze(1), false)
            .squeeze_dim(1);
        let term = tensor_to_vec(&dqn.demonstration_margin(&q_all, &q, &b)).unwrap();
        // u = 0: max(1, 5 + 2, 2 + 2, 0 + 2) − 1 = 6. u = 1 leads by 3 > 2: max(3, 5, 4, 2) − 5
        // = 0. The third is not a demonstration.
        assert_eq!(term, vec![6.0, 0.0, 0.0]);
        let stats = dqn.update(&b).unwrap();
        assert!(
            (stats.loss - 0.5 * 6.0 / 3.0).abs() < 1e-6,
            "{}",
            stats.loss
        );
        assert!((stats.demonstration_share - 2.0 / 3.0).abs() < 1e-6);
        // Off, the same batch has no loss at all.
        let config = TrainConfig {
            demonstration_loss: 0.0,
            ..config
        };
        let mut dqn = DoubleDqn::new(constant_net([1.0, 5.0, 2.0, 0.0]), &config).unwrap();
        assert_eq!(dqn.update(&b).unwrap().loss, 0.0);
    }

    #[test]
    fn the_target_is_synced_exactly_every_s_updates() {
        let config = TrainConfig {
            target_sync_every: 3,
            learning_rate: 1e-2,
            ..TrainConfig::default()
        };
        let net = QNet::new(NetConfig::paper(36), Device::Cpu).unwrap();
        let mut dqn = DoubleDqn::new(net, &config).unwrap();
        let batch = host_batch(&[1.0, 0.0, 2.0, 1.0], &[false; 4], &[0, 1, 2, 3]);
        let batch = DeviceBatch::from_host(&batch, Device::Cpu).unwrap();
        let mut synced_at = Vec::new();
        for _ in 0..10 {
            let stats = dqn.update(&batch).unwrap();
            let same = dqn.main.to_safetensors() == dqn.target.to_safetensors();
            assert_eq!(same, stats.target_synced, "update {}", stats.updates);
            if stats.target_synced {
                synced_at.push(stats.updates);
                assert_eq!(dqn.target_version(), stats.updates);
            }
        }
        assert_eq!(synced_at, vec![3, 6, 9]);
    }

    #[test]
    fn gradient_clipping_bounds_the_step() {
        let config = TrainConfig {
            grad_clip_norm: 1e-3,
            ..TrainConfig::default()
        };
        let net = QNet::new(NetConfig::paper(36), Device::Cpu).unwrap();
        let mut dqn = DoubleDqn::new(net, &config).unwrap();
        let batch = host_batch(&[100.0, -100.0], &[false; 2], &[0, 1]);
        let batch = DeviceBatch::from_host(&batch, Device::Cpu).unwrap();
        dqn.update(&batch).unwrap();
        let norm = dqn.adam.clip_grad_norm(f64::INFINITY);
        assert!(norm <= 1e-3 * 1.0001, "clipped norm {norm}");
    }
}
