//! Frame compression: a zero-block filter, then lz4.
//!
//! Rendered frames are mostly zero (empty floor between pedestrians' discs). Scanning for
//! all-zero blocks runs at memory speed, so the encoder first keeps only the non-zero
//! [`BLOCK`]-byte blocks (with a bitmap saying which) and lz4-compresses just that; the decoder
//! zero-fills and copies the blocks back. On simulator frames this is several times faster
//! than lz4 over the whole frame and about as small.
//!
//! Layout: `raw_len: u32 LE`, `packed_len: u32 LE`, then lz4 (block format) of
//! `bitmap (ceil(blocks / 8) bytes) ++ non-zero blocks ++ tail (raw_len % BLOCK bytes)`.

use crate::ReplayError;

/// Bytes per block of the zero filter.
pub(crate) const BLOCK: usize = 32;

fn is_zero(block: &[u8]) -> bool {
    let mut acc = 0u64;
    for w in block.chunks_exact(8) {
        acc |= u64::from_ne_bytes(w.try_into().expect("8 bytes"));
    }
    acc == 0
}

/// Compresses one frame.
pub(crate) fn encode(raw: &[u8]) -> Vec<u8> {
    let blocks = raw.len() / BLOCK;
    let bitmap_len = blocks.div_ceil(8);
    let mut packed = Vec::with_capacity(bitmap_len + raw.len() / 4);
    packed.resize(bitmap_len, 0);
    for (i, block) in raw.chunks_exact(BLOCK).enumerate() {
        if !is_zero(block) {
            packed[i / 8] |= 1 << (i % 8);
            packed.extend_from_slice(block);
        }
    }
    packed.extend_from_slice(&raw[blocks * BLOCK..]);
    let body = lz4_flex::block::compress(&packed);
    let mut out = Vec::with_capacity(8 + body.len());
    out.extend_from_slice(&(raw.len() as u32).to_le_bytes());
    out.extend_from_slice(&(packed.len() as u32).to_le_bytes());
    out.extend_from_slice(&body);
    out
}

/// Decompresses into `out`, which must have the frame's length.
pub(crate) fn decode(data: &[u8], out: &mut [u8]) -> Result<(), ReplayError> {
    let corrupt = |why: String| ReplayError::Corrupt(format!("stored frame: {why}"));
    if data.len() < 8 {
        return Err(corrupt("shorter than its header".into()));
    }
    let raw_len = u32::from_le_bytes(data[0..4].try_into().expect("4 bytes")) as usize;
    let packed_len = u32::from_le_bytes(data[4..8].try_into().expect("4 bytes")) as usize;
    if raw_len != out.len() {
        return Err(corrupt(format!(
            "holds {raw_len} bytes, {} expected",
            out.len()
        )));
    }
    let blocks = raw_len / BLOCK;
    let bitmap_len = blocks.div_ceil(8);
    let tail = raw_len - blocks * BLOCK;
    if packed_len < bitmap_len + tail || packed_len > bitmap_len + raw_len {
        return Err(corrupt(format!("packed length {packed_len} is impossible")));
    }
    let packed = lz4_flex::block::decompress(&data[8..], packed_len)
        .map_err(|e| corrupt(format!("lz4: {e}")))?;
    if packed.len() != packed_len {
        return Err(corrupt("lz4 output has the wrong length".into()));
    }
    let (bitmap, mut rest) = packed.split_at(bitmap_len);
    let set: usize = bitmap.iter().map(|b| b.count_ones() as usize).sum();
    if rest.len() != set * BLOCK + tail {
        return Err(corrupt("block count does not match its bitmap".into()));
    }
    for (i, block) in out.chunks_exact_mut(BLOCK).enumerate() {
        if bitmap[i / 8] & (1 << (i % 8)) != 0 {
            block.copy_from_slice(&rest[..BLOCK]);
            rest = &rest[BLOCK..];
        } else {
            block.fill(0);
        }
    }
    out[blocks * BLOCK..].copy_from_slice(rest);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn round_trips_any_bytes(
            raw in prop::collection::vec(prop_oneof![4 => Just(0u8), 1 => any::<u8>()], 0..2000)
        ) {
            let enc = encode(&raw);
            let mut out = vec![0xAA; raw.len()];
            decode(&enc, &mut out).unwrap();
            prop_assert_eq!(out, raw);
        }
    }

    #[test]
    fn sparse_frames_shrink_and_bad_input_is_refused() {
        let mut raw = vec![0u8; 3 * 200 * 200];
        for i in (0..raw.len()).step_by(997) {
            raw[i] = 255;
        }
        let enc = encode(&raw);
        assert!(enc.len() < raw.len() / 10, "{}", enc.len());
        let mut wrong = vec![0u8; raw.len() - 1];
        assert!(decode(&enc, &mut wrong).is_err());
        let mut out = vec![0u8; raw.len()];
        assert!(decode(&enc[..enc.len() / 2], &mut out).is_err());
        assert!(decode(&[1, 2, 3], &mut out).is_err());
    }
}
