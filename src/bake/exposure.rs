//! Exposure: how open each CP is to the sky through a coarse voxel grid of the strands, the
//! skin source's per-CP ranking of the unoccluded fraction (`calibrate` maps it to the traced
//! fraction).
//!
//! The nearest-skin source knows a CP's distance to the skin and nothing of the strands above
//! it. Two CPs at the same height differ when one lies on top of the fur and the other under it,
//! and the camera sees the top one; a map from the height alone gives both the mean and leaves
//! the visible fur too dark (12 % at 60,000 strands under the sky without its sun, `bench
//! split`). The exposure tells them apart for a few hundredths of a second:
//!
//! - **Density.** The strands' segments are deposited into a grid of `CELLS` voxels along the
//!   groom's longest side (at most `CELLS + 1` per side, whatever the groom): a segment of length
//!   l and width w adds the extinction `sigma = -ln(1 - alpha) (pi/4) w l / V` (per unit length;
//!   alpha the strand opacity, V the voxel volume; pi/4 w l is a segment's mean projected area
//!   over random directions), so that `exp(-integral sigma ds)` estimates the transmittance of a
//!   ray through the strands as if they were spread evenly over each voxel.
//! - **Exposure at the grid's corners.** At every corner next to a CP, the mean transmittance
//!   `E = (1/K) sum_k exp(-tau(d_k))` over `DIRECTIONS` cosine-distributed directions d_k about
//!   the mean skin normal of the CPs around it (the skin below is taken as blocking the other
//!   hemisphere), each marched from one voxel away (a CP's own strand does not shade it) to the
//!   grid's edge in half-voxel steps. E is in [0, 1].
//! - **At a CP**, the trilinear interpolation of E over its voxel's corners.
//!
//! The exposure is a proxy, not a visibility: its scale depends on the voxel size and on how
//! uneven the strands are inside a voxel. Only its order matters; the calibration table turns
//! it into the traced fraction. Deterministic (no sampling; sums in a fixed order).

use super::calibrate::cosine_directions;
use crate::strands::Hair;
use glam::{Quat, Vec3};
use rayon::prelude::*;

/// Voxels along the groom's longest side.
pub const CELLS: usize = 48;
/// Directions marched from each corner.
pub const DIRECTIONS: u32 = 8;
/// Optical depth past which a march stops (transmittance below 5e-5).
const OPAQUE: f32 = 10.0;

/// The strands' extinction per voxel.
pub struct DensityGrid {
    lo: Vec3,
    cell: f32,
    n: [usize; 3],
    /// Extinction per unit length, x fastest.
    sigma: Vec<f32>,
}

impl DensityGrid {
    /// The grid over `hair`'s bounds, `cells` voxels along the longest side; `None` for a
    /// groom without points or without extent.
    pub fn new(hair: &Hair, cells: usize, opacity: f32) -> Option<DensityGrid> {
        let (lo, hi) = hair.bounds()?;
        let extent = hi - lo;
        let cell = extent.max_element() / cells.max(1) as f32;
        if !(cell > 0.0 && cell.is_finite()) {
            return None;
        }
        let side = |e: f32| ((e / cell) as usize + 1).min(cells + 1);
        let n = [side(extent.x), side(extent.y), side(extent.z)];
        let mut grid = DensityGrid { lo, cell, n, sigma: vec![0.0; n[0] * n[1] * n[2]] };
        let alpha = opacity.clamp(0.0, 0.999);
        let k = -(1.0 - alpha).ln() * std::f32::consts::FRAC_PI_4 / (cell * cell * cell);
        for s in 0..hair.n_strands() {
            let r = hair.range(s);
            for i in r.start..r.end.saturating_sub(1) {
                let (a, b) = (hair.points[i], hair.points[i + 1]);
                let len = a.distance(b);
                let w = 0.5 * (hair.widths[i] + hair.widths[i + 1]);
                // Split into pieces of at most half a voxel, each deposited where its middle is.
                let m = ((len / (0.5 * cell)).ceil() as usize).clamp(1, 4 * cells);
                let per = k * w * len / m as f32;
                if !per.is_finite() {
                    continue;
                }
                for j in 0..m {
                    if let Some(v) = grid.voxel(a.lerp(b, (j as f32 + 0.5) / m as f32)) {
                        grid.sigma[v] += per;
                    }
                }
            }
        }
        Some(grid)
    }

    fn voxel(&self, p: Vec3) -> Option<usize> {
        let q = (p - self.lo) / self.cell;
        if !(q.min_element() >= 0.0) {
            return None;
        }
        let (x, y, z) = (q.x as usize, q.y as usize, q.z as usize);
        (x < self.n[0] && y < self.n[1] && z < self.n[2]).then(|| (z * self.n[1] + y) * self.n[0] + x)
    }

    /// The optical depth from `p` along unit `d`, from one voxel away to the grid's edge.
    pub fn optical_depth(&self, p: Vec3, d: Vec3) -> f32 {
        let step = 0.5 * self.cell;
        let mut t = self.cell;
        let mut tau = 0.0;
        while let Some(v) = self.voxel(p + d * t) {
            tau += self.sigma[v] * step;
            if tau > OPAQUE {
                break;
            }
            t += step;
        }
        tau
    }
}

/// Each CP's exposure in [0, 1] (see the module doc), from `normals` (its skin normal, indexed
/// like `hair.points`). All ones for a groom the grid cannot cover.
pub fn exposure(hair: &Hair, normals: &[Vec3], opacity: f32) -> Vec<f32> {
    let Some(grid) = DensityGrid::new(hair, CELLS, opacity) else {
        return vec![1.0; hair.n_points()];
    };
    let corners = [grid.n[0] + 1, grid.n[1] + 1, grid.n[2] + 1];
    let corner = |x: usize, y: usize, z: usize| (z * corners[1] + y) * corners[0] + x;
    let base = |p: Vec3| {
        let q = ((p - grid.lo) / grid.cell).max(Vec3::ZERO);
        let i = q.floor().as_uvec3();
        let (x, y, z) = ((i.x as usize).min(grid.n[0] - 1), (i.y as usize).min(grid.n[1] - 1), (i.z as usize).min(grid.n[2] - 1));
        ((x, y, z), (q - Vec3::new(x as f32, y as f32, z as f32)).clamp(Vec3::ZERO, Vec3::ONE))
    };
    // The summed skin normals of the CPs around each corner.
    let mut normal_sum = vec![Vec3::ZERO; corners[0] * corners[1] * corners[2]];
    for (&p, &n) in hair.points.iter().zip(normals) {
        let ((x, y, z), _) = base(p);
        for (dx, dy, dz) in CORNER_OFFSETS {
            normal_sum[corner(x + dx, y + dy, z + dz)] += n;
        }
    }
    let directions = cosine_directions(DIRECTIONS);
    let field: Vec<f32> = normal_sum
        .par_iter()
        .enumerate()
        .map(|(c, &sum)| {
            let Some(n) = sum.try_normalize() else { return 1.0 };
            let (x, y, z) = (c % corners[0], (c / corners[0]) % corners[1], c / (corners[0] * corners[1]));
            let at = grid.lo + grid.cell * Vec3::new(x as f32, y as f32, z as f32);
            let frame = Quat::from_rotation_arc(Vec3::Z, n);
            directions.iter().map(|&d| (-grid.optical_depth(at, frame * d)).exp()).sum::<f32>() / directions.len() as f32
        })
        .collect();
    hair.points
        .par_iter()
        .map(|&p| {
            let ((x, y, z), f) = base(p);
            let mut e = 0.0;
            for (dx, dy, dz) in CORNER_OFFSETS {
                let w = (if dx == 1 { f.x } else { 1.0 - f.x }) * (if dy == 1 { f.y } else { 1.0 - f.y }) * (if dz == 1 { f.z } else { 1.0 - f.z });
                e += w * field[corner(x + dx, y + dy, z + dz)];
            }
            e.clamp(0.0, 1.0)
        })
        .collect()
}

const CORNER_OFFSETS: [(usize, usize, usize); 8] = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1, 0), (0, 0, 1), (1, 0, 1), (0, 1, 1), (1, 1, 1)];

#[cfg(test)]
mod tests {
    use super::*;

    fn strand(x: f32, y: f32, h: f32) -> Vec<Vec3> {
        (0..8).map(|k| Vec3::new(x, y, h * k as f32 / 7.0)).collect()
    }

    #[test]
    fn optical_depth_of_an_even_slab_matches_its_extinction() {
        // Vertical strands on a lattice of spacing 1/31 over a unit square, 1 high, width 0.01,
        // opacity 0.5: the mean extinction is -ln(0.5) (pi/4) w (strand length per unit
        // volume, 31^2). The lattice does not divide the voxels evenly, so rays are averaged
        // over the slab's middle.
        let mut strands = Vec::new();
        for i in 0..=31 {
            for j in 0..=31 {
                strands.push(strand(i as f32 / 31.0, j as f32 / 31.0, 1.0));
            }
        }
        let hair = Hair::from_strands(&strands, 0.01);
        let grid = DensityGrid::new(&hair, 10, 0.5).unwrap();
        let sigma = 2f32.ln() * std::f32::consts::FRAC_PI_4 * 0.01 * 31.0 * 31.0;
        let mut mean = 0.0;
        for a in 0..10 {
            for b in 0..10 {
                // Along x from 0 (plus one voxel) to the grid's edge at 1.1.
                let (y, z) = (0.2 + 0.06 * a as f32, 0.2 + 0.06 * b as f32);
                mean += grid.optical_depth(Vec3::new(0.0, y, z), Vec3::X) / 100.0;
            }
        }
        let expected = sigma * (grid.n[0] as f32 * grid.cell - grid.cell);
        assert!((mean / expected - 1.0).abs() < 0.1, "tau {mean} vs {expected}");
    }

    #[test]
    fn exposure_falls_with_depth_and_is_one_above_empty_space() {
        // A slab of fur: the CPs at the top see more sky than those at the bottom.
        let mut strands = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                strands.push(strand(0.025 * i as f32, 0.025 * j as f32, 0.5));
            }
        }
        let hair = Hair::from_strands(&strands, 0.01);
        let normals = vec![Vec3::Z; hair.n_points()];
        let e = exposure(&hair, &normals, 0.5);
        let centre = 20 * 40 + 20;
        let r = hair.range(centre);
        let (bottom, top) = (e[r.start], e[r.end - 1]);
        assert!(e.iter().all(|v| (0.0..=1.0).contains(v)));
        assert!(top > bottom + 0.3, "top {top} bottom {bottom}");
        // A strand lying flat with nothing above it: marched from a voxel away, it barely
        // shades itself.
        let flat: Vec<Vec3> = (0..8).map(|k| Vec3::new(k as f32 / 7.0, 0.0, 0.0)).collect();
        let lone = Hair::from_strands(&[flat], 0.01);
        let e = exposure(&lone, &vec![Vec3::Z; lone.n_points()], 0.5);
        assert!(e.iter().all(|&v| v > 0.9), "{e:?}");
    }

    #[test]
    fn degenerate_grooms_are_fully_exposed() {
        assert!(exposure(&Hair::from_strands(&[], 0.01), &[], 0.5).is_empty());
        let point = Hair::from_strands(&[vec![Vec3::ONE; 4]], 0.01);
        assert_eq!(exposure(&point, &[Vec3::Z; 4], 0.5), vec![1.0; 4]);
        // NaN normals do not leak: the corner falls back to fully exposed.
        let hair = Hair::from_strands(&[strand(0.0, 0.0, 1.0)], 0.01);
        let e = exposure(&hair, &vec![Vec3::NAN; hair.n_points()], 1.0);
        assert!(e.iter().all(|v| v.is_finite()));
    }
}
