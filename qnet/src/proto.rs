//! Conversions between [`NetConfig`] and the wire's `NetworkConfig`.

use pedreg_proto::v1::NetworkConfig;

use crate::{NetConfig, QNetError};

impl From<NetConfig> for NetworkConfig {
    fn from(c: NetConfig) -> Self {
        Self {
            input_channels: c.input_channels,
            input_size: c.input_size,
            conv1_filters: c.conv1_filters,
            conv1_kernel: c.conv1_kernel,
            conv1_stride: c.conv1_stride,
            conv2_filters: c.conv2_filters,
            conv2_kernel: c.conv2_kernel,
            conv2_stride: c.conv2_stride,
            hidden: c.hidden,
            actions: c.actions,
        }
    }
}

/// Refuses a shape that cannot be built (a zero field, an input too small for the kernels).
impl TryFrom<NetworkConfig> for NetConfig {
    type Error = QNetError;

    fn try_from(c: NetworkConfig) -> Result<Self, Self::Error> {
        let config = NetConfig {
            input_channels: c.input_channels,
            input_size: c.input_size,
            conv1_filters: c.conv1_filters,
            conv1_kernel: c.conv1_kernel,
            conv1_stride: c.conv1_stride,
            conv2_filters: c.conv2_filters,
            conv2_kernel: c.conv2_kernel,
            conv2_stride: c.conv2_stride,
            hidden: c.hidden,
            actions: c.actions,
        };
        config.map_sizes()?;
        Ok(config)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn configs_convert_both_ways_and_bad_ones_are_refused() {
        let wire = NetworkConfig::from(NetConfig::paper(84));
        assert_eq!(wire, NetworkConfig::paper(84));
        assert_eq!(NetConfig::try_from(wire).unwrap(), NetConfig::paper(84));
        assert!(NetConfig::try_from(NetworkConfig::default()).is_err());
    }
}
