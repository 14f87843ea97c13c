//! The robot's side of the weights: `pedreg_proto`'s [`Weights`] codec, with the two things only a
//! planner needs on top: a refusal of non-finite values, and PyTorch's initialisation for an
//! untrained network (the demo and the tests).

use crate::DeployError;
use pedreg_proto::v1::NetworkConfig;
use pedreg_proto::{NetConfig, Weights};
use rand::{Rng, SeedableRng};

/// Reads a weights blob for planning. `announced` is the config that came with it (the proto
/// `WeightsInfo.network`); the blob's metadata is used when present, and they must agree.
/// Weights holding a NaN or an infinity are refused: they would plan nonsense.
pub fn read_weights(
    blob: &[u8],
    announced: Option<&NetworkConfig>,
) -> Result<Weights, DeployError> {
    let weights = decode_weights(blob, announced)?;
    if let Some((tensor, index, value)) = weights.first_non_finite() {
        return Err(DeployError::NonFinite {
            tensor,
            index,
            value,
        });
    }
    Ok(weights)
}

/// [`Weights::from_safetensors`] with the config announced on the wire, checked first.
pub(crate) fn decode_weights(
    blob: &[u8],
    announced: Option<&NetworkConfig>,
) -> Result<Weights, DeployError> {
    let announced = announced.map(|c| NetConfig::try_from(*c)).transpose()?;
    Ok(Weights::from_safetensors(blob, announced.as_ref())?)
}

/// Freshly initialised weights, as PyTorch initialises `Conv2d` and `Linear`
/// (U(−1/√fan_in, 1/√fan_in) for weights and biases), reproducible from `seed`.
pub fn random_weights(config: NetConfig, seed: u64) -> Result<Weights, DeployError> {
    config.validate()?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let dims = config.tensor_dims();
    let mut tensors: [Vec<f32>; 8] = Default::default();
    for layer in 0..4 {
        let weight = &dims[2 * layer];
        let fan_in: usize = weight[1..].iter().product();
        let bound = 1.0 / (fan_in as f32).sqrt();
        for t in [2 * layer, 2 * layer + 1] {
            let n: usize = dims[t].iter().product();
            tensors[t] = (0..n).map(|_| rng.random_range(-bound..bound)).collect();
        }
    }
    Ok(Weights::new(config, tensors)?)
}

/// Refuses an image whose length does not fit the network's input.
pub(crate) fn check_image(config: &NetConfig, image: &[u8]) -> Result<(), DeployError> {
    if image.len() != config.image_len() {
        return Err(DeployError::ImageSize {
            got: image.len(),
            expected: config.image_len(),
            channels: config.input_channels,
            size: config.input_size,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn planner_weights_round_trip_and_refuse_what_cannot_plan() {
        let config = NetConfig::paper(36);
        let weights = random_weights(config, 7).unwrap();
        let blob = weights.to_safetensors();
        assert_eq!(read_weights(&blob, None).unwrap(), weights);
        let wire = NetworkConfig::from(config);
        assert_eq!(read_weights(&blob, Some(&wire)).unwrap(), weights);
        let other = NetworkConfig::from(NetConfig::paper(40));
        let err = read_weights(&blob, Some(&other)).unwrap_err().to_string();
        assert!(err.contains("was announced"), "{err}");
        let mut tensors = weights.tensors().clone();
        tensors[2][5] = f32::INFINITY;
        let bad = Weights::new(config, tensors).unwrap().to_safetensors();
        let err = read_weights(&bad, None).unwrap_err().to_string();
        assert!(
            err.contains("conv2.weight") && err.contains("index 5"),
            "{err}"
        );
        let err = check_image(&NetConfig::paper(200), &[0; 10])
            .unwrap_err()
            .to_string();
        assert!(err.contains("3x200x200") && err.contains("120000"), "{err}");
        assert!(random_weights(NetConfig::paper(8), 1).is_err());
    }
}
