//! Calibration of the virtual sphere against traced rays: the model's two free choices that no
//! source measures on its own, fitted per groom from a few thousand rays through the real
//! strands and skin (`transmittance`, as the bake and the reference trace them).
//!
//! - **Skin visibility.** The skin sits on the inner sphere (h = r), where the model's
//!   visibility along the normal, `exp(-rho (1 - r))`, depends on rho and r alone, whatever the
//!   groom. Lambertian skin sees its cosine-weighted mean visibility
//!   `V_skin = (1/pi) integral V(w) max(0, n.w) dw`; it is measured at `SKIN_POINTS` points
//!   spread over the skin by area, `SKIN_RAYS` cosine-distributed rays each, and the skin is
//!   shaded with it (`shading::shade_skin`).
//! - **Skin-source heights.** The seed maps a CP's distance d to the skin linearly,
//!   `h = r + (1 - r) d / T`, with T the largest distance in the groom. Calibrated, the map goes
//!   through the traced unoccluded fraction instead: `HEIGHT_CPS` CPs spread over the groom are
//!   traced like the ray-traced bake (`HEIGHT_RAYS` rays each); their fractions, binned by
//!   `x = d / (the strand's tip distance)`, give a table `f(x)`, and each CP's h_O is the height
//!   whose model mean visibility is `f(x)` (`fit`). N_O stays the nearest skin normal.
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

/// Skin points and rays per point of the skin visibility.
pub const SKIN_POINTS: usize = 1024;
pub const SKIN_RAYS: u32 = 32;
/// CPs traced, rays per CP and bins of x of the skin-source height table.
pub const HEIGHT_CPS: usize = 1536;
pub const HEIGHT_RAYS: u32 = 64;
pub const HEIGHT_BINS: usize = 16;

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

/// `n` points on `mesh` spread by area (a triangle by a golden-ratio sequence over the
/// cumulative area, a point in it by a second one), with their smooth normals.
pub fn skin_points(mesh: &Mesh, n: usize) -> Vec<(Vec3, Vec3)> {
    let mut cumulative = Vec::with_capacity(mesh.triangles.len());
    let mut total = 0.0f64;
    for t in 0..mesh.triangles.len() {
        total += f64::from(mesh.area(t));
        cumulative.push(total);
    }
    if total <= 0.0 {
        return Vec::new();
    }
    (0..n)
        .map(|k| {
            let u = weyl(k as f64 + 0.5) * total;
            let t = cumulative.partition_point(|&c| c <= u).min(cumulative.len() - 1);
            // A point uniform in the triangle from two more sequence values (square-root map).
            let (a, b) = (weyl(2.0 * k as f64 + 0.25) as f32, weyl(3.0 * k as f64 + 0.75) as f32);
            let s = a.sqrt();
            let bary = Vec3::new(1.0 - s, s * (1.0 - b), s * b);
            (mesh.point(t, bary), mesh.smooth_normal(t, bary))
        })
        .collect()
}

/// The traced cosine-weighted mean visibility of the skin (see the module doc): 0 where a ray
/// meets the skin again, else its transmittance through the strands of `opacity`.
pub fn skin_visibility(mesh: &Mesh, skin_bvh: &SkinBvh, hair_bvh: &HairBvh, opacity: f32, points: usize, rays: u32) -> f32 {
    let pts = skin_points(mesh, points);
    if pts.is_empty() {
        return 1.0;
    }
    let directions = cosine_directions(rays.max(1));
    let extent = mesh.positions.iter().fold(0.0f32, |m, p| m.max(p.abs().max_element()));
    let contact = transmittance::skin_contact(extent);
    let per_point: Vec<f64> = pts
        .par_iter()
        .enumerate()
        .map(|(i, &(p, n))| {
            // The set about the normal, turned about it by a hash of the point (decorrelation).
            let frame = Quat::from_rotation_arc(Vec3::Z, n.normalize_or(Vec3::Z)) * Quat::from_rotation_z(std::f32::consts::TAU * weyl(i as f64 + 1.0) as f32);
            let sum: f64 = directions
                .iter()
                .map(|&d| {
                    let ray = Ray { origin: p, dir: frame * d, tmin: contact, tmax: f32::INFINITY };
                    f64::from(transmittance::through_skin_and_hair(skin_bvh, hair_bvh, ray, contact, opacity, |_, _| false))
                })
                .sum();
            sum / directions.len() as f64
        })
        .collect();
    (per_point.iter().sum::<f64>() / per_point.len() as f64) as f32
}

/// The traced unoccluded fraction against `x = d / (tip distance)`, at the centres of
/// `HEIGHT_BINS` equal bins of [0, 1], linearly interpolated between them.
#[derive(Clone, Debug, PartialEq)]
pub struct HeightTable {
    pub fractions: Vec<f32>,
    /// CPs traced for it.
    pub traced: u32,
}

impl HeightTable {
    /// f(x), x clamped to [0, 1].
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

/// Each CP's `x = d / (its strand's tip distance)` in [0, 1], from its distance to the skin
/// (`distances`, indexed like `hair.points`); 0 for strands whose tip touches the skin.
pub fn relative_distances(hair: &Hair, distances: &[f32]) -> Vec<f32> {
    let mut x = vec![0.0f32; distances.len()];
    for s in 0..hair.n_strands() {
        let r = hair.range(s);
        let tip = r.clone().last().map_or(0.0, |i| distances[i]);
        for i in r {
            x[i] = if tip > 0.0 { (distances[i] / tip).clamp(0.0, 1.0) } else { 0.0 };
        }
    }
    x
}

/// CP indices spread over the groom (a golden-ratio sequence), about `n` of them, sorted.
pub fn sample_points(n_points: usize, n: usize) -> Vec<u32> {
    let mut points: Vec<u32> = (0..n.min(n_points)).map(|k| (weyl(k as f64 + 0.5) * n_points as f64) as u32).collect();
    points.sort_unstable();
    points.dedup();
    points
}

/// The height table of a groom: `HEIGHT_CPS` sample CPs traced with `params` (its `rays`), their
/// fractions binned by `x` (per CP, from `relative_distances`).
pub fn height_table(hair: &Hair, skin: &Mesh, skin_bvh: &SkinBvh, hair_bvh: &HairBvh, params: &raytrace::Params, x: &[f32], cancel: &AtomicBool) -> Result<HeightTable, Cancelled> {
    let points = sample_points(hair.n_points(), HEIGHT_CPS);
    let out = raytrace::bake_points(hair, skin, skin_bvh, hair_bvh, params, &points, &|_, _| {}, cancel)?;
    let samples: Vec<(f32, f32)> = points.iter().zip(&out.fraction).map(|(&i, &f)| (x[i as usize], f)).collect();
    Ok(HeightTable::from_samples(&samples, HEIGHT_BINS))
}

/// h_O of every CP through the table: the height whose model mean visibility (for the fit's rho
/// and r) is `table.fraction(x)`.
pub fn calibrated_heights(table: &HeightTable, fit: &HeightFit, x: &[f32]) -> Vec<f32> {
    x.par_iter().map(|&x| fit.solve(table.fraction(x)).h_o).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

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
    fn skin_points_lie_on_the_skin_and_cover_it() {
        let mesh = Mesh::sphere(2.0, 64, 32);
        let pts = skin_points(&mesh, 500);
        assert_eq!(pts.len(), 500);
        assert!(pts.iter().all(|(p, n)| (p.length() - 2.0).abs() < 0.01 && n.angle_between(*p) < 0.05));
        let mean: Vec3 = pts.iter().map(|(p, _)| *p).sum::<Vec3>() / 500.0;
        assert!(mean.length() < 0.1, "{mean}");
    }
}
