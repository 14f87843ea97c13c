//! Frame compression, lossless for any bytes, fast for rendered frames.
//!
//! The simulator renders binary images (every byte 0 or 255, mostly 0). Encodings:
//!
//! - **sparse bits** (tag 2): when every byte is 0 or one value `v`, each 64-byte run of the
//!   frame is packed to a 64-bit mask (SSE2 compare + movemask; a multiply-gather elsewhere), and
//!   only the non-zero masks are kept, with a bitmap saying which. No entropy coder: on a 200 px
//!   frame this is about 5.3 KB, against 3.5 KB when the bit plane is also lz4-compressed, but
//!   lz4 cost more than the packing itself (15 µs of about 25) and bounded the shared-memory
//!   ingest. Decoding expands bits through a lookup table.
//! - **blocks** (tag 0), for anything else: all-zero [`BLOCK`]-byte blocks are dropped (with a
//!   bitmap saying which), the rest is lz4-compressed.
//! - **binary** (tag 1, decoded only, for snapshots written before tag 2): the whole bit plane,
//!   lz4-compressed.
//!
//! Layout: `tag: u8`, `value: u8` (binary kinds) or 0, `raw_len: u32 LE`, `packed_len: u32 LE`
//! (the body's length before lz4; for tag 2 the body's own length), then the body.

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
const TAG_SPARSE_BITS: u8 = 2;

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

/// The sparse bit plane of `raw` (see the module doc), if every byte is 0 or `v`.
fn pack_sparse_bits(raw: &[u8], v: u8) -> Option<Vec<u8>> {
    let words = raw.len().div_ceil(64);
    let bitmap_len = words.div_ceil(8);
    // Room for a typical rendered frame (about a third of the words set) without regrowing.
    let mut out = Vec::with_capacity(bitmap_len + 8 * (words / 3 + 1));
    out.resize(bitmap_len, 0);
    let mut bad = false;
    let keep = |out: &mut Vec<u8>, i: usize, mask: u64| {
        if mask != 0 {
            out[i / 8] |= 1 << (i % 8);
            out.extend_from_slice(&mask.to_le_bytes());
        }
    };
    let chunks = raw.chunks_exact(64);
    let tail = chunks.remainder();
    let full = raw.len() / 64;
    for (i, c) in chunks.enumerate() {
        let (mask, wrong) = pack64(c.try_into().expect("64 bytes"), v);
        bad |= wrong;
        keep(&mut out, i, mask);
    }
    if !tail.is_empty() {
        let vv = u64::from(v).wrapping_mul(ONES);
        let mut mask = 0u64;
        for (k, w) in tail.chunks(8).enumerate() {
            let mut last = [0u8; 8];
            last[..w.len()].copy_from_slice(w);
            let w = u64::from_le_bytes(last);
            let (b, m) = gather(w);
            bad |= w ^ (vv & m) != 0;
            mask |= u64::from(b) << (8 * k);
        }
        keep(&mut out, full, mask);
    }
    (!bad).then_some(out)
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
    let (tag, value, packed_len, body) = match pack_sparse_bits(raw, v) {
        Some(bits) => (TAG_SPARSE_BITS, v, bits.len(), bits),
        None => {
            let packed = pack_blocks(raw);
            (
                TAG_BLOCKS,
                0,
                packed.len(),
                lz4_flex::block::compress(&packed),
            )
        }
    };
    let mut out = Vec::with_capacity(HEADER + body.len());
    out.push(tag);
    out.push(value);
    out.extend_from_slice(&(raw.len() as u32).to_le_bytes());
    out.extend_from_slice(&(packed_len as u32).to_le_bytes());
    out.extend_from_slice(&body);
    out
}

/// Expands a tag-2 body into `out`.
fn unpack_sparse_bits(body: &[u8], value: u8, out: &mut [u8]) -> Result<(), String> {
    let words = out.len().div_ceil(64);
    let bitmap_len = words.div_ceil(8);
    if body.len() < bitmap_len {
        return Err("shorter than its bitmap".into());
    }
    let (bitmap, mut rest) = body.split_at(bitmap_len);
    let set: usize = bitmap.iter().map(|b| b.count_ones() as usize).sum();
    if rest.len() != 8 * set {
        return Err("word count does not match its bitmap".into());
    }
    let vv = u64::from(value).wrapping_mul(ONES);
    for (i, chunk) in out.chunks_mut(64).enumerate() {
        if bitmap[i / 8] & (1 << (i % 8)) == 0 {
            chunk.fill(0);
            continue;
        }
        let (mask, more) = rest.split_at(8);
        rest = more;
        for (dst, &b) in chunk.chunks_mut(8).zip(mask) {
            let bytes = (EXPAND[b as usize] & vv).to_le_bytes();
            dst.copy_from_slice(&bytes[..dst.len()]);
        }
    }
    Ok(())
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
        TAG_SPARSE_BITS => {
            let words = raw_len.div_ceil(64);
            check_len(words.div_ceil(8), words.div_ceil(8) + 8 * words)?;
            if data.len() != HEADER + packed_len {
                return Err(corrupt("body length differs from its header".into()));
            }
            return unpack_sparse_bits(&data[HEADER..], value, out).map_err(corrupt);
        }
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
            prop_assert_eq!(enc[0], TAG_SPARSE_BITS);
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

    proptest! {
        /// Frames stored as tag 1 (whole bit plane + lz4) by earlier builds still decode.
        #[test]
        fn legacy_binary_frames_decode(
            raw in prop::collection::vec(prop_oneof![3 => Just(0u8), 1 => Just(255u8)], 0..3000),
        ) {
            let mut plane = vec![];
            for w in raw.chunks(8) {
                let mut last = [0u8; 8];
                last[..w.len()].copy_from_slice(w);
                plane.push(gather(u64::from_le_bytes(last)).0);
            }
            let mut enc = vec![TAG_BINARY, 255];
            enc.extend_from_slice(&(raw.len() as u32).to_le_bytes());
            enc.extend_from_slice(&(plane.len() as u32).to_le_bytes());
            enc.extend_from_slice(&lz4_flex::block::compress(&plane));
            let mut out = vec![0xAA; raw.len()];
            decode(&enc, &mut out).unwrap();
            prop_assert_eq!(out, raw);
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
        // A body one byte short or long, and a bitmap claiming more words than the body holds.
        assert_eq!(enc[0], TAG_SPARSE_BITS);
        assert!(decode(&enc[..enc.len() - 1], &mut out).is_err());
        let mut long = enc.clone();
        long.push(0);
        assert!(decode(&long, &mut out).is_err());
        let mut lying = enc.clone();
        let zero_bit = (0..8)
            .find(|b| lying[HEADER] & (1 << b) == 0)
            .expect("an unset word");
        lying[HEADER] |= 1 << zero_bit;
        assert!(decode(&lying, &mut out).is_err());
    }
}
