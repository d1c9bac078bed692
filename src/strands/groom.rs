//! The built-in groom: strands grown from well-spread roots on any skin mesh, with length, curl
//! and gravity. Deterministic: every random choice is a hash of the seed and the strand index.
//!
//! Roots: the 2-D R2 low-discrepancy sequence (Roberts 2018, plastic-number increments), shifted
//! by the seed, mapped to the surface by area (the first coordinate picks a triangle through the
//! cumulative area, the rest of it and the second coordinate a uniform point in it).
//!
//! Growth: from the root along the skin normal tilted by `tilt` towards the comb direction
//! (projected on the tangent plane, jittered by up to 40 degrees); each step bends the direction by
//! `gravity` (per unit length, towards -z) and keeps the strand above a cone of 8 degrees over
//! the root's tangent plane, so it does not sink into locally convex skin; then a helical curl of
//! radius `curl_radius` x length, `curl_turns` turns, growing from zero at the root.

use super::Hair;
use crate::skin::Mesh;
use crate::sampling::splitmix;
use glam::Vec3;
use rayon::prelude::*;

/// Parameters of the built-in groom.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroomParams {
    pub strands: u32,
    /// CPs per strand, >= 2.
    pub cps_per_strand: u32,
    /// Mean strand length, world units.
    pub length: f32,
    /// Relative spread of lengths, uniform in [1 - v, 1 + v], v in [0,1).
    pub length_variation: f32,
    /// Angle between the root direction and the skin normal, radians.
    pub tilt: f32,
    /// Comb direction (projected on the skin's tangent plane at each root).
    pub comb: Vec3,
    /// Downward bending per unit length.
    pub gravity: f32,
    /// Curl radius as a fraction of the strand length.
    pub curl_radius: f32,
    /// Curl turns along the strand.
    pub curl_turns: f32,
    /// Width at the root and at the tip, world units.
    pub root_width: f32,
    pub tip_width: f32,
    pub seed: u64,
}


/// Uniform in [0,1) from (seed, stream, index).
fn uniform(seed: u64, stream: u64, index: u64) -> f32 {
    let h = splitmix(seed ^ splitmix(stream.wrapping_mul(0x2545_F491_4F6C_DD1D) ^ splitmix(index)));
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// Grows the groom on `mesh`.
pub fn grow(mesh: &Mesh, params: &GroomParams) -> Hair {
    let n_tris = mesh.triangles.len();
    let mut cdf = Vec::with_capacity(n_tris);
    let mut total = 0.0f64;
    for t in 0..n_tris {
        total += f64::from(mesh.area(t));
        cdf.push(total);
    }
    let cps = params.cps_per_strand.max(2) as usize;
    if total <= 0.0 {
        return Hair { starts: vec![0], ..Default::default() };
    }
    const A1: f64 = 0.754_877_666_246_692_8;
    const A2: f64 = 0.569_840_290_998_053_2;
    let shift = (f64::from(uniform(params.seed, 0, 0)), f64::from(uniform(params.seed, 0, 1)));
    // Every strand has `cps` CPs and depends on its index alone, so the strands grow in
    // parallel into their own slots (the same groom, bit for bit, as one after another).
    let n = params.strands as usize;
    let mut points = vec![Vec3::ZERO; n * cps];
    let mut widths = vec![0.0f32; n * cps];
    points.par_chunks_mut(cps).zip(widths.par_chunks_mut(cps)).enumerate().for_each(|(s, (points, widths))| {
        let s = s as u64;
        let u1 = (shift.0 + A1 * (s as f64 + 1.0)).fract();
        let u2 = (shift.1 + A2 * (s as f64 + 1.0)).fract() as f32;
        let target = u1 * total;
        let t = cdf.partition_point(|&c| c <= target).min(n_tris - 1);
        let lo = if t == 0 { 0.0 } else { cdf[t - 1] };
        let span = (cdf[t] - lo).max(f64::MIN_POSITIVE);
        let u1 = (((target - lo) / span) as f32).clamp(0.0, 1.0);
        let a = u1.sqrt();
        let bary = Vec3::new(1.0 - a, a * (1.0 - u2), a * u2);
        let root = mesh.point(t, bary);
        let normal = mesh.smooth_normal(t, bary);
        grow_strand(points, widths, root, normal, s, params);
    });
    let starts = (0..=n).map(|s| (s * cps) as u32).collect();
    Hair { points, widths, starts }
}

/// Strand `s` from `root` on skin of normal `n`, into `points` and `widths` (one per CP).
fn grow_strand(points: &mut [Vec3], widths: &mut [f32], root: Vec3, n: Vec3, s: u64, p: &GroomParams) {
    let cps = points.len();
    let r = |stream: u64| uniform(p.seed, stream, s);
    let (e1, e2) = n.any_orthonormal_pair();
    let comb = p.comb - p.comb.dot(n) * n;
    let comb = if comb.length() > 1e-3 { comb.normalize() } else { e1 };
    let jitter = (r(1) * 2.0 - 1.0) * 40f32.to_radians();
    let comb = (comb * jitter.cos() + n.cross(comb) * jitter.sin()).normalize_or(e2);
    let tilt = p.tilt + (r(2) - 0.5) * 0.3;
    let mut dir = (n * tilt.cos() + comb * tilt.sin()).normalize_or(n);
    let length = p.length * (1.0 + p.length_variation.clamp(0.0, 0.99) * (2.0 * r(3) - 1.0));
    let ds = length / (cps - 1) as f32;
    let phase0 = r(4) * std::f32::consts::TAU;
    let min_lift = 8f32.to_radians().sin();
    let mut base = root;
    (points[0], widths[0]) = (root, p.root_width);
    for j in 1..cps {
        let arc = ds * j as f32;
        dir = (dir + Vec3::NEG_Z * (p.gravity * ds)).normalize_or(dir);
        base += dir * ds;
        let height = (base - root).dot(n);
        if height < arc * min_lift {
            base += n * (arc * min_lift - height);
        }
        let side = dir.cross(n).normalize_or(e1);
        let up = side.cross(dir).normalize_or(e2);
        let frac = arc / length;
        let phase = phase0 + p.curl_turns * std::f32::consts::TAU * frac;
        let curl = p.curl_radius * length * frac * (side * phase.cos() + up * phase.sin());
        points[j] = base + curl;
        let f = j as f32 / (cps - 1) as f32;
        widths[j] = p.root_width + (p.tip_width - p.root_width) * f;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(strands: u32) -> GroomParams {
        GroomParams {
            strands,
            cps_per_strand: 8,
            length: 0.2,
            length_variation: 0.3,
            tilt: 0.6,
            comb: Vec3::NEG_Z,
            gravity: 1.0,
            curl_radius: 0.05,
            curl_turns: 1.5,
            root_width: 0.004,
            tip_width: 0.001,
            seed: 7,
        }
    }

    #[test]
    fn deterministic_for_a_seed_and_different_across_seeds() {
        let mesh = Mesh::torus(1.0, 0.35, 64, 32);
        let a = grow(&mesh, &params(500));
        let b = grow(&mesh, &params(500));
        assert_eq!(a, b);
        let c = grow(&mesh, &GroomParams { seed: 8, ..params(500) });
        assert_ne!(a, c);
        assert_eq!(a.n_strands(), 500);
        assert_eq!(a.n_points(), 500 * 8);
    }

    #[test]
    fn the_groom_does_not_depend_on_the_thread_count() {
        let mesh = Mesh::torus(1.0, 0.35, 64, 32);
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(|| grow(&mesh, &params(3000)));
        let three = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap().install(|| grow(&mesh, &params(3000)));
        assert_eq!(one, three);
        assert_eq!(one.n_strands(), 3000);
        assert_eq!(one.starts.len(), 3001);
        assert!(one.starts.windows(2).all(|w| w[1] - w[0] == 8));
    }

    #[test]
    fn roots_are_on_the_skin_and_well_spread() {
        let mesh = Mesh::torus(1.0, 0.35, 128, 64);
        let hair = grow(&mesh, &params(4000));
        // Count roots per cell of the (u, v) parameter grid weighted by area: every cell of an
        // 8 x 8 grid gets roots in proportion to its area within 25 %.
        let mut counts = [[0f32; 8]; 8];
        for s in 0..hair.n_strands() {
            let p = hair.strand(s)[0];
            let ring = Vec3::new(p.x, p.y, 0.0).normalize();
            assert!(((p - ring).length() - 0.35).abs() < 1e-3, "root {s} off the skin: {p}");
            let u = (p.y.atan2(p.x) / std::f32::consts::TAU + 0.5).clamp(0.0, 0.9999);
            let q = p - ring;
            let v = (q.z.atan2(q.dot(ring)) / std::f32::consts::TAU + 0.5).clamp(0.0, 0.9999);
            counts[(u * 8.0) as usize][(v * 8.0) as usize] += 1.0;
        }
        for (i, row) in counts.iter().enumerate() {
            for (j, &c) in row.iter().enumerate() {
                let v = std::f32::consts::TAU * ((j as f32 + 0.5) / 8.0 - 0.5);
                let expect = 4000.0 / 64.0 * (1.0 + 0.35 * v.cos());
                assert!((c - expect).abs() < 0.25 * expect, "cell ({i},{j}): {c} vs {expect}");
            }
        }
    }

    #[test]
    fn strands_have_the_requested_length_and_stay_finite() {
        let mesh = Mesh::torus(1.0, 0.35, 64, 32);
        let hair = grow(&mesh, &GroomParams { curl_radius: 0.0, ..params(200) });
        for s in 0..hair.n_strands() {
            let pts = hair.strand(s);
            assert!(pts.iter().all(|p| p.is_finite()));
            let len: f32 = pts.windows(2).map(|w| w[0].distance(w[1])).sum();
            // The lift constraint can lengthen a strand a little; never beyond the variation.
            assert!(len > 0.2 * 0.69 && len < 0.2 * 1.31 * 1.2, "strand {s}: {len}");
        }
    }
}
