//! Calibration of the virtual sphere against traced rays: the model's two free choices that no
//! source measures on its own, fitted per groom from a few thousand rays through the real
//! strands and skin (`transmittance`, as the bake and the reference trace them).
//!
//! - **Skin visibility.** The skin sits on the inner sphere (h = r), where the model's
//!   visibility along the normal, `exp(-rho (1 - r))`, depends on rho and r alone, whatever the
//!   groom. Lambertian skin sees its cosine-weighted mean visibility
//!   `V_skin = (1/pi) integral V(w) max(0, n.w) dw`; it is traced at every skin vertex
//!   (`SKIN_VERTEX_RAYS` cosine-distributed rays each, smoothed over the vertex's triangles:
//!   `skin_vertex_visibility`), and each vertex
//!   is shaded with its own (`shading::prefiltering`): the skin a camera sees between strands is
//!   where they are sparse, and one value for the whole skin (its mean) made that skin 14 %
//!   (20,000 strands) to 35 % (60,000) too dark, against 8 % and 16 % per vertex.
//!   The same rays give the skin's *lobe*: fur passes light along the normal and stops it near
//!   the horizon, as a slab over the skin would, so the skin is shaded with its mean visibility
//!   times the environment through the kernel `cos e^(-tau / cos)` (`skin_depth`: one tau for the
//!   skin, fitted to the rays' `sum V cos / sum V`), about each vertex's *bent normal* (`sum V w`
//!   of its rays, smoothed like the visibility): the direction its light comes from, which is not
//!   the normal where the fur is uneven (the torus's own shadow inside its ring, the comb). With
//!   the diffuse map about the normal (a visibility the same in every direction), skin lit from
//!   near its horizon (Ennis's and Wells's windows on the torus's top) came out 11-92 % too
//!   bright; the lobe about the normal alone fixed the horizon but made a zenith-lit skin too
//!   bright (Uffizi's on the torus +16 % at 60,000 strands).
//! - **Skin-source heights.** The seed maps a CP's distance d to the skin linearly,
//!   `h = r + (1 - r) d / T`, with T the largest distance in the groom. Calibrated, the map goes
//!   through the traced unoccluded fraction instead: `HEIGHT_CPS` CPs spread over the groom are
//!   traced like the ray-traced bake (`HEIGHT_RAYS` rays each); their fractions, binned by their
//!   exposure `e` in [0, 1] (`exposure`: how open a CP is to the sky through a voxel grid of the
//!   strands), give a table `f(e)`, and each CP's h_O is the height whose model mean visibility
//!   is `f(e)` (`fit`). N_O stays the nearest skin normal. Binned by `d / (the strand's tip
//!   distance)` instead, every CP at one relative height got the mean of that height, and the
//!   fur the camera sees, on top of the rest, came out 12 % (60,000 strands, sunless sky) to
//!   4 % (20,000) too dark; by the exposure, within 2 %.
//!
//! - **Density.** h_O matches each CP's traced mean visibility whatever rho is; rho sets how
//!   strongly the model's visibility leans towards N_O. It is chosen so that the model's first
//!   moment about N_O, `(1/4pi) integral V(w) (N_O . w) dw` (`occlusion::first_moment` at the
//!   fitted h_O), summed over the groom, equals the traced one: the bake's own rays for the
//!   ray-traced bake (`raytrace::Output::moment`, no extra rays), the height table's CPs for the
//!   skin source (`raytrace::Output::bent` along the skin normal, its N_O).
//!   The inner radius stays the scene's (planned) one: one statistic fits one parameter.
//!
//! Everything is deterministic (points and rays from `sampling`, sums in index order), so the
//! calibration does not depend on the thread count.

use super::fit::HeightFit;
use super::raytrace::{self, Cancelled};
use super::transmittance::{self, Ray};
use crate::accel::{HairBvh, SkinBvh};
use crate::sampling::weyl;
use crate::skin::Mesh;
use crate::strands::Hair;
use glam::{Quat, Vec3};
use rayon::prelude::*;
use std::sync::atomic::AtomicBool;

/// Rays per skin vertex of the per-vertex visibility the skin is shaded with (smoothed over
/// the vertex's triangles, `skin_vertex_visibility`).
pub const SKIN_VERTEX_RAYS: u32 = 2;
/// CPs traced, rays per CP and bins of the exposure of the skin-source height table.
pub const HEIGHT_CPS: usize = 1024;
pub const HEIGHT_RAYS: u32 = 32;
pub const HEIGHT_BINS: usize = 16;
/// At most this many CPs (spread over the groom) enter the density fit.
pub const DENSITY_CPS: usize = 8192;
/// The densities searched, per virtual-sphere radius.
pub const DENSITY_RANGE: (f32, f32) = (1.0 / 16.0, 64.0);
/// Densities scanned over `DENSITY_RANGE` before the bisection.
pub const DENSITY_STEPS: usize = 11;

/// `k` directions distributed by the cosine about +z (a spiral: `cos theta = sqrt(1 - (i+1/2)/k)`,
/// azimuth `i` golden angles), so that their plain mean of a function is its cosine-weighted
/// hemispherical mean.
pub fn cosine_directions(k: u32) -> Vec<Vec3> {
    let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    (0..k)
        .map(|i| {
            let cos_t = (1.0 - (i as f32 + 0.5) / k as f32).sqrt();
            let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
            let a = golden * i as f32;
            Vec3::new(sin_t * a.cos(), sin_t * a.sin(), cos_t)
        })
        .collect()
}

/// The traced cosine-weighted visibility of every skin vertex, smoothed over its triangles.
///
/// Each vertex traces `rays` cosine-distributed rays about its normal, stratified in
/// `u = 1 - cos^2 theta`: ray `j` at `u = (j + o) / rays`, azimuth `j` golden angles, with the
/// offset `o` and a turn about the normal drawn per vertex (`weyl`), so that neighbouring vertices
/// look in different directions and their mean is an unbiased estimate over many directions.
/// Each vertex then takes the area-weighted mean over its triangles of their corners' mean
/// (`smooth_over_triangles`): at 2 rays this is about 14 directions per vertex, the noise of 8
/// unsmoothed rays at a quarter of their cost. Per vertex, because the skin a camera sees between
/// strands is where they are sparse, brighter than the skin's mean.
///
/// The same rays give the skin's lobe (`skin_depth`): how fast its visibility falls towards the
/// horizon, from `sum V cos theta / sum V` over all of them; and each vertex's *bent normal*, the
/// direction its light comes from, `sum V w` over its rays, summed over its triangles like the
/// visibility (`smooth_vectors_over_triangles`) and normalised (the normal where no ray passed).
pub fn skin_vertex_visibility(mesh: &Mesh, skin_bvh: &SkinBvh, hair_bvh: &HairBvh, opacity: f32, rays: u32) -> SkinCalibration {
    let k = rays.max(1);
    let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    let contact = transmittance::skin_contact_of(mesh);
    let traced: Vec<(f32, f64, f64, Vec3)> = (0..mesh.positions.len())
        .into_par_iter()
        .map(|i| {
            let (p, n) = (mesh.positions[i], mesh.normals.get(i).copied().unwrap_or(Vec3::Z));
            let offset = weyl(i as f64 + 1.0) as f32;
            let turn = std::f32::consts::TAU * weyl(2.0 * i as f64 + 7.0) as f32;
            let frame = Quat::from_rotation_arc(Vec3::Z, n.normalize_or(Vec3::Z)) * Quat::from_rotation_z(turn);
            let (mut sum, mut sum_cos, mut bent) = (0.0f64, 0.0f64, Vec3::ZERO);
            for j in 0..k {
                let u = (j as f32 + offset) / k as f32;
                let cos_t = (1.0 - u).max(0.0).sqrt();
                let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
                let a = golden * j as f32;
                let dir = frame * Vec3::new(sin_t * a.cos(), sin_t * a.sin(), cos_t);
                let ray = Ray { origin: p, dir, tmin: contact, tmax: f32::INFINITY };
                let v = f64::from(transmittance::through_skin_and_hair(skin_bvh, hair_bvh, ray, contact, opacity, |_, _| false));
                sum += v;
                sum_cos += v * f64::from(cos_t);
                bent += v as f32 * dir;
            }
            (((sum / f64::from(k)) as f32).clamp(0.0, 1.0), sum, sum_cos, bent)
        })
        .collect();
    // Summed in vertex order: the lobe does not depend on the thread count.
    let (sum, sum_cos) = traced.iter().fold((0.0f64, 0.0f64), |(a, b), t| (a + t.1, b + t.2));
    let means: Vec<f32> = traced.iter().map(|t| t.0).collect();
    let sums: Vec<Vec3> = traced.iter().map(|t| t.3).collect();
    let bent = smooth_vectors_over_triangles(mesh, &sums)
        .iter()
        .enumerate()
        .map(|(i, b)| b.try_normalize().unwrap_or_else(|| mesh.normals.get(i).copied().unwrap_or(Vec3::Z).normalize_or(Vec3::Z)))
        .collect();
    SkinCalibration { visibility: smooth_over_triangles(mesh, &means), depth: skin_depth(sum, sum_cos), bent }
}

/// The skin's calibration: its cosine-weighted visibility per vertex, the optical depth of
/// the slab its shading lobe models (`skin_depth`), and its bent normal per vertex (unit, in the
/// pose it was traced in), the axis of that lobe.
#[derive(Clone, Debug, PartialEq)]
pub struct SkinCalibration {
    pub visibility: Vec<f32>,
    pub depth: f32,
    pub bent: Vec<Vec3>,
}

/// The largest optical depth of the skin's slab (`skin_depth`).
pub const MAX_SKIN_DEPTH: f32 = 16.0;

/// `R(tau) = int_0^1 c^2 e^(-tau/c) dc / int_0^1 c e^(-tau/c) dc`: the mean cosine of
/// cosine-distributed rays weighted by a slab's transmittance `e^(-tau/c)` (2/3 at tau = 0,
/// rising to 1). A 512-point midpoint sum in f64.
fn slab_ratio(tau: f64) -> f64 {
    let (mut m1, mut m0) = (0.0f64, 0.0f64);
    for i in 0..512 {
        let c = (i as f64 + 0.5) / 512.0;
        let k = c * (-tau / c).exp();
        m1 += c * k;
        m0 += k;
    }
    if m0 > 0.0 { m1 / m0 } else { 1.0 }
}

/// The optical depth `tau` of the skin's slab from cosine-distributed traced rays (`sum_v` = sum
/// of their visibilities V, `sum_v_cos` = of V cos theta).
///
/// Fur passes light along the skin's normal and stops it near the horizon, as a slab over the
/// skin would: `V(theta) = V_mean e^(-tau / cos theta) / N` (N its cosine-weighted mean, so that
/// the profile's mean is `V_mean`). The skin's `integral V L cos dw` is then `V_mean pi P(n)`, the
/// environment through the kernel `cos e^(-tau / cos)` (`environment::prefilter::slab_lobe`;
/// `tau = 0` is the plain diffuse map). Under cosine-distributed rays `E[V cos] / E[V]` of that
/// profile is `slab_ratio(tau)`, rising from 2/3, so tau is where it equals the rays'
/// `sum_v_cos / sum_v` (bisection to 1e-4). A visibility that does not fall towards the horizon
/// (a ratio at most 2/3), or no light at all, gives 0; at most `MAX_SKIN_DEPTH`.
pub fn skin_depth(sum_v: f64, sum_v_cos: f64) -> f32 {
    if !(sum_v > 0.0 && sum_v_cos.is_finite()) {
        return 0.0;
    }
    let r = sum_v_cos / sum_v;
    if r <= slab_ratio(0.0) {
        return 0.0;
    }
    let (mut lo, mut hi) = (0.0f64, f64::from(MAX_SKIN_DEPTH));
    if r >= slab_ratio(hi) {
        return MAX_SKIN_DEPTH;
    }
    while hi - lo > 1e-4 {
        let mid = 0.5 * (lo + hi);
        if slab_ratio(mid) < r { lo = mid } else { hi = mid }
    }
    (0.5 * (lo + hi)) as f32
}

/// Per vertex, `(sum_t A_t q_t, sum_t A_t)` over the triangles t it belongs to (`A_t` the area,
/// `q_t = of_corners(the three corners' values)`), in f64; triangles naming a vertex beyond
/// `values` are left out. What `smooth_over_triangles` and `smooth_vectors_over_triangles` share.
fn area_sums<V: Copy, T: Copy + Default + std::ops::AddAssign + std::ops::Mul<f64, Output = T>>(mesh: &Mesh, values: &[V], of_corners: impl Fn([V; 3]) -> T) -> (Vec<T>, Vec<f64>) {
    let mut sum = vec![T::default(); values.len()];
    let mut weight = vec![0.0f64; values.len()];
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let (Some(&a), Some(&b), Some(&c)) = (values.get(tri[0] as usize), values.get(tri[1] as usize), values.get(tri[2] as usize)) else { continue };
        let area = f64::from(mesh.area(t));
        let q = of_corners([a, b, c]);
        for &v in tri {
            sum[v as usize] += q * area;
            weight[v as usize] += area;
        }
    }
    (sum, weight)
}

/// Per vertex, `sum_t A_t m_t / sum_t A_t` over the triangles t it belongs to (`A_t` the area,
/// `m_t` the mean of the three corners' values): the vertex itself and its one-ring, weighted by
/// area. A vertex of no triangle with area keeps its value. Preserves constants and the range.
pub fn smooth_over_triangles(mesh: &Mesh, values: &[f32]) -> Vec<f32> {
    let (sum, weight) = area_sums(mesh, values, |c| c.iter().map(|&x| f64::from(x)).sum::<f64>() / 3.0);
    values.iter().zip(sum.iter().zip(&weight)).map(|(&v, (&s, &w))| if w > 0.0 { (s / w) as f32 } else { v }).collect()
}

/// `smooth_over_triangles` for vectors, without the division: per vertex, `sum_t A_t s_t` over
/// its triangles t (`s_t` the sum of the three corners' vectors), in f64. Only the direction is
/// meant to be used; a vertex of no triangle with area keeps its vector.
pub fn smooth_vectors_over_triangles(mesh: &Mesh, values: &[Vec3]) -> Vec<Vec3> {
    let (sum, weight) = area_sums(mesh, values, |c| c.iter().map(|v| v.as_dvec3()).sum::<glam::DVec3>());
    values.iter().zip(sum.iter().zip(&weight)).map(|(&v, (s, &w))| if w > 0.0 { s.as_vec3() } else { v }).collect()
}

/// The area-weighted mean of per-vertex values (each vertex a third of its triangles' area);
/// 1 for a mesh without area.
pub fn area_weighted_mean(mesh: &Mesh, values: &[f32]) -> f32 {
    let (mut sum, mut area) = (0.0f64, 0.0f64);
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let a = f64::from(mesh.area(t)) / 3.0;
        for &v in tri {
            sum += a * f64::from(values.get(v as usize).copied().unwrap_or(1.0));
            area += a;
        }
    }
    if area > 0.0 { (sum / area) as f32 } else { 1.0 }
}

/// The traced unoccluded fraction against a key in [0, 1] (the exposure), at the centres of
/// `HEIGHT_BINS` equal bins of [0, 1], linearly interpolated between them.
#[derive(Clone, Debug, PartialEq)]
pub struct HeightTable {
    pub fractions: Vec<f32>,
    /// CPs traced for it.
    pub traced: u32,
}

impl HeightTable {
    /// f(x), the key x clamped to [0, 1].
    pub fn fraction(&self, x: f32) -> f32 {
        let n = self.fractions.len();
        let at = (x.clamp(0.0, 1.0) * n as f32 - 0.5).clamp(0.0, (n - 1) as f32);
        let (i, t) = (at.floor() as usize, at.fract());
        let j = (i + 1).min(n - 1);
        self.fractions[i] + (self.fractions[j] - self.fractions[i]) * t
    }

    /// Mean fraction per bin of `samples` (x, fraction); an empty bin takes the value
    /// interpolated between its nearest filled neighbours (or the nearest one at the ends), and a
    /// table without samples is all ones.
    pub fn from_samples(samples: &[(f32, f32)], bins: usize) -> HeightTable {
        let mut sum = vec![0.0f64; bins];
        let mut count = vec![0usize; bins];
        for &(x, f) in samples {
            let b = ((x.clamp(0.0, 1.0) * bins as f32) as usize).min(bins - 1);
            sum[b] += f64::from(f);
            count[b] += 1;
        }
        let filled: Vec<(usize, f32)> = (0..bins).filter(|&b| count[b] > 0).map(|b| (b, (sum[b] / count[b] as f64) as f32)).collect();
        if filled.is_empty() {
            return HeightTable { fractions: vec![1.0; bins], traced: 0 };
        }
        let fractions = (0..bins)
            .map(|b| match filled.binary_search_by_key(&b, |&(i, _)| i) {
                Ok(k) => filled[k].1,
                Err(0) => filled[0].1,
                Err(k) if k == filled.len() => filled[k - 1].1,
                Err(k) => {
                    let ((i0, f0), (i1, f1)) = (filled[k - 1], filled[k]);
                    f0 + (f1 - f0) * (b - i0) as f32 / (i1 - i0) as f32
                }
            })
            .collect();
        HeightTable { fractions, traced: samples.len() as u32 }
    }
}

/// CP indices spread over the groom (a golden-ratio sequence), about `n` of them, sorted.
pub fn sample_points(n_points: usize, n: usize) -> Vec<u32> {
    let mut points: Vec<u32> = (0..n.min(n_points)).map(|k| (weyl(k as f64 + 0.5) * n_points as f64) as u32).collect();
    points.sort_unstable();
    points.dedup();
    points
}

/// The skin source's whole calibration from one trace of `HEIGHT_CPS` sample CPs (with
/// `params`, its `rays`): the height table, their fractions binned by `x` (per CP: its
/// `exposure`), and the density fitted to their first moments about `normals` (the skin
/// source's N_O, per CP), each at its height from the table.
#[allow(clippy::too_many_arguments)]
pub fn skin_source(hair: &Hair, skin: &Mesh, skin_bvh: &SkinBvh, hair_bvh: &HairBvh, params: &raytrace::Params, x: &[f32], normals: &[Vec3], cancel: &AtomicBool) -> Result<(HeightTable, DensityFit), Cancelled> {
    let points = sample_points(hair.n_points(), HEIGHT_CPS);
    let out = raytrace::trace_points(hair, skin, skin_bvh, hair_bvh, params, &points, None, &|_, _| {}, cancel)?;
    let samples: Vec<(f32, f32)> = points.iter().zip(&out.fraction).map(|(&i, &f)| (x[i as usize], f)).collect();
    let table = HeightTable::from_samples(&samples, HEIGHT_BINS);
    let moments: Vec<(f32, f32)> = points.iter().zip(&out.bent).map(|(&i, b)| (table.fraction(x[i as usize]), b.dot(normals[i as usize]))).collect();
    let density = fit_density(&moments, params.occlusion.inner_radius, params.occlusion.rho);
    Ok((table, density))
}

/// Steps over the exposure [0, 1] at which `calibrated_heights` solves for h_O exactly.
pub const HEIGHT_STEPS: usize = 4096;

/// h_O of every CP through the table: the height whose model mean visibility (for the fit's rho
/// and r) is `table.fraction(x)` (`fit.solve`), solved at `HEIGHT_STEPS + 1` exposures evenly
/// over [0, 1] and interpolated linearly between them; solved exactly where two neighbours
/// differ by more than 0.01 (across the model's jump at the skin). A non-finite x counts as 0.
/// The map is a function of x alone, so 4,097 solves stand for the groom's 600,000 (18 of the
/// default frame's milliseconds, now 2); h_O moves by at most 1e-3 (tested), far under the
/// bake's own noise in it (0.017 at 64 rays).
pub fn calibrated_heights(table: &HeightTable, fit: &HeightFit, x: &[f32]) -> Vec<f32> {
    let exact = |x: f32| fit.solve(table.fraction(x)).h_o;
    let h: Vec<f32> = (0..=HEIGHT_STEPS).map(|i| exact(i as f32 / HEIGHT_STEPS as f32)).collect();
    x.par_iter()
        .map(|&x| {
            let x = if x.is_finite() { x.clamp(0.0, 1.0) } else { 0.0 };
            let at = x * HEIGHT_STEPS as f32;
            let i = (at as usize).min(HEIGHT_STEPS - 1);
            let (h0, h1) = (h[i], h[i + 1]);
            if (h1 - h0).abs() > 0.01 { exact(x) } else { h0 + (h1 - h0) * (at - i as f32).clamp(0.0, 1.0) }
        })
        .collect()
}

/// The density that makes the model lean as the traced visibility does (see the module doc).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DensityFit {
    /// The fitted rho, in `DENSITY_RANGE`.
    pub rho: f32,
    /// Mean traced first moment over the CPs fitted on.
    pub traced: f32,
    /// Mean model first moment over the same CPs at the fitted rho.
    pub model: f32,
    /// CPs fitted on.
    pub cps: u32,
}

/// The model's first moment as a function of its mean visibility, at one (rho, r): both
/// tabulated on heights from r (or 0) to 1, dense at both ends, and read by interpolation.
struct MomentCurve {
    means: Vec<f64>,
    moments: Vec<f64>,
}

impl MomentCurve {
    fn new(rho: f32, inner_radius: f32) -> Self {
        let n = 48;
        let r = inner_radius.clamp(0.0, 1.0);
        let mut heights: Vec<f32> = (0..=n)
            .flat_map(|i| {
                let u = i as f32 / n as f32;
                [r + (1.0 - r) * u, 1.0 - (1.0 - r) * (1.0 - u).powi(2), r + (1.0 - r) * u * u]
            })
            .collect();
        heights.sort_by(f32::total_cmp);
        heights.dedup();
        let pairs: Vec<(f64, f64)> = heights
            .par_iter()
            .map(|&h| {
                let (mean, moment) = crate::occlusion::mean_and_first_moment(h, rho, r);
                (f64::from(mean), f64::from(moment))
            })
            .collect();
        let mut means: Vec<f64> = pairs.iter().map(|p| p.0).collect();
        for i in 1..means.len() {
            means[i] = means[i].max(means[i - 1]);
        }
        MomentCurve { means, moments: pairs.iter().map(|p| p.1).collect() }
    }

    /// The first moment at the height whose mean is `fraction` (clamped to the model's range,
    /// as `fit::HeightFit::solve` clamps h_O).
    fn moment(&self, fraction: f32) -> f64 {
        let f = f64::from(fraction);
        let k = self.means.partition_point(|&m| m < f);
        if k == 0 {
            return self.moments[0];
        }
        if k == self.means.len() {
            return *self.moments.last().unwrap();
        }
        let (m0, m1) = (self.means[k - 1], self.means[k]);
        let t = if m1 > m0 { (f - m0) / (m1 - m0) } else { 1.0 };
        self.moments[k - 1] + (self.moments[k] - self.moments[k - 1]) * t
    }

    /// Mean model moment over `samples` (fraction, traced moment).
    fn mean(&self, samples: &[(f32, f32)]) -> f64 {
        samples.iter().map(|&(f, _)| self.moment(f)).sum::<f64>() / samples.len() as f64
    }
}

/// The rho in `DENSITY_RANGE` whose model, with h_O fitted to each sample's fraction, has the
/// samples' mean traced first moment (samples: (fraction, traced moment about N_O)).
///
/// Where the model can express the fractions, its moment at a given fraction grows with rho (a
/// denser sphere needs a higher point for the same mean, and leans more). At small rho it cannot:
/// dark fractions clamp to h = r, on the skin, whose shadow is a whole hemisphere, and the moment
/// rises again. So the range is scanned at `DENSITY_STEPS` densities evenly in log rho, from the
/// densest down as far as the first crossing (the one at the highest density, the expressive
/// side), which is bisected in log rho to 0.1 %; without a crossing the scanned density nearest
/// the traced moment is taken. Without samples,
/// `rho` unchanged.
pub fn fit_density(samples: &[(f32, f32)], inner_radius: f32, rho: f32) -> DensityFit {
    if samples.is_empty() {
        return DensityFit { rho, traced: 0.0, model: 0.0, cps: 0 };
    }
    let traced = samples.iter().map(|&(_, m)| f64::from(m)).sum::<f64>() / samples.len() as f64;
    let at = |log_rho: f32| MomentCurve::new(log_rho.exp(), inner_radius).mean(samples) - traced;
    let (lo, hi) = (DENSITY_RANGE.0.ln(), DENSITY_RANGE.1.ln());
    // Scanned from the densest down, and only as far as the first crossing, which is the
    // highest one a whole scan finds (each curve costs some 150 quadratures).
    let x_of = |i: usize| lo + (hi - lo) * i as f32 / (DENSITY_STEPS - 1) as f32;
    let mut grid: Vec<(f32, f64)> = Vec::with_capacity(DENSITY_STEPS);
    let mut crossing = None;
    for i in (0..DENSITY_STEPS).rev() {
        let point = (x_of(i), at(x_of(i)));
        if let Some(&above) = grid.last() {
            if point.1 < 0.0 && above.1 >= 0.0 {
                crossing = Some((point.0, above.0));
                break;
            }
        }
        grid.push(point);
    }
    grid.reverse();
    let fitted = match crossing {
        Some((below, above)) => {
            let (mut a, mut b) = (below, above);
            while b - a > 1e-3 {
                let mid = 0.5 * (a + b);
                if at(mid) < 0.0 { a = mid } else { b = mid }
            }
            0.5 * (a + b)
        }
        None => grid.iter().min_by(|p, q| p.1.abs().total_cmp(&q.1.abs())).unwrap().0,
    };
    DensityFit { rho: fitted.exp(), traced: traced as f32, model: (at(fitted) + traced) as f32, cps: samples.len() as u32 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn calibrated_heights_interpolate_the_exact_solve_within_a_thousandth() {
        // A steep table (dark roots to open tips) at the default r, and a dense and a thin rho:
        // every exposure's interpolated h_O against its own exact solve.
        let table = HeightTable { fractions: (0..16).map(|b| (b as f32 / 15.0).powi(3)).collect(), traced: 16 };
        let x: Vec<f32> = (0..20_001).map(|i| i as f32 / 20_000.0).chain([f32::NAN, -1.0, 2.0]).collect();
        for rho in [0.5, 2.0, 8.0] {
            let fit = HeightFit::new(rho, 0.4, 512);
            let h = calibrated_heights(&table, &fit, &x);
            for (&x, &h) in x.iter().zip(&h) {
                let exact = fit.solve(table.fraction(if x.is_finite() { x } else { 0.0 })).h_o;
                assert!((h - exact).abs() <= 1e-3, "rho {rho}, x {x}: {h} against {exact}");
            }
        }
    }

    #[test]
    fn the_skin_depth_recovers_the_depth_of_a_slab() {
        // V = e^(-tau / cos) under cosine-distributed directions (pdf cos / pi): E[V] and
        // E[V cos] by quadrature over theta in f64, independently of `slab_ratio`'s sum in c.
        for tau in [0.05f64, 0.4, 1.0, 3.0, 8.0] {
            let n = 200_000;
            let (mut e_v, mut e_vc) = (0.0f64, 0.0f64);
            for i in 0..n {
                let t = std::f64::consts::FRAC_PI_2 * (i as f64 + 0.5) / n as f64;
                let w = 2.0 * t.cos() * t.sin() * std::f64::consts::FRAC_PI_2 / n as f64;
                let v = (-tau / t.cos()).exp();
                e_v += w * v;
                e_vc += w * v * t.cos();
            }
            let depth = f64::from(skin_depth(e_v, e_vc));
            assert!((depth - tau).abs() < 2e-3 * tau.max(1.0), "tau {tau}: depth {depth}");
        }
        // No light, non-finite sums, a visibility not falling towards the horizon: no slab.
        assert_eq!(skin_depth(0.0, 0.0), 0.0);
        assert_eq!(skin_depth(f64::NAN, 1.0), 0.0);
        assert_eq!(skin_depth(1.0, f64::INFINITY), 0.0);
        assert_eq!(skin_depth(1.0, 0.5), 0.0);
        // Light only along the normal: the deepest slab, never infinite.
        assert_eq!(skin_depth(1.0, 1.0), MAX_SKIN_DEPTH);
    }

    #[test]
    fn cosine_directions_have_the_cosine_moments() {
        // E[cos] = 2/3 and E[cos^2] = 1/2 under the cosine-weighted hemisphere.
        let d = cosine_directions(4096);
        let m1 = d.iter().map(|v| f64::from(v.z)).sum::<f64>() / 4096.0;
        let m2 = d.iter().map(|v| f64::from(v.z).powi(2)).sum::<f64>() / 4096.0;
        assert!((m1 - 2.0 / 3.0).abs() < 1e-3 && (m2 - 0.5).abs() < 1e-3, "{m1} {m2}");
        assert!(d.iter().all(|v| (v.length() - 1.0).abs() < 1e-5 && v.z > 0.0));
    }

    #[test]
    fn the_table_interpolates_its_bins_and_fills_the_empty_ones() {
        let t = HeightTable::from_samples(&[(0.05, 0.2), (0.05, 0.4), (0.95, 0.9)], 10);
        assert_eq!(t.fractions[0], 0.3);
        assert_eq!(t.fractions[9], 0.9);
        assert!((t.fractions[5] - (0.3 + 0.6 * 5.0 / 9.0)).abs() < 1e-6);
        assert_eq!(t.fraction(0.0), 0.3);
        assert!((t.fraction(0.1) - (0.3 + (t.fractions[1] - 0.3) * 0.5)).abs() < 1e-6);
        assert_eq!(HeightTable::from_samples(&[], 4).fractions, vec![1.0; 4]);
    }

    #[test]
    fn the_density_fit_recovers_the_density_of_a_model_groom() {
        // CPs whose traced visibility is the model's own at rho = 5: the fit finds 5.
        let (rho, r) = (5.0f32, 0.4f32);
        let samples: Vec<(f32, f32)> = (0..200)
            .map(|i| {
                let h = r + (1.0 - r) * (i as f32 + 0.5) / 200.0;
                (crate::occlusion::mean_visibility(h, rho, r), crate::occlusion::first_moment(h, rho, r))
            })
            .collect();
        let fit = fit_density(&samples, r, 2.0);
        assert!((fit.rho / rho - 1.0).abs() < 0.01, "{fit:?}");
        assert!((fit.model / fit.traced - 1.0).abs() < 1e-3, "{fit:?}");
        // The model's moment at a fraction grows with rho where the model expresses the
        // fractions, and rises again at small rho, where they clamp to the skin (the scan's reason).
        let means: Vec<f64> = [0.25f32, 1.0, 4.0, 16.0].iter().map(|&p| MomentCurve::new(p, r).mean(&samples)).collect();
        assert!(means[1] < means[2] && means[2] < means[3] && means[0] > means[1], "{means:?}");
        // Beyond reach: the nearest the range gets; no samples: unchanged.
        let none = fit_density(&[(0.5, 0.0)], r, 2.0);
        assert!(none.model > 0.0 && DENSITY_RANGE.0 <= none.rho && none.rho <= DENSITY_RANGE.1, "{none:?}");
        let all = fit_density(&[(0.5, 0.3)], r, 2.0);
        assert!(all.model < 0.3, "{all:?}");
        assert_eq!(fit_density(&[], r, 2.0).rho, 2.0);
    }
}
