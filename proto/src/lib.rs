//! pedreg's one wire contract: the messages and services of `proto/pedreg.proto`, compiled by
//! tonic/prost, plus the few conversions every side needs (weights chunking, frame checks), and
//! the network's shape and weights codec ([`NetConfig`], [`Weights`]) without a DL backend.
//!
//! ```
//! use pedreg_proto::{chunk_weights, WeightsAssembler, v1::{WeightsInfo, WeightsKind}};
//! let blob = vec![7u8; 3 * 1024 * 1024 + 5];
//! let info = WeightsInfo { kind: WeightsKind::WeightsMain as i32, version: 3, ..Default::default() };
//! let mut assembler = WeightsAssembler::default();
//! let mut done = None;
//! for chunk in chunk_weights(info, &blob) {
//!     done = assembler.push(chunk).unwrap();
//! }
//! let (info, bytes) = done.unwrap();
//! assert_eq!((info.version, bytes), (3, blob));
//! ```

pub mod auth;
pub mod client;
mod net;
pub mod shutdown;
mod weights;

pub use net::{
    ConfigError, MAX_INPUT_SIZE, NETWORK_METADATA_KEY, NamedTensor, NetConfig, NetError,
    TENSOR_NAMES, TensorRef, Weights, dueling_q, tensors_from_safetensors, tensors_to_safetensors,
};
pub use weights::{WEIGHTS_CHUNK_BYTES, WeightsAssembler, WeightsError, chunk_weights};

/// Reads the certificate and private key (PEM) a TLS server presents (`--tls-cert`/`--tls-key`
/// of `learner serve` and `replay serve`), with a message that names the file that failed.
pub fn read_tls_identity(
    cert: &std::path::Path,
    key: &std::path::Path,
) -> std::io::Result<tonic::transport::Identity> {
    let read = |path: &std::path::Path, what: &str| {
        std::fs::read(path).map_err(|e| {
            std::io::Error::new(
                e.kind(),
                format!("cannot read the TLS {what} {}: {e}", path.display()),
            )
        })
    };
    Ok(tonic::transport::Identity::from_pem(
        read(cert, "certificate")?,
        read(key, "key")?,
    ))
}

/// The generated code of package `pedreg.v1`.
pub mod v1 {
    tonic::include_proto!("pedreg.v1");
}

/// Largest gRPC message any pedreg server or client accepts. Weights travel in chunks of
/// [`WEIGHTS_CHUNK_BYTES`], so this only has to hold a sample batch at 200 px (about 2.5 MB) with
/// room to spare; it is still above tonic's 4 MiB default, which would refuse larger batches.
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;

impl v1::Frame {
    /// Bytes a frame of this shape must hold.
    pub fn expected_len(&self) -> usize {
        self.channels as usize * self.height as usize * self.width as usize
    }

    /// Checks the frame against the shape a receiver expects; the error names what was wrong.
    pub fn check_shape(&self, channels: u32, size: u32) -> Result<(), String> {
        check_frame_shape(
            [self.channels, self.height, self.width],
            self.data.len(),
            channels,
            size,
        )
    }
}

impl v1::EpisodeReport {
    /// When and to what its ratio switched (`actor --switch-share`): the second and the ratio
    /// (a, b), or `None` for an episode on one ratio throughout (`switch_at` 0 on the wire).
    pub fn switch(&self) -> Option<(u32, (u32, u32))> {
        (self.switch_at != 0).then_some((self.switch_at, (self.switch_a, self.switch_b)))
    }
}

/// Checks a frame of `shape` (C, H, W) holding `data_len` bytes against the square frames of
/// `channels` x `size` x `size` a receiver expects; the error names what was wrong. The one
/// check for [`v1::Frame`] and for borrowed frames (the replay's shared-memory ingest).
pub fn check_frame_shape(
    [c, h, w]: [u32; 3],
    data_len: usize,
    channels: u32,
    size: u32,
) -> Result<(), String> {
    if c != channels || h != size || w != size {
        return Err(format!(
            "frame is {c}x{h}x{w} (CxHxW) but {channels}x{size}x{size} was expected"
        ));
    }
    let expected = c as usize * h as usize * w as usize;
    if data_len != expected {
        return Err(format!(
            "frame data holds {data_len} bytes but {c}x{h}x{w} needs {expected}"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests;
