//! Batched inference on u8 images and action selection (greedy, ε-greedy).

use rand::Rng;
use tch::Tensor;

use crate::{QNet, QNetError};

/// Index of the largest value; the first one on ties, and NaN never wins.
pub fn argmax(q: &[f32]) -> u32 {
    let mut best = 0;
    for (i, &v) in q.iter().enumerate() {
        if v > q[best] || q[best].is_nan() {
            best = i;
        }
    }
    best as u32
}

/// ε-greedy on one row of Q-values: a uniform random action with probability `epsilon`,
/// otherwise the argmax.
pub fn epsilon_greedy_row(q: &[f32], epsilon: f64, rng: &mut impl Rng) -> u32 {
    if rng.random::<f64>() < epsilon {
        rng.random_range(0..q.len() as u32)
    } else {
        argmax(q)
    }
}

impl QNet {
    /// Q-values, row-major `[batch × actions]`, of `batch` u8 CHW images laid end to end.
    ///
    /// # Panics
    /// If `images_u8` does not hold `batch` images of this network's shape; use
    /// [`QNet::try_q_values`] to get an error instead.
    pub fn q_values(&self, images_u8: &[u8], batch: usize) -> Vec<f32> {
        self.try_q_values(images_u8, batch)
            .unwrap_or_else(|e| panic!("QNet::q_values: {e}"))
    }

    /// [`QNet::q_values`] with an error for a wrong image length.
    pub fn try_q_values(&self, images_u8: &[u8], batch: usize) -> Result<Vec<f32>, QNetError> {
        if batch == 0 {
            return Ok(Vec::new());
        }
        let input = self.images_to_tensor(images_u8, batch)?;
        let q = tch::no_grad(|| self.forward(&input));
        tensor_to_vec(&q)
    }

    /// The greedy action of each image.
    pub fn greedy(&self, images_u8: &[u8], batch: usize) -> Vec<u32> {
        let actions = self.config().actions as usize;
        self.q_values(images_u8, batch)
            .chunks(actions)
            .map(argmax)
            .collect()
    }

    /// ε-greedy actions: each image independently takes a random action with probability
    /// `epsilon` (in [0, 1]), otherwise the greedy one.
    pub fn epsilon_greedy(
        &self,
        images_u8: &[u8],
        batch: usize,
        epsilon: f64,
        rng: &mut impl Rng,
    ) -> Vec<u32> {
        let actions = self.config().actions as usize;
        self.q_values(images_u8, batch)
            .chunks(actions)
            .map(|row| epsilon_greedy_row(row, epsilon, rng))
            .collect()
    }
}

/// A float tensor's values on the CPU, row-major.
pub fn tensor_to_vec(t: &Tensor) -> Result<Vec<f32>, QNetError> {
    let flat = t
        .to_device(tch::Device::Cpu)
        .to_kind(tch::Kind::Float)
        .flatten(0, -1);
    Ok(Vec::<f32>::try_from(&flat)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::NetConfig;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use tch::{Device, Kind};

    #[test]
    fn argmax_takes_the_first_maximum_and_skips_nan() {
        assert_eq!(argmax(&[1.0, 3.0, 3.0, 2.0]), 1);
        assert_eq!(argmax(&[f32::NAN, 0.5, 0.2, 0.1]), 1);
        assert_eq!(argmax(&[-1.0, -2.0, -3.0, -0.5]), 3);
    }

    #[test]
    fn q_values_scale_pixels_once_and_match_forward() {
        let net = QNet::new(NetConfig::paper(36), Device::Cpu).unwrap();
        let n = net.image_len();
        let images: Vec<u8> = (0..3 * n).map(|i| (i * 31 % 256) as u8).collect();
        let q = net.q_values(&images, 3);
        assert_eq!(q.len(), 12);
        let float = Tensor::from_slice(&images)
            .to_kind(Kind::Float)
            .reshape([3, 3, 36, 36])
            / 255.0;
        let expected = tensor_to_vec(&tch::no_grad(|| net.forward(&float))).unwrap();
        assert_eq!(q, expected);
        // Batched rows equal single-image rows.
        let single = net.q_values(&images[n..2 * n], 1);
        for (a, b) in single.iter().zip(&q[4..8]) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        let greedy = net.greedy(&images, 3);
        assert_eq!(greedy, q.chunks(4).map(argmax).collect::<Vec<_>>());
        assert!(matches!(
            net.try_q_values(&images[1..], 3),
            Err(QNetError::ImageBytes { .. })
        ));
    }

    #[test]
    fn epsilon_greedy_explores_at_its_rate() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let q = [0.0, 0.0, 5.0, 0.0];
        assert!((0..200).all(|_| epsilon_greedy_row(&q, 0.0, &mut rng) == 2));
        let n = 20_000;
        let explored = (0..n)
            .filter(|_| epsilon_greedy_row(&q, 1.0, &mut rng) != 2)
            .count();
        // Uniform over 4 actions: 3/4 of random picks are not the greedy one.
        let share = explored as f64 / n as f64;
        assert!((share - 0.75).abs() < 0.02, "{share}");
        let net = QNet::new(NetConfig::paper(36), Device::Cpu).unwrap();
        let images = vec![9u8; 5 * net.image_len()];
        let actions = net.epsilon_greedy(&images, 5, 0.5, &mut rng);
        assert_eq!(actions.len(), 5);
        assert!(actions.iter().all(|&a| a < 4));
    }
}
