//! Stochastic weight averaging (Izmailov et al. 2018, "Averaging weights leads to wider optima
//! and better generalization"): a running uniform mean of the main weights θ, sampled every
//! `train.average_every` updates from update `train.average_from` on. On the learning plateau
//! the iterates wander between policies (`docs/training/cpu-lrdecay45k-30min/held-out-curve.csv`:
//! 84–96% of the oracle between weights 15 000 updates apart, with no trend); the mean of four of
//! them scored above their own mean in every seed (`docs/training/swa-offline/`). The average is
//! what the evaluations play and what a run ships; the actors keep exploring with θ.

use pedreg_qnet::QNet;

use crate::LearnerError;

/// The running mean of θ's samples: a frozen network of θ's shape.
pub struct WeightAverage {
    net: QNet,
    samples: u64,
    from: u64,
    every: u64,
}

impl WeightAverage {
    /// An empty average of networks shaped like `main`, sampled at updates `from`,
    /// `from + every`, … (`from` ≥ 1, `every` ≥ 1: the config validates them).
    pub fn new(main: &QNet, from: u64, every: u64) -> Result<Self, LearnerError> {
        let mut net =
            QNet::new(*main.config(), main.device()).map_err(pedreg_qnet::QNetError::from)?;
        net.freeze();
        Ok(Self {
            net,
            samples: 0,
            from,
            every: every.max(1),
        })
    }

    /// Whether θ after `updates` updates is one of the samples.
    pub fn due(&self, updates: u64) -> bool {
        updates >= self.from && (updates - self.from).is_multiple_of(self.every)
    }

    /// Adds θ as one more sample: mean ← mean + (θ − mean) / n.
    pub fn add(&mut self, main: &QNet) -> Result<(), LearnerError> {
        self.samples += 1;
        if self.samples == 1 {
            tracing::info!(
                from = self.from,
                every = self.every,
                "weight averaging started"
            );
            self.net.copy_from(main)?;
            return Ok(());
        }
        let share = 1.0 / self.samples as f64;
        tch::no_grad(|| {
            for ((_, mean), (_, theta)) in self.net.named_tensors().iter().zip(main.named_tensors())
            {
                let mut mean = mean.shallow_clone();
                let step = (theta - &mean) * share;
                let _ = mean.f_add_(&step)?;
            }
            Ok::<_, tch::TchError>(())
        })?;
        Ok(())
    }

    /// How many samples the mean holds.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// The mean, once it holds a sample.
    pub fn net(&self) -> Option<&QNet> {
        (self.samples > 0).then_some(&self.net)
    }

    /// Restores a mean of `samples` samples from a checkpoint's bytes.
    pub fn restore(&mut self, bytes: &[u8], samples: u64) -> Result<(), LearnerError> {
        self.net.load_safetensors(bytes)?;
        self.samples = samples;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pedreg_qnet::NetConfig;
    use std::collections::HashMap;
    use tch::{Device, Tensor};

    /// A network with every weight set to `value`.
    fn filled(value: f32) -> QNet {
        let mut net = QNet::new(NetConfig::paper(36), Device::Cpu).unwrap();
        let tensors: HashMap<String, Tensor> = net
            .named_tensors()
            .into_iter()
            .map(|(n, t)| (n, t.full_like(f64::from(value))))
            .collect();
        net.load_named(&tensors).unwrap();
        net
    }

    fn values(net: &QNet) -> Vec<f32> {
        net.named_tensors()
            .iter()
            .flat_map(|(_, t)| pedreg_qnet::tensor_to_vec(&t.flatten(0, -1)).unwrap())
            .collect()
    }

    #[test]
    fn the_average_is_the_uniform_mean_of_its_samples() {
        let mut average = WeightAverage::new(&filled(0.0), 10, 5).unwrap();
        assert!(average.net().is_none(), "no sample, no average");
        for (updates, due) in [(9, false), (10, true), (12, false), (15, true), (40, true)] {
            assert_eq!(average.due(updates), due, "update {updates}");
        }
        for value in [1.0, 2.0, 6.0] {
            average.add(&filled(value)).unwrap();
        }
        assert_eq!(average.samples(), 3);
        let mean = values(average.net().unwrap());
        assert!(
            mean.iter().all(|&v| (v - 3.0).abs() < 1e-6),
            "{:?}",
            &mean[..4]
        );
        // A restored average goes on as the original does.
        let mut restored = WeightAverage::new(&filled(0.0), 10, 5).unwrap();
        restored
            .restore(&average.net().unwrap().to_safetensors(), 3)
            .unwrap();
        average.add(&filled(7.0)).unwrap();
        restored.add(&filled(7.0)).unwrap();
        assert_eq!(
            values(restored.net().unwrap()),
            values(average.net().unwrap())
        );
        assert!(
            values(average.net().unwrap())
                .iter()
                .all(|&v| (v - 4.0).abs() < 1e-6)
        );
    }
}
