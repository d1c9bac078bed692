//! Deterministic sample sets and randomness: every random choice in hairbake is a hash of a seed
//! and an index, never of entropy, so a run is a function of its inputs (the caches depend on it).
//!
//! - `splitmix`: SplitMix64, the one hash of a counter (Steele, Lea and Flood 2014);
//! - `weyl`: the golden-ratio Weyl sequence `frac((k + offset) / phi)`, an even spread of [0,1);
//! - `fibonacci_directions`: the spherical Fibonacci set of K directions;
//! - `rotation_for`: a uniformly distributed rotation per index (Shoemake 1992);
//! - `uniforms`: Roberts' R_10 quasi-random sequence, randomised per key.

use glam::{Quat, Vec3};

/// SplitMix64: a well-mixed 64-bit hash of a counter (Steele, Lea and Flood 2014).
pub fn splitmix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// `frac(x / phi)` for the golden ratio phi, computed in f64: `weyl(k + 0.5)` for k = 0, 1, ...
/// spreads evenly over [0,1), and so does any other offset.
pub fn weyl(x: f64) -> f64 {
    (x * 0.618_033_988_749_894_9).fract()
}

/// K directions of a spherical Fibonacci set: `z = 1 - (2k + 1)/K`, azimuth `k` golden angles.
pub fn fibonacci_directions(k: u32) -> Vec<Vec3> {
    let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    (0..k)
        .map(|i| {
            let z = 1.0 - (2.0 * i as f32 + 1.0) / k as f32;
            let s = (1.0 - z * z).max(0.0).sqrt();
            let a = golden * i as f32;
            Vec3::new(s * a.cos(), s * a.sin(), z)
        })
        .collect()
}

/// A uniformly distributed rotation drawn from `index` (Shoemake 1992, from three uniforms).
pub fn rotation_for(index: u64) -> Quat {
    let h = splitmix(index ^ 0xA076_1D64_78BD_642F);
    let u = |k: u32| ((h >> (k * 21)) & 0x1F_FFFF) as f32 / (1u32 << 21) as f32;
    let (u1, u2, u3) = (u(0), u(1), u(2));
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    let (t2, t3) = (std::f32::consts::TAU * u2, std::f32::consts::TAU * u3);
    Quat::from_xyzw(a * t2.sin(), a * t2.cos(), b * t3.sin(), b * t3.cos()).normalize()
}

/// Ten uniforms in [0,1) for sample `j` of the point keyed `key`: a randomised Kronecker
/// sequence (Roberts' R_10: `frac(offset_i + j alpha_i)`, `alpha_i = phi_10^-(i+1)` with
/// `phi_10` the positive root of `x^11 = x + 1`), the offsets drawn from a hash of the key. Each
/// sample is uniform, so an estimate stays unbiased, while the samples of one point spread
/// more evenly than independent ones and the error falls faster with the sample count.
pub fn uniforms(key: u64, j: u32) -> [f32; 10] {
    static ALPHA: std::sync::OnceLock<[f64; 10]> = std::sync::OnceLock::new();
    let alpha = ALPHA.get_or_init(|| {
        // Newton on x^11 - x - 1 from 1.1.
        let mut x = 1.1f64;
        for _ in 0..50 {
            x -= (x.powi(11) - x - 1.0) / (11.0 * x.powi(10) - 1.0);
        }
        std::array::from_fn(|i| x.powi(-(i as i32 + 1)))
    });
    let mut out = [0.0; 10];
    let mut h = splitmix(key ^ 0x5851_F42D_4C95_7F2D);
    for (i, u) in out.iter_mut().enumerate() {
        h = splitmix(h);
        let offset = (h >> 11) as f64 * (1.0 / 9_007_199_254_740_992.0);
        let v = (offset + f64::from(j) * alpha[i]).fract() as f32;
        // Rounding to f32 can give exactly 1.0; keep it below.
        *u = v.min(1.0 - f32::EPSILON / 2.0);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fibonacci_set_is_balanced() {
        for k in [8u32, 64, 256] {
            let d = fibonacci_directions(k);
            let mean: Vec3 = d.iter().copied().sum::<Vec3>() / k as f32;
            assert!(mean.length() < 2.0 / k as f32, "K = {k}: {mean}");
            assert!(d.iter().all(|v| (v.length() - 1.0).abs() < 1e-5));
        }
    }

    #[test]
    fn rotations_are_unit_and_differ_by_index() {
        let a = rotation_for(1);
        let b = rotation_for(2);
        assert!((a.length() - 1.0).abs() < 1e-5 && (b.length() - 1.0).abs() < 1e-5);
        assert!(a.dot(b).abs() < 0.999);
        assert_eq!(rotation_for(7), rotation_for(7));
    }

    #[test]
    fn uniforms_stay_in_the_unit_interval_and_are_a_function_of_key_and_index() {
        for j in 0..1000 {
            let u = uniforms(42, j);
            assert!(u.iter().all(|v| (0.0..1.0).contains(v)), "{u:?}");
            assert_eq!(u, uniforms(42, j));
        }
        assert_ne!(uniforms(1, 0), uniforms(2, 0));
    }
}
