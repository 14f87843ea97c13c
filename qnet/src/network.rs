use tch::{Device, Tensor, nn, nn::Module};

use crate::{ConfigError, NetConfig, QNetError};

/// Moves a u8 image tensor to `device` and scales it to f32 in [0, 1] (divides by 255).
pub fn u8_images_to_input(images: &Tensor, device: Device) -> Tensor {
    images
        .to_device(device)
        .to_kind(tch::Kind::Float)
        .divide_scalar(255.0)
}

/// u8 images `[batch, C, H, W]` given as bytes, as f32 network input in [0, 1] on `device`: the
/// same values as [`u8_images_to_input`] (x / 255 in f32). On the CPU this is one pass from the
/// bytes into the output tensor, where the tensor route copies the bytes into a u8 tensor, then
/// converts, then divides (three passes over the batch and two temporaries: about a third of a
/// 200 px update's conversion time); on a GPU the u8 bytes are uploaded (4× fewer than f32) and
/// converted there.
pub fn u8_bytes_to_input(
    bytes: &[u8],
    shape: [i64; 4],
    device: Device,
) -> Result<Tensor, QNetError> {
    let expected = shape
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(usize::try_from(d).ok()?));
    if expected != Some(bytes.len()) {
        return Err(QNetError::ImageBytes {
            got: bytes.len(),
            batch: usize::try_from(shape[0]).unwrap_or(0),
            expected: expected.unwrap_or(usize::MAX),
        });
    }
    if device != Device::Cpu {
        let images = Tensor::f_from_data_size(bytes, &shape, tch::Kind::Uint8)?;
        return Ok(u8_images_to_input(&images, device));
    }
    let out = Tensor::f_empty(shape, (tch::Kind::Float, Device::Cpu))?;
    if bytes.is_empty() {
        return Ok(out);
    }
    // SAFETY: `out` was just allocated as a contiguous f32 CPU tensor of `bytes.len()` elements
    // (checked above), and nothing else refers to its storage yet.
    let dst = unsafe { std::slice::from_raw_parts_mut(out.data_ptr().cast::<f32>(), bytes.len()) };
    for (d, &b) in dst.iter_mut().zip(bytes) {
        *d = f32::from(b) / 255.0;
    }
    Ok(out)
}

/// The Q-network and the variables it owns.
pub struct QNet {
    config: NetConfig,
    vars: nn::VarStore,
    conv1: nn::Conv2D,
    conv2: nn::Conv2D,
    fc1: nn::Linear,
    fc2: nn::Linear,
}

impl QNet {
    /// A freshly initialised network (PyTorch's default initialisation) on `device`.
    pub fn new(config: NetConfig, device: Device) -> Result<Self, ConfigError> {
        config.map_sizes()?;
        let vars = nn::VarStore::new(device);
        let root = vars.root();
        let conv = |name: &str, input: u32, output: u32, kernel: u32, stride: u32| {
            let cfg = nn::ConvConfig {
                stride: stride as i64,
                ..Default::default()
            };
            nn::conv2d(
                &root / name,
                input as i64,
                output as i64,
                kernel as i64,
                cfg,
            )
        };
        let conv1 = conv(
            "conv1",
            config.input_channels,
            config.conv1_filters,
            config.conv1_kernel,
            config.conv1_stride,
        );
        let conv2 = conv(
            "conv2",
            config.conv1_filters,
            config.conv2_filters,
            config.conv2_kernel,
            config.conv2_stride,
        );
        let fc1 = nn::linear(
            &root / "fc1",
            config.flat_features() as i64,
            config.hidden as i64,
            Default::default(),
        );
        let fc2 = nn::linear(
            &root / "fc2",
            config.hidden as i64,
            config.outputs() as i64,
            Default::default(),
        );
        Ok(Self {
            config,
            vars,
            conv1,
            conv2,
            fc1,
            fc2,
        })
    }

    pub fn config(&self) -> &NetConfig {
        &self.config
    }

    pub fn vars(&self) -> &nn::VarStore {
        &self.vars
    }

    /// The device the variables live on.
    pub fn device(&self) -> Device {
        self.vars.device()
    }

    /// Bytes one input image holds: channels × size × size.
    pub fn image_len(&self) -> usize {
        self.config.image_len()
    }

    /// Copies every variable of `other` (same shape) into this network: the target sync.
    pub fn copy_from(&mut self, other: &QNet) -> Result<(), QNetError> {
        if other.config != self.config {
            return Err(QNetError::ShapeMismatch {
                ours: self.config,
                theirs: other.config,
            });
        }
        self.vars.copy(&other.vars)?;
        Ok(())
    }

    /// Stops tracking gradients (a target network never trains).
    pub fn freeze(&mut self) {
        self.vars.freeze();
    }

    /// u8 CHW images `[batch, C, H, W]` as float tensors on this network's device, scaled to
    /// [0, 1]: the one place where pixels become network inputs.
    pub fn images_to_tensor(&self, images_u8: &[u8], batch: usize) -> Result<Tensor, QNetError> {
        let expected = batch * self.image_len();
        if images_u8.len() != expected {
            return Err(QNetError::ImageBytes {
                got: images_u8.len(),
                batch,
                expected,
            });
        }
        let size = self.config.input_size as i64;
        let shape = [batch as i64, self.config.input_channels as i64, size, size];
        u8_bytes_to_input(images_u8, shape, self.device())
    }

    /// The last layer's outputs `[batch, outputs]`: the Q-values, or a dueling head's advantages
    /// and value.
    fn head(&self, images: &Tensor) -> Tensor {
        images
            .apply(&self.conv1)
            .relu()
            .apply(&self.conv2)
            .relu()
            .flat_view()
            .apply(&self.fc1)
            .relu()
            .apply(&self.fc2)
    }

    /// Q-values `[batch, actions]` for float images `[batch, C, H, W]` (already scaled).
    pub fn forward(&self, images: &Tensor) -> Tensor {
        let head = self.head(images);
        if !self.config.dueling {
            return head;
        }
        // Q = V + A − mean(A), as pedreg_proto::dueling_q.
        let actions = self.config.actions as i64;
        let advantages = head.narrow(1, 0, actions);
        let value = head.narrow(1, actions, 1);
        &value + &advantages - advantages.mean_dim(1, true, tch::Kind::Float)
    }

    /// The intermediate shapes for one input, in order: conv 1, conv 2, flattened, hidden, output.
    pub fn layer_shapes(&self, images: &Tensor) -> [Vec<i64>; 5] {
        let c1 = images.apply(&self.conv1).relu();
        let c2 = c1.apply(&self.conv2).relu();
        let flat = c2.flat_view();
        let hidden = self.fc1.forward(&flat).relu();
        let out = self.fc2.forward(&hidden);
        [c1.size(), c2.size(), flat.size(), hidden.size(), out.size()]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    #[test]
    fn paper_network_has_the_papers_shapes_at_200_px() {
        let net = QNet::new(NetConfig::paper(200), Device::Cpu).unwrap();
        let images = Tensor::rand([2, 3, 200, 200], (Kind::Float, Device::Cpu));
        let [c1, c2, flat, hidden, out] = net.layer_shapes(&images);
        assert_eq!(c1, [2, 16, 49, 49]);
        assert_eq!(c2, [2, 32, 23, 23]);
        assert_eq!(flat, [2, 16_928]);
        assert_eq!(hidden, [2, 256]);
        assert_eq!(out, [2, 4]);
        let params: i64 = net
            .vars()
            .trainable_variables()
            .iter()
            .map(|t| t.numel() as i64)
            .sum();
        assert_eq!(
            params,
            16 * 3 * 64 + 16 + 32 * 16 * 16 + 32 + 16_928 * 256 + 256 + 256 * 4 + 4
        );
    }

    #[test]
    fn byte_conversion_equals_the_tensor_route_for_every_value() {
        let bytes: Vec<u8> = (0..2 * 3 * 16 * 16).map(|i| (i * 7 % 256) as u8).collect();
        let shape = [2, 3, 16, 16];
        let direct = u8_bytes_to_input(&bytes, shape, Device::Cpu).unwrap();
        let via = u8_images_to_input(
            &Tensor::from_data_size(&bytes, &shape, Kind::Uint8),
            Device::Cpu,
        );
        assert_eq!(direct.size(), shape);
        assert_eq!(direct.kind(), Kind::Float);
        let flat = |t: &Tensor| Vec::<f32>::try_from(t.flatten(0, -1)).unwrap();
        let (a, b) = (flat(&direct), flat(&via));
        assert!(
            (0..=255u8).all(|v| bytes.contains(&v)),
            "every byte value is covered"
        );
        assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
        assert!(matches!(
            u8_bytes_to_input(&bytes[1..], shape, Device::Cpu),
            Err(QNetError::ImageBytes { batch: 2, .. })
        ));
    }

    #[test]
    fn a_dueling_network_is_its_value_plus_centred_advantages() {
        tch::manual_seed(5);
        let mut config = NetConfig::paper(36);
        config.dueling = true;
        let net = QNet::new(config, Device::Cpu).unwrap();
        let images = Tensor::rand([3, 3, 36, 36], (Kind::Float, Device::Cpu));
        let q = Vec::<f32>::try_from(net.forward(&images).flatten(0, -1)).unwrap();
        let head = Vec::<f32>::try_from(net.head(&images).flatten(0, -1)).unwrap();
        for (q, head) in q.chunks(4).zip(head.chunks(5)) {
            let mut want = [0.0; 4];
            pedreg_proto::dueling_q(head, &mut want);
            assert!(
                q.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-6),
                "{q:?} vs {want:?}"
            );
        }
        let blob = net.to_safetensors();
        assert_eq!(
            *QNet::from_safetensors(&blob, Device::Cpu).unwrap().config(),
            config
        );
    }

    #[test]
    fn smaller_resolutions_work_and_too_small_ones_are_refused() {
        let net = QNet::new(NetConfig::paper(84), Device::Cpu).unwrap();
        let q = net.forward(&Tensor::zeros([1, 3, 84, 84], (Kind::Float, Device::Cpu)));
        assert_eq!(q.size(), [1, 4]);
        assert!(matches!(
            QNet::new(NetConfig::paper(8), Device::Cpu),
            Err(crate::ConfigError::InputTooSmall { layer: 2, .. })
        ));
    }
}
