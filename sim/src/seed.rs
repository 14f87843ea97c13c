/// The SplitMix64 finaliser: spreads nearby inputs (a run seed and a small index) over the whole
/// u64 range, so that seeds derived from consecutive indices share no structure. Evaluation
/// and actor schedules derive their episode seeds with it.
///
/// ```
/// assert_ne!(pedreg_sim::splitmix64(1), pedreg_sim::splitmix64(2));
/// assert_eq!(pedreg_sim::splitmix64(0), 0xe220_a839_7b1d_cdaf);
/// ```
pub fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}
