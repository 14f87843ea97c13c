//! The one error type of the simulator.

/// Everything the simulator can refuse. Each message names the value and the valid range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// An inflow ratio that cannot be parsed or is 0:0.
    #[error(
        "invalid inflow ratio {value:?}: expected A:B with A, B in 0..=1000 and A + B > 0 (e.g. 2:1)"
    )]
    InvalidRatio {
        /// The text or value given.
        value: String,
    },
    /// A robot position outside the workspace grid.
    #[error(
        "robot position ({x}, {y}) is not a robot grid position: x must be in [0, 4] and y in [0, 8] m, in steps of 0.2 m"
    )]
    RobotOutside {
        /// x in metres.
        x: f32,
        /// y in metres.
        y: f32,
    },
    /// An episode duration out of range.
    #[error("invalid episode duration {value} s: must be in 1..=100000 s")]
    InvalidDuration {
        /// The duration given, in seconds.
        value: i64,
    },
    /// A ratio switch that falls outside the episode.
    #[error(
        "ratio switch at {at} s is outside the episode of {seconds} s: must be in 1..{seconds}"
    )]
    InvalidSwitch {
        /// The switch second.
        at: u32,
        /// The episode length.
        seconds: u32,
    },
    /// An observation resolution out of range.
    #[error("invalid resolution {value}: must be in 8..=1024 pixels")]
    InvalidResolution {
        /// The resolution given.
        value: u32,
    },
    /// A physical parameter out of its range.
    #[error("invalid parameter {name} = {value}: must be in [{min}, {max}]")]
    InvalidParam {
        /// The field name in `SimParams`.
        name: &'static str,
        /// The value given.
        value: f64,
        /// The smallest valid value.
        min: f64,
        /// The largest valid value.
        max: f64,
    },
    /// A calibration name that is not one of `Calibration::ALL`.
    #[error("unknown calibration {value:?}: expected one of {known}")]
    UnknownCalibration {
        /// The name given.
        value: String,
        /// The known names, comma-separated.
        known: String,
    },
    /// A caller's buffer of the wrong length.
    #[error("buffer of {len} bytes given, {expected} expected (3 x {resolution} x {resolution})")]
    BufferSize {
        /// The length given.
        len: usize,
        /// The length needed.
        expected: usize,
        /// The resolution.
        resolution: u32,
    },
    /// A pair kernel this CPU cannot run.
    #[error("the {kernel} kernel needs CPU instructions this machine lacks: use Kernel::fastest()")]
    KernelUnavailable {
        /// The kernel's name.
        kernel: &'static str,
    },
}
