//! The virtual sphere's error under light near the fur's horizon, claimed from where the light
//! arrives.
//!
//! The calibrated model is right on average over directions, but it passes light within about
//! ten degrees of the horizon of N_O more easily than fur does: at `mu = N_O . L = 0` its path
//! through the virtual sphere is `sqrt(1 - h^2)`, a few times the depth above the point, where a
//! layer of fur much wider than deep is crossed over many times its depth. `bench split --band`
//! lit the default path by white light from one band of elevations at a time (README, "Where
//! the error falls"); its relative error over hair pixels, at 20,000 and 60,000 strands, is
//! `BANDS` (the larger magnitude of the two).
//!
//! The claim for a scene: `sum_b s_b |e_b|` times the share of the light the virtual sphere
//! shades (the residual's, where lights are shaded apart: their shadows are traced), with `s_b`
//! band `b`'s share of what that light gives the fur the camera sees: the light arriving at
//! elevation `asin(n . w)` about the skin normal `n` (at the strands' roots, each weighted by
//! `max(0, n . towards the eye)`), each direction weighted by the model's visibility along it at
//! the top of the fur (`top_height`, 85 % of the way out through the layer; the errors are
//! relative to the light each band gives, and light
//! from under the horizon gives little). The bands were measured on the built-in torus only, so
//! this is an estimate of where the error is, not a bound; it follows the normals, not the world
//! (a groom seen from the side under light from the zenith is lit at its horizon).

use crate::environment::prefilter::downsample;
use crate::environment::{LatLong, luminance};
use crate::occlusion;
use glam::Vec3;
use rayon::prelude::*;

/// Bands of elevation about the normal, degrees (lower, upper), and the default path's relative
/// error over hair pixels under white light from that band alone (`bench split --band`,
/// 2026-12-21: the larger magnitude of 20,000 and 60,000 strands).
pub const BANDS: [(f32, f32, f64); 6] = [
    (-90.0, -10.0, 0.078),
    (-10.0, 0.0, 0.319),
    (0.0, 10.0, 0.154),
    (10.0, 20.0, 0.024),
    (20.0, 60.0, 0.021),
    (60.0, 90.0, 0.024),
];

/// Where in the layer of fur, between the inner sphere (0) and the outer one (1), the height
/// whose visibility weighs the directions lies: near the top, which the camera sees.
pub const TOP: f32 = 0.85;

/// The height `TOP` of the way from the inner sphere of radius `inner_radius` to the outer one
/// (0.91 at r = 0.4; inside the layer whatever r).
pub fn top_height(inner_radius: f32) -> f32 {
    let r = inner_radius.clamp(0.0, 1.0);
    r + TOP * (1.0 - r)
}

/// Width of the copy of the environment the shares are summed over (half as many rows: 2.8
/// degrees each; at 3.75 a band's share was off by 0.02 where the row across its edge falls).
const WIDTH: usize = 128;

/// Where the light the virtual sphere shades arrives about the fur's normals.
#[derive(Clone, Debug, PartialEq)]
pub struct Grazing {
    /// Per band of `BANDS`, its share of what the shaded light gives the fur (summing to 1
    /// where there is light).
    pub shares: [f64; 6],
    /// The shaded light's share of all of it, in [0, 1].
    pub shaded: f64,
    /// `shaded sum_b shares_b |e_b|`.
    pub claim: f64,
}

impl Grazing {
    /// The share of the shaded light within ten degrees of the horizon (the two bands about it).
    pub fn near_horizon(&self) -> f64 {
        self.shares[1] + self.shares[2]
    }
}

/// Intervals of the table of the model's visibility over mu.
const MU_STEPS: usize = 2048;

/// Strand roots sampled for `facing_normals`.
pub const ROOTS: usize = 256;

/// The skin normals under the fur the camera at `eye` sees: at up to `ROOTS` strand roots spread
/// over the groom (every n-th strand), the smooth normal at the root's nearest skin point,
/// weighted by `max(0, n . towards the eye)`. Empty without skin.
pub fn facing_normals(hair: &crate::strands::Hair, skin: &crate::skin::Mesh, skin_bvh: &crate::accel::SkinBvh, eye: Vec3) -> Vec<(Vec3, f32)> {
    let strands = hair.n_strands();
    (0..strands)
        .step_by(strands.div_ceil(ROOTS).max(1))
        .filter_map(|s| {
            let root = *hair.strand(s).first()?;
            let hit = skin_bvh.closest_point(root, f32::INFINITY)?;
            let n = skin.smooth_normal(hit.triangle as usize, hit.bary).try_normalize()?;
            Some((n, n.dot((eye - root).normalize_or_zero()).max(0.0)))
        })
        .collect()
}

/// The band of `BANDS` holding the elevation whose sine is `sine`, given the sines of the
/// bands' upper edges (the last band for 90 degrees).
fn band(sine: f32, upper: &[f32; 6]) -> usize {
    upper.iter().position(|&hi| sine < hi).unwrap_or(BANDS.len() - 1)
}

/// The shares of `shaded` (the map the virtual sphere lights) by band about `normals` (unit,
/// with non-negative weights), through the model `model` at `top_height`, and the claim,
/// `shaded`'s light taken against `whole`'s. `None` without weight or without light reaching
/// the fur.
pub fn grazing(whole: &LatLong, shaded: &LatLong, normals: &[(Vec3, f32)], model: &occlusion::Params) -> Option<Grazing> {
    let light = |map: &LatLong| -> Vec<(Vec3, f64)> {
        let small = downsample(map, WIDTH);
        (0..small.height)
            .flat_map(|y| (0..small.width).map(move |x| (x, y)))
            .map(|(x, y)| {
                let power = f64::from(luminance(small.texels[y * small.width + x]).max(0.0)) * f64::from(small.texel_solid_angle(y));
                (small.texel_direction(x, y), if power.is_finite() { power } else { 0.0 })
            })
            .collect()
    };
    let (texels, total) = (light(shaded), light(whole).iter().map(|&(_, p)| p).sum::<f64>());
    let shaded_power: f64 = texels.iter().map(|&(_, p)| p).sum();
    if !(shaded_power > 0.0 && total > 0.0) {
        return None;
    }
    let upper = BANDS.map(|(_, hi, _)| hi.to_radians().sin());
    // The visibility at that height depends on mu = n . d alone: tabulated once over mu in
    // [-1, 1] (`MU_STEPS` intervals, the nearest node taken).
    let occluder = model.occluder(Vec3::Z, top_height(model.inner_radius));
    let table: Vec<f32> = (0..=MU_STEPS)
        .map(|i| {
            let mu = -1.0 + 2.0 * i as f32 / MU_STEPS as f32;
            occluder.visibility(Vec3::new((1.0 - mu * mu).max(0.0).sqrt(), 0.0, mu))
        })
        .collect();
    let visibility = |mu: f32| table[(((mu.clamp(-1.0, 1.0) + 1.0) * 0.5 * MU_STEPS as f32).round() as usize).min(MU_STEPS)];
    // Per normal in parallel, then summed in the normals' order (a parallel reduction would add
    // in an order that depends on the threads, and the claim would not be a function of its
    // inputs to the bit).
    let per_normal: Vec<[f64; 6]> = normals
        .par_iter()
        .filter(|(_, w)| *w > 0.0)
        .map(|&(n, w)| {
            let mut per = [0.0f64; 6];
            for &(d, p) in &texels {
                let mu = n.dot(d);
                per[band(mu, &upper)] += p * f64::from(visibility(mu));
            }
            per.map(|s| s * f64::from(w))
        })
        .collect();
    let sums = per_normal.iter().fold([0.0f64; 6], |a, b| std::array::from_fn(|i| a[i] + b[i]));
    let given: f64 = sums.iter().sum();
    if !(given > 0.0) {
        return None;
    }
    let shares = sums.map(|s| s / given);
    let shaded = (shaded_power / total).min(1.0);
    let claim = shaded * shares.iter().zip(&BANDS).map(|(s, b)| s * b.2).sum::<f64>();
    Some(Grazing { shares, shaded, claim })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A model that passes everything: the shares are the light's own.
    const CLEAR: occlusion::Params = occlusion::Params { rho: 0.0, inner_radius: 0.0 };

    /// White light of radiance 1 from elevations (about +z) in [lo, hi) degrees, else black.
    fn band_light(lo: f32, hi: f32) -> LatLong {
        LatLong::from_fn(512, 256, |d| {
            let e = d.z.clamp(-1.0, 1.0).asin().to_degrees();
            if e >= lo && e < hi { Vec3::ONE } else { Vec3::ZERO }
        })
    }

    #[test]
    fn light_from_one_band_claims_that_bands_error() {
        let up = [(Vec3::Z, 1.0)];
        for (i, &(lo, hi, error)) in BANDS.iter().enumerate() {
            // The copy's rows are 2.8 degrees: a band's own texels, well inside it.
            let (a, b) = (lo + 0.3 * (hi - lo), hi - 0.3 * (hi - lo));
            let env = band_light(a, b);
            let g = grazing(&env, &env, &up, &CLEAR).unwrap();
            assert!((g.shares[i] - 1.0).abs() < 1e-9, "band {i}: {:?}", g.shares);
            assert!((g.claim - error).abs() < 1e-9, "band {i}: {} against {error}", g.claim);
            assert_eq!(g.shaded, 1.0);
        }
    }

    #[test]
    fn the_shares_follow_the_normals_not_the_world() {
        // Light from the zenith: the top of the fur is lit from its zenith, the side at its
        // horizon, and both together half and half.
        let env = band_light(80.0, 90.0);
        let top = grazing(&env, &env, &[(Vec3::Z, 1.0)], &CLEAR).unwrap();
        let side = grazing(&env, &env, &[(Vec3::X, 1.0)], &CLEAR).unwrap();
        assert!((top.shares[5] - 1.0).abs() < 1e-9, "{:?}", top.shares);
        assert!(side.near_horizon() > 0.99, "{:?}", side.shares);
        assert!(side.claim > 4.0 * top.claim, "side {} top {}", side.claim, top.claim);
        let both = grazing(&env, &env, &[(Vec3::Z, 1.0), (Vec3::X, 3.0), (Vec3::Y, 0.0)], &CLEAR).unwrap();
        for b in 0..6 {
            assert!((both.shares[b] - (0.25 * top.shares[b] + 0.75 * side.shares[b])).abs() < 1e-9);
        }
        // Normals facing away from the camera (weight 0) count for nothing.
        assert_eq!(grazing(&env, &env, &[(Vec3::X, 0.0)], &CLEAR), None);
    }

    #[test]
    fn a_uniform_sky_against_brute_force_and_the_residuals_share() {
        // A white sky about +z: the share of a band is that of its solid angle, the integral of
        // cos(e) de over it, over 2 (the whole sphere).
        let env = LatLong::constant(256, 128, Vec3::ONE);
        let g = grazing(&env, &env, &[(Vec3::Z, 1.0)], &CLEAR).unwrap();
        for (b, &(lo, hi, _)) in BANDS.iter().enumerate() {
            let exact = f64::from(hi.to_radians().sin() - lo.to_radians().sin()) / 2.0;
            assert!((g.shares[b] - exact).abs() < 0.02, "band {b}: {} against {exact}", g.shares[b]);
        }
        let exact: f64 = BANDS.iter().map(|&(lo, hi, e)| f64::from(hi.to_radians().sin() - lo.to_radians().sin()) / 2.0 * e).sum();
        assert!((g.claim - exact).abs() < 0.005, "{} against {exact}", g.claim);
        // A residual with half the light shades half of it: half the claim.
        let half = LatLong::constant(256, 128, Vec3::splat(0.5));
        let h = grazing(&env, &half, &[(Vec3::Z, 1.0)], &CLEAR).unwrap();
        assert!((h.shaded - 0.5).abs() < 1e-6 && (h.claim - 0.5 * g.claim).abs() < 1e-6, "{h:?}");
        // Through the model, each band weighs the light it gives at the top of the fur: against
        // the integral over mu = sin(elevation) of the model's visibility (a uniform sky's light
        // is uniform in mu), by the midpoint rule in f64.
        let model = occlusion::Params { rho: 3.0, inner_radius: 0.4 };
        let g = grazing(&env, &env, &[(Vec3::Z, 1.0)], &model).unwrap();
        let given = |lo: f32, hi: f32| {
            let (a, b) = (f64::from(lo.to_radians().sin()), f64::from(hi.to_radians().sin()));
            let n = 20000;
            (0..n).map(|i| a + (b - a) * (i as f64 + 0.5) / n as f64).map(|mu| {
                let l = Vec3::new((1.0 - mu * mu).max(0.0).sqrt() as f32, 0.0, mu as f32);
                f64::from(occlusion::visibility(Vec3::Z, top_height(0.4), l, 3.0, 0.4)) * (b - a) / n as f64
            }).sum::<f64>()
        };
        let all = given(-90.0, 90.0);
        for (b, &(lo, hi, _)) in BANDS.iter().enumerate() {
            let exact = given(lo, hi) / all;
            assert!((g.shares[b] - exact).abs() < 0.02, "band {b}: {} against {exact}", g.shares[b]);
        }
        // Light from below the horizon reaches the top of the fur through the whole sphere, so
        // it weighs less than its solid angle (0.41 of the sky).
        assert!(g.shares[0] < 0.2, "{:?}", g.shares);
        // A thin layer (the inner sphere at 0.95): the top of the fur is still in it, so
        // there is a claim.
        let thin = grazing(&env, &env, &[(Vec3::Z, 1.0)], &occlusion::Params { rho: 3.0, inner_radius: 0.95 }).unwrap();
        assert!(thin.claim > 0.0 && thin.claim.is_finite() && thin.shares[0] < 0.2, "{thin:?}");
        // No light: nothing to claim.
        let black = LatLong::constant(64, 32, Vec3::ZERO);
        assert_eq!(grazing(&black, &black, &[(Vec3::Z, 1.0)], &CLEAR), None);
    }
}
