//! Frame compression, lossless for any bytes, fast for rendered frames.
//!
//! The simulator renders binary images (every byte 0 or 255, mostly 0). Two encodings, both
//! finished by lz4 (block format):
//!
//! - **binary** (tag 1): when every byte is 0 or one value `v`, the frame is packed to one bit
//!   per byte (SSE2 compare + movemask, 64 bytes at a time; a multiply-gather per 64-bit word
//!   elsewhere), and the 15 KB bit plane of a
//!   200 px frame is lz4-compressed. Decoding expands bits through a lookup table. Both run at
//!   a few times memcpy time.
//! - **blocks** (tag 0), for anything else: all-zero [`BLOCK`]-byte blocks are dropped (with a
//!   bitmap saying which), the rest is lz4-compressed.
//!
//! Layout: `tag: u8`, `value: u8` (binary) or 0, `raw_len: u32 LE`, `packed_len: u32 LE`, lz4.

use crate::ReplayError;

/// Bytes per block of the zero filter.
pub const BLOCK: usize = 32;

fn is_zero(block: &[u8]) -> bool {
    let mut acc = 0u64;
    for w in block.chunks_exact(8) {
        acc |= u64::from_ne_bytes(w.try_into().expect("8 bytes"));
    }
    acc == 0
}

const HEADER: usize = 10;
const TAG_BLOCKS: u8 = 0;
const TAG_BINARY: u8 = 1;

/// Byte j of `EXPAND[m]` is 0xFF when bit j of `m` is set.
const EXPAND: [u64; 256] = {
    let mut t = [0u64; 256];
    let mut m = 0;
    while m < 256 {
        let mut j = 0;
        while j < 8 {
            if m & (1 << j) != 0 {
                t[m] |= 0xFF << (8 * j);
            }
            j += 1;
        }
        m += 1;
    }
    t
};

const LOW7: u64 = 0x7f7f_7f7f_7f7f_7f7f;
const ONES: u64 = 0x0101_0101_0101_0101;

/// One bit per byte of `w` (bit j set when byte j is non-zero), and the mask of non-zero bytes.
fn gather(w: u64) -> (u8, u64) {
    let high = (((w & LOW7).wrapping_add(LOW7)) | w) & !LOW7;
    let flags = high >> 7;
    (
        (flags.wrapping_mul(0x0102_0408_1020_4080) >> 56) as u8,
        flags.wrapping_mul(0xFF),
    )
}

/// The bit plane of `raw`, if every byte is 0 or `v`.
fn pack_binary(raw: &[u8], v: u8) -> Option<Vec<u8>> {
    // Written in place, 8 bytes (64 source bytes) at a time: no per-chunk capacity checks.
    let mut bits = vec![0u8; raw.len().div_ceil(8)];
    let mut bad = false;
    let chunks = raw.chunks_exact(64);
    let tail = chunks.remainder();
    for (c, out) in chunks.zip(bits.chunks_exact_mut(8)) {
        let (mask, wrong) = pack64(c.try_into().expect("64 bytes"), v);
        bad |= wrong;
        out.copy_from_slice(&mask.to_le_bytes());
    }
    let vv = u64::from(v).wrapping_mul(ONES);
    let base = (raw.len() / 64) * 8;
    for (k, w) in tail.chunks(8).enumerate() {
        let mut last = [0u8; 8];
        last[..w.len()].copy_from_slice(w);
        let w = u64::from_le_bytes(last);
        let (b, mask) = gather(w);
        bad |= w ^ (vv & mask) != 0;
        bits[base + k] = b;
    }
    (!bad).then_some(bits)
}

/// Bit j set when byte j is non-zero; whether any byte is neither 0 nor `v`.
#[cfg(target_arch = "x86_64")]
fn pack64(chunk: &[u8; 64], v: u8) -> (u64, bool) {
    use std::arch::x86_64::{
        __m128i, _mm_cmpeq_epi8, _mm_loadu_si128, _mm_movemask_epi8, _mm_set1_epi8,
        _mm_setzero_si128,
    };
    let mut zero = 0u64;
    let mut is_v = 0u64;
    // SAFETY: SSE2 is part of the x86_64 baseline, and each unaligned load reads 16 bytes inside
    // `chunk` (offsets 0, 16, 32, 48 of 64).
    unsafe {
        let vs = _mm_set1_epi8(v as i8);
        let zs = _mm_setzero_si128();
        for k in 0..4 {
            let x = _mm_loadu_si128(chunk.as_ptr().add(16 * k).cast::<__m128i>());
            zero |= u64::from(_mm_movemask_epi8(_mm_cmpeq_epi8(x, zs)) as u16) << (16 * k);
            is_v |= u64::from(_mm_movemask_epi8(_mm_cmpeq_epi8(x, vs)) as u16) << (16 * k);
        }
    }
    (!zero, (zero | is_v) != u64::MAX)
}

/// Portable version of the SSE2 one.
#[cfg(not(target_arch = "x86_64"))]
fn pack64(chunk: &[u8; 64], v: u8) -> (u64, bool) {
    let vv = u64::from(v).wrapping_mul(ONES);
    let mut out = 0u64;
    let mut bad = false;
    for (k, w) in chunk.chunks_exact(8).enumerate() {
        let w = u64::from_le_bytes(w.try_into().expect("8 bytes"));
        let (b, mask) = gather(w);
        bad |= w ^ (vv & mask) != 0;
        out |= u64::from(b) << (8 * k);
    }
    (out, bad)
}

fn pack_blocks(raw: &[u8]) -> Vec<u8> {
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
    packed
}

/// Compresses one frame (any bytes).
pub fn encode(raw: &[u8]) -> Vec<u8> {
    let v = raw.iter().copied().find(|&b| b != 0).unwrap_or(0);
    let (tag, value, packed) = match pack_binary(raw, v) {
        Some(bits) => (TAG_BINARY, v, bits),
        None => (TAG_BLOCKS, 0, pack_blocks(raw)),
    };
    let body = lz4_flex::block::compress(&packed);
    let mut out = Vec::with_capacity(HEADER + body.len());
    out.push(tag);
    out.push(value);
    out.extend_from_slice(&(raw.len() as u32).to_le_bytes());
    out.extend_from_slice(&(packed.len() as u32).to_le_bytes());
    out.extend_from_slice(&body);
    out
}

/// Decompresses into `out`, which must have the frame's length.
pub fn decode(data: &[u8], out: &mut [u8]) -> Result<(), ReplayError> {
    let corrupt = |why: String| ReplayError::Corrupt(format!("stored frame: {why}"));
    if data.len() < HEADER {
        return Err(corrupt("shorter than its header".into()));
    }
    let (tag, value) = (data[0], data[1]);
    let raw_len = u32::from_le_bytes(data[2..6].try_into().expect("4 bytes")) as usize;
    let packed_len = u32::from_le_bytes(data[6..10].try_into().expect("4 bytes")) as usize;
    if raw_len != out.len() {
        return Err(corrupt(format!(
            "holds {raw_len} bytes, {} expected",
            out.len()
        )));
    }
    let check_len = |expected_min: usize, expected_max: usize| {
        if packed_len < expected_min || packed_len > expected_max {
            Err(corrupt(format!("packed length {packed_len} is impossible")))
        } else {
            Ok(())
        }
    };
    match tag {
        TAG_BINARY => check_len(raw_len.div_ceil(8), raw_len.div_ceil(8))?,
        TAG_BLOCKS => {
            let blocks = raw_len / BLOCK;
            let min = blocks.div_ceil(8) + (raw_len - blocks * BLOCK);
            check_len(min, min + raw_len)?;
        }
        t => return Err(corrupt(format!("unknown encoding {t}"))),
    }
    let packed = lz4_flex::block::decompress(&data[HEADER..], packed_len)
        .map_err(|e| corrupt(format!("lz4: {e}")))?;
    if packed.len() != packed_len {
        return Err(corrupt("lz4 output has the wrong length".into()));
    }
    if tag == TAG_BINARY {
        let vv = u64::from(value).wrapping_mul(ONES);
        let mut words = out.chunks_exact_mut(8);
        for (w, &b) in (&mut words).zip(&packed) {
            w.copy_from_slice(&(EXPAND[b as usize] & vv).to_le_bytes());
        }
        let tail = words.into_remainder();
        if !tail.is_empty() {
            let b = packed[packed.len() - 1];
            let bytes = (EXPAND[b as usize] & vv).to_le_bytes();
            let n = tail.len();
            tail.copy_from_slice(&bytes[..n]);
        }
        return Ok(());
    }
    let blocks = raw_len / BLOCK;
    let bitmap_len = blocks.div_ceil(8);
    let tail = raw_len - blocks * BLOCK;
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

    proptest! {
        #[test]
        fn round_trips_binary_images(
            raw in prop::collection::vec(prop_oneof![3 => Just(0u8), 1 => Just(255u8)], 0..3000),
            v in 1u8..,
        ) {
            let raw: Vec<u8> = raw.into_iter().map(|b| if b == 0 { 0 } else { v }).collect();
            let enc = encode(&raw);
            prop_assert_eq!(enc[0], TAG_BINARY);
            let mut out = vec![0xAA; raw.len()];
            decode(&enc, &mut out).unwrap();
            prop_assert_eq!(out, raw);
        }
    }

    proptest! {
        /// The SIMD packer and the portable per-word one agree (bits and the "not binary" flag).
        #[test]
        fn pack64_matches_gather(
            raw in prop::collection::vec(prop_oneof![6 => Just(0u8), 3 => Just(9u8), 1 => any::<u8>()], 64),
        ) {
            let (mask, bad) = pack64(raw.as_slice().try_into().unwrap(), 9);
            let mut want = 0u64;
            let mut want_bad = false;
            for (k, w) in raw.chunks_exact(8).enumerate() {
                let w = u64::from_le_bytes(w.try_into().unwrap());
                let (b, m) = gather(w);
                want_bad |= w ^ (9u64.wrapping_mul(ONES) & m) != 0;
                want |= u64::from(b) << (8 * k);
            }
            prop_assert_eq!((mask, bad), (want, want_bad));
        }
    }

    #[test]
    fn gather_packs_one_bit_per_byte() {
        let w = u64::from_le_bytes([0, 7, 0, 0, 255, 0, 0, 1]);
        let (bits, mask) = gather(w);
        assert_eq!(bits, 0b1001_0010);
        assert_eq!(mask.to_le_bytes(), [0, 255, 0, 0, 255, 0, 0, 255]);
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
