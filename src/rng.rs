//! Deterministic randomness: every random choice in hairbake is a hash of a seed and an index,
//! never of entropy, so a run is a function of its inputs.

/// SplitMix64: a well-mixed 64-bit hash of a counter (Steele, Lea and Flood 2014).
pub fn splitmix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}
