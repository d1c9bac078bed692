//! N_O and h_O from the nearest skin point (the seed's source for short hair).
//!
//! For a CP at `p` with nearest skin point `q` (a BVH closest-point query, valid for any mesh):
//! - N_O is the smooth skin normal at `q`;
//! - h_O = r + (1 - r) * clamp(d / T, 0, 1), with `d = |p - q|`, `r` the inner-sphere radius
//!   ratio and `T` the thickness of the hair layer (by default the largest `d` of the groom).
//!
//! So h_O = r on the skin, where the inner sphere makes the skin a half-space blocker, and 1 at
//! the outer surface of the layer, where the point sits on the virtual sphere. A CP behind the
//! skin (`(p - q) . N < 0`, e.g. a root a rounding error inside a tessellated surface) is taken as
//! on it: d = 0.
//!
//! Consecutive CPs of a strand are near each other, so each query is bounded by the distance to
//! the previous CP's skin point, which prunes most of the BVH; strands are queried in the Z
//! order of their roots (`accel::morton_order`), so neighbours share the cache.

use super::Attributes;
use crate::accel::SkinBvh;
use crate::skin::Mesh;
use crate::strands::Hair;
use glam::Vec3;
use rayon::prelude::*;

/// Parameters of the mapping from skin distance to h_O.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Params {
    /// Inner-sphere radius ratio r in [0,1): h_O at the skin.
    pub inner_radius: f32,
    /// Hair layer thickness T, world units; `None` takes the largest CP distance.
    pub layer_thickness: Option<f32>,
}

/// The attributes and the layer thickness that was used.
#[derive(Clone, Debug, PartialEq)]
pub struct Output {
    pub attributes: Attributes,
    pub layer_thickness: f32,
}

/// Computes N_O and h_O for every CP of `hair` from the nearest point of `mesh`.
pub fn compute(hair: &Hair, mesh: &Mesh, bvh: &SkinBvh, params: Params) -> Output {
    let flat = nearest(hair, mesh, bvh);
    let layer_thickness = params
        .layer_thickness
        .unwrap_or_else(|| flat.iter().map(|&(_, d)| d).fold(0.0, f32::max));
    let r = params.inner_radius.clamp(0.0, 1.0);
    let h_of = |d: f32| {
        if layer_thickness > 0.0 && layer_thickness.is_finite() {
            r + (1.0 - r) * (d / layer_thickness).clamp(0.0, 1.0)
        } else {
            r
        }
    };
    Output {
        attributes: Attributes {
            n_o: flat.iter().map(|&(n, _)| n).collect(),
            h_o: flat.iter().map(|&(_, d)| h_of(d)).collect(),
        },
        layer_thickness,
    }
}

/// For every CP of `hair`: the smooth skin normal at its nearest point of `mesh`, and its
/// distance to it (0 behind the skin).
pub fn nearest(hair: &Hair, mesh: &Mesh, bvh: &SkinBvh) -> Vec<(Vec3, f32)> {
    // Strands in the Z order of their roots: strands queried one after another sit near each
    // other and find the same BVH nodes and triangles in cache (a third less time than the
    // groom's own order at 60,000 strands, whose roots a low-discrepancy sequence spreads).
    let order = crate::accel::morton_order(&hair.roots());
    let mut out = vec![(Vec3::Z, 0.0f32); hair.n_points()];
    let per_strand: Vec<Vec<(Vec3, f32)>> = order
        .par_iter()
        .map(|&s| {
            let s = s as usize;
            let mut prev: Option<Vec3> = None;
            hair.strand(s)
                .iter()
                .map(|&p| {
                    // The previous CP's skin point bounds this CP's distance.
                    let bound = prev.map_or(f32::INFINITY, |q| q.distance(p) * (1.0 + 1e-4) + 1e-6);
                    let hit = bvh
                        .closest_point(p, bound)
                        .or_else(|| bvh.closest_point(p, f32::INFINITY));
                    match hit {
                        Some(hit) => {
                            prev = Some(hit.point);
                            let n = mesh.smooth_normal(hit.triangle as usize, hit.bary);
                            let d = if (p - hit.point).dot(n) < 0.0 { 0.0 } else { hit.distance };
                            (n, d)
                        }
                        // Only a non-finite CP has no nearest point; readers reject those.
                        None => (Vec3::Z, 0.0),
                    }
                })
                .collect()
        })
        .collect();
    for (&s, values) in order.iter().zip(per_strand) {
        out[hair.range(s as usize)].copy_from_slice(&values);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sphere_skin_gives_the_closed_form() {
        // On a sphere of radius R the nearest point to p is R p/|p|, the normal p/|p| and the
        // distance |p| - R. The mesh's angular resolution (pi/64 between rings) bounds the error:
        // normals within a quarter of it, heights within 2.5e-3.
        let radius = 1.0;
        let mesh = Mesh::sphere(radius, 128, 64);
        let bvh = SkinBvh::new(&mesh);
        let mut strands = Vec::new();
        for i in 0..50 {
            let a = i as f32 * 0.7;
            let dir = Vec3::new(a.cos() * (a * 0.3).sin(), a.sin() * (a * 0.3).sin(), (a * 0.3).cos()).normalize();
            strands.push((0..5).map(|j| dir * (radius + 0.05 * j as f32)).collect::<Vec<_>>());
        }
        let hair = Hair::from_strands(&strands, 0.01);
        let r = 0.6;
        let out = compute(&hair, &mesh, &bvh, Params { inner_radius: r, layer_thickness: Some(0.2) });
        for (i, p) in hair.points.iter().enumerate() {
            let n_expect = p.normalize();
            let d_expect = (p.length() - radius).max(0.0);
            let h_expect = r + (1.0 - r) * (d_expect / 0.2).min(1.0);
            let n = out.attributes.n_o[i];
            assert!(n.angle_between(n_expect) < 0.25 * std::f32::consts::PI / 64.0, "CP {i}: {n} vs {n_expect}");
            assert!((out.attributes.h_o[i] - h_expect).abs() < 2.5e-3, "CP {i}: {} vs {h_expect}", out.attributes.h_o[i]);
        }
        // Default thickness is the largest distance: the outermost CP gets h = 1.
        let out = compute(&hair, &mesh, &bvh, Params { inner_radius: r, layer_thickness: None });
        assert!((out.layer_thickness - 0.2).abs() < 2e-3);
        let h_max = out.attributes.h_o.iter().cloned().fold(0.0, f32::max);
        assert_eq!(h_max, 1.0);
    }

    #[test]
    fn points_inside_the_skin_sit_on_it() {
        let mesh = Mesh::sphere(1.0, 128, 64);
        let bvh = SkinBvh::new(&mesh);
        let d = Vec3::new(1.0, 2.0, 0.5).normalize();
        let hair = Hair::from_strands(&[vec![d * 0.9, d * 0.99, d * 0.99, d * 1.2]], 0.01);
        let out = compute(&hair, &mesh, &bvh, Params { inner_radius: 0.3, layer_thickness: None });
        assert_eq!(&out.attributes.h_o[..3], &[0.3, 0.3, 0.3]);
        assert_eq!(out.attributes.h_o[3], 1.0);
        assert!(out.attributes.n_o.iter().all(|n| n.angle_between(d) < 0.05), "{:?}", out.attributes.n_o);
    }
}
