//! The network's shape as it travels on the wire (`pedreg.v1.NetworkConfig`), checked before a
//! network is built from it.

use crate::DeployError;
use pedreg_proto::v1::NetworkConfig;

/// Names and values of every field, in proto order.
pub(crate) fn fields(config: &NetworkConfig) -> [(&'static str, u32); 10] {
    [
        ("input_channels", config.input_channels),
        ("input_size", config.input_size),
        ("conv1_filters", config.conv1_filters),
        ("conv1_kernel", config.conv1_kernel),
        ("conv1_stride", config.conv1_stride),
        ("conv2_filters", config.conv2_filters),
        ("conv2_kernel", config.conv2_kernel),
        ("conv2_stride", config.conv2_stride),
        ("hidden", config.hidden),
        ("actions", config.actions),
    ]
}

/// Sets one field by name; false if there is no such field.
pub(crate) fn set_field(config: &mut NetworkConfig, name: &str, value: u32) -> bool {
    let slot = match name {
        "input_channels" => &mut config.input_channels,
        "input_size" => &mut config.input_size,
        "conv1_filters" => &mut config.conv1_filters,
        "conv1_kernel" => &mut config.conv1_kernel,
        "conv1_stride" => &mut config.conv1_stride,
        "conv2_filters" => &mut config.conv2_filters,
        "conv2_kernel" => &mut config.conv2_kernel,
        "conv2_stride" => &mut config.conv2_stride,
        "hidden" => &mut config.hidden,
        "actions" => &mut config.actions,
        _ => return false,
    };
    *slot = value;
    true
}

/// The shape of a network that can be built, with its derived sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shape {
    pub config: NetworkConfig,
    /// Side of the conv 1 feature maps (49 at 200 px).
    pub map1: usize,
    /// Side of the conv 2 feature maps (23 at 200 px).
    pub map2: usize,
}

/// Largest input side accepted (the paper uses 200 px); guards memory against a bogus config.
pub const MAX_INPUT_SIZE: u32 = 1024;

impl Shape {
    /// Checks a config: no zero field, at most [`MAX_INPUT_SIZE`] px, the input large enough for
    /// both convolutions.
    pub fn new(config: NetworkConfig) -> Result<Self, DeployError> {
        if let Some((field, _)) = fields(&config).iter().find(|(_, v)| *v == 0) {
            return Err(DeployError::Config(format!(
                "field `{field}` is 0; it must be at least 1"
            )));
        }
        if config.input_size > MAX_INPUT_SIZE {
            return Err(DeployError::Config(format!(
                "input_size {} px is larger than the {MAX_INPUT_SIZE} px pedreg accepts",
                config.input_size
            )));
        }
        let out = |input: u32, kernel: u32, stride: u32, layer: u8| {
            if input < kernel {
                Err(DeployError::Config(format!(
                    "input of {} px is too small for conv {layer} (kernel {kernel}, stride {stride}); \
                     use at least 36 px for the paper network",
                    config.input_size
                )))
            } else {
                Ok(((input - kernel) / stride + 1) as usize)
            }
        };
        let map1 = out(
            config.input_size,
            config.conv1_kernel,
            config.conv1_stride,
            1,
        )?;
        let map2 = out(map1 as u32, config.conv2_kernel, config.conv2_stride, 2)?;
        Ok(Self { config, map1, map2 })
    }

    /// Bytes of one input image: channels × size × size.
    pub fn image_len(&self) -> usize {
        let c = &self.config;
        c.input_channels as usize * c.input_size as usize * c.input_size as usize
    }

    /// Length of the flattened conv 2 output (16 928 at 200 px).
    pub fn flat_features(&self) -> usize {
        self.config.conv2_filters as usize * self.map2 * self.map2
    }

    /// Checks an image's length against the input.
    pub fn check_image(&self, image: &[u8]) -> Result<(), DeployError> {
        if image.len() != self.image_len() {
            return Err(DeployError::ImageSize {
                got: image.len(),
                expected: self.image_len(),
                channels: self.config.input_channels,
                size: self.config.input_size,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_shapes_and_refusals() {
        let shape = Shape::new(NetworkConfig::paper(200)).unwrap();
        assert_eq!(
            (shape.map1, shape.map2, shape.flat_features()),
            (49, 23, 16_928)
        );
        assert_eq!(Shape::new(NetworkConfig::paper(84)).unwrap().map2, 9);
        let err = Shape::new(NetworkConfig::paper(8)).unwrap_err().to_string();
        assert!(err.contains("too small for conv 2"), "{err}");
        let mut zero = NetworkConfig::paper(84);
        zero.hidden = 0;
        assert!(
            Shape::new(zero)
                .unwrap_err()
                .to_string()
                .contains("`hidden` is 0")
        );
        let err = shape.check_image(&[0; 10]).unwrap_err().to_string();
        assert!(err.contains("3x200x200") && err.contains("120000"), "{err}");
    }
}
