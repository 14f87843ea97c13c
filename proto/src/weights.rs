//! Weights travel as a stream of chunks so that no message exceeds gRPC's default 4 MiB limit,
//! whatever the network's size (17 MB for the paper network at 200 px).

use crate::v1::{WeightsChunk, WeightsInfo};

/// Largest `data` of one [`WeightsChunk`].
pub const WEIGHTS_CHUNK_BYTES: usize = 1024 * 1024;

/// Splits a safetensors blob into chunks; the first carries `info` (with length and CRC filled in).
pub fn chunk_weights(mut info: WeightsInfo, blob: &[u8]) -> Vec<WeightsChunk> {
    info.total_bytes = blob.len() as u64;
    info.crc32 = crc32fast::hash(blob);
    let mut chunks: Vec<WeightsChunk> = blob
        .chunks(WEIGHTS_CHUNK_BYTES)
        .scan(0u64, |offset, data| {
            let chunk = WeightsChunk {
                info: None,
                offset: *offset,
                data: data.to_vec(),
                last: false,
            };
            *offset += data.len() as u64;
            Some(chunk)
        })
        .collect();
    if chunks.is_empty() {
        chunks.push(WeightsChunk::default());
    }
    chunks[0].info = Some(info);
    if let Some(last) = chunks.last_mut() {
        last.last = true;
    }
    chunks
}

/// What can be wrong with a chunk stream.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum WeightsError {
    #[error("weights chunk at offset {offset} arrived before the chunk that starts a blob")]
    NoHeader { offset: u64 },
    #[error("weights chunk at offset {got} but {expected} was expected (chunks lost or reordered)")]
    Gap { expected: u64, got: u64 },
    #[error("weights blob is {got} bytes but its header announced {expected}")]
    Length { expected: u64, got: u64 },
    #[error("weights blob CRC-32 is {got:08x} but its header announced {expected:08x} (corrupted)")]
    Checksum { expected: u32, got: u32 },
    #[error("weights header announces {0} bytes, more than any network pedreg builds")]
    TooLarge(u64),
}

/// Largest blob an assembler accepts: guards memory against a bogus header.
const MAX_BLOB_BYTES: u64 = 1 << 30;

/// Reassembles chunk streams into (info, blob) pairs, checking order, length and CRC.
#[derive(Debug, Default)]
pub struct WeightsAssembler {
    current: Option<(WeightsInfo, Vec<u8>)>,
}

impl WeightsAssembler {
    /// Feeds one chunk; returns a complete blob when `chunk` was its last.
    pub fn push(
        &mut self,
        chunk: WeightsChunk,
    ) -> Result<Option<(WeightsInfo, Vec<u8>)>, WeightsError> {
        if let Some(info) = chunk.info {
            if info.total_bytes > MAX_BLOB_BYTES {
                self.current = None;
                return Err(WeightsError::TooLarge(info.total_bytes));
            }
            let capacity = info.total_bytes as usize;
            self.current = Some((info, Vec::with_capacity(capacity)));
        }
        let Some((info, blob)) = self.current.as_mut() else {
            return Err(WeightsError::NoHeader {
                offset: chunk.offset,
            });
        };
        if chunk.offset != blob.len() as u64 {
            let expected = blob.len() as u64;
            self.current = None;
            return Err(WeightsError::Gap {
                expected,
                got: chunk.offset,
            });
        }
        if blob.len() as u64 + chunk.data.len() as u64 > info.total_bytes {
            let expected = info.total_bytes;
            let got = blob.len() as u64 + chunk.data.len() as u64;
            self.current = None;
            return Err(WeightsError::Length { expected, got });
        }
        blob.extend_from_slice(&chunk.data);
        if !chunk.last {
            return Ok(None);
        }
        let (info, blob) = self.current.take().expect("checked above");
        if blob.len() as u64 != info.total_bytes {
            return Err(WeightsError::Length {
                expected: info.total_bytes,
                got: blob.len() as u64,
            });
        }
        let crc = crc32fast::hash(&blob);
        if crc != info.crc32 {
            return Err(WeightsError::Checksum {
                expected: info.crc32,
                got: crc,
            });
        }
        Ok(Some((info, blob)))
    }
}
