//! A deep shadow map of the strands (Lokovic and Veach 2000) for one light: the transmittance
//! towards the light as a function of depth, stored per texel of a grid across the light, looked
//! up in constant time instead of tracing a ray through every strand.
//!
//! The light is a direction `l` (at infinity), so the map is orthographic: a point `p` projects to
//! `(u, v) = (p.a, p.b)` for `(a, b)` orthonormal to `l`, at depth `z = -p.l` (growing away from the
//! light). Each segment of each strand (the chord between two CPs, the capsule of radius half the
//! larger width that the traced rays cross, `accel::Capsule`) is cut into pieces at most half a
//! texel long across the light, and each piece deposits at its middle's texel and depth the mean
//! number of crossings it adds for a ray through that texel (its share of the capsule's
//! projected area `w |chord x l| + pi w^2 / 4`, over the texel's area) times the strand opacity
//! `alpha`. Per texel the deposits are sorted by depth and summed into the optical depth
//! `tau(z)`, the sum of what lies nearer the light than `z`.
//!
//! The transmittance at a point is `exp(-tau)`, `tau` interpolated bilinearly between the four
//! nearest texels at the point's depth. Over a texel, the strands a ray meets are a Poisson draw
//! of mean `lambda` (their positions unrelated to the ray's), so the ray's mean transmittance
//! `E[(1 - alpha)^N] = exp(-alpha lambda)`: the same mean as one traced ray per point of the
//! texel (`bake::transmittance`), without its noise, and blurred to the texel. A point's own
//! strand is not skipped (its share of a texel is small) but the lookup starts `bias` nearer
//! the light (a strand width for hair, as the traced ray's `tmin`).
//!
//! Memory: one `(depth, tau)` pair per piece and one offset per texel (counted beforehand by
//! `estimate_bytes`); the pieces of a segment are at most `4 resolution`. The skin is not in the map: it is opaque and traced
//! (`shading::lights::Shadows`).

use crate::strands::Hair;
use glam::{Vec2, Vec3};
use rayon::prelude::*;

/// Texels across the larger side of the strands' extent seen from the light, the default.
pub const RESOLUTION: u32 = 512;

/// Pieces one map may hold (20 bytes each while it is built, 8 after): the planner lowers the
/// resolution of a map that would hold more (`plan::shadows`), or traces rays.
pub const MAX_PIECES: u64 = 1 << 24;

/// Strands whose pieces `DeepShadowMap::size` counts, at most.
pub const SIZE_SAMPLE: usize = 4096;

/// Transmittance towards one light through the strands, tabulated.
pub struct DeepShadowMap {
    grid: Grid,
    /// Per texel (x fastest), the start of its entries; one more at the end.
    offsets: Vec<usize>,
    /// Per texel, its deposits by increasing depth: the depth and the optical depth up to and
    /// including the deposit.
    entries: Vec<(f32, f32)>,
}

/// The map's texels across the light.
#[derive(Clone, Copy)]
struct Grid {
    a: Vec3,
    b: Vec3,
    l: Vec3,
    lo: Vec2,
    inv_texel: f32,
    nx: usize,
    ny: usize,
}

impl Grid {
    /// The texels over `hair`'s extent across unit `l` (padded by the largest width),
    /// `resolution` along its larger side; none (`nx = ny = 0`) for a groom without extent.
    fn new(hair: &Hair, l: Vec3, resolution: u32) -> Grid {
        let pad = hair.widths.iter().fold(0.0f32, |m, &w| if w.is_finite() { m.max(w) } else { m });
        Self::over(&hair.points, pad, l, resolution)
    }

    /// The texels over the extent of `points` across unit `l`, padded by `pad`.
    fn over(points: &[Vec3], pad: f32, l: Vec3, resolution: u32) -> Grid {
        let (a, b) = l.any_orthonormal_pair();
        let none = Grid { a, b, l, lo: Vec2::ZERO, inv_texel: 0.0, nx: 0, ny: 0 };
        let Some((lo, hi)) = points.iter().filter(|p| p.is_finite()).fold(None, |acc: Option<(Vec2, Vec2)>, &p| {
            let q = Vec2::new(p.dot(a), p.dot(b));
            Some(acc.map_or((q, q), |(lo, hi)| (lo.min(q), hi.max(q))))
        }) else {
            return none;
        };
        let (lo, hi) = (lo - Vec2::splat(pad), hi + Vec2::splat(pad));
        let resolution = resolution.max(1) as usize;
        let texel = (hi - lo).max_element() / resolution as f32;
        if !(texel > 0.0 && texel.is_finite()) {
            return none;
        }
        let inv_texel = 1.0 / texel;
        let side = |e: f32| ((e * inv_texel) as usize + 1).min(resolution + 1);
        Grid { a, b, l, lo, inv_texel, nx: side(hi.x - lo.x), ny: side(hi.y - lo.y) }
    }

    fn across(&self, p: Vec3) -> Vec2 {
        Vec2::new(p.dot(self.a), p.dot(self.b))
    }

    /// Every piece of every segment of the strands `strands` of `hair` (module doc), strands
    /// of opacity `alpha`.
    fn for_each_piece(&self, hair: &Hair, strands: impl Iterator<Item = usize>, alpha: f32, mut f: impl FnMut(Piece)) {
        if self.nx == 0 {
            return;
        }
        let per_area = alpha.clamp(0.0, 1.0) * self.inv_texel * self.inv_texel;
        let most = 4 * self.nx.max(self.ny);
        for s in strands {
            let r = hair.range(s);
            for i in r.start..r.end.saturating_sub(1) {
                let (p, q) = (hair.points[i], hair.points[i + 1]);
                let w = hair.widths[i].max(hair.widths[i + 1]);
                let (pu, qu) = (self.across(p), self.across(q));
                let long = pu.distance(qu);
                let area = w * long + std::f32::consts::FRAC_PI_4 * w * w;
                if !(area.is_finite() && p.is_finite() && q.is_finite()) {
                    continue;
                }
                let m = ((long * self.inv_texel * 2.0).ceil() as usize).clamp(1, most);
                let tau = per_area * area / m as f32;
                for j in 0..m {
                    let t = (j as f32 + 0.5) / m as f32;
                    let c = (pu.lerp(qu, t) - self.lo) * self.inv_texel;
                    let (x, y) = (c.x as usize, c.y as usize);
                    if c.x >= 0.0 && c.y >= 0.0 && x < self.nx && y < self.ny {
                        f(Piece { texel: (y * self.nx + x) as u32, z: -p.lerp(q, t).dot(self.l), tau });
                    }
                }
            }
        }
    }
}

/// Where the skin cannot shadow a point from a light: a conservative map of the depth of the
/// skin nearest the light, so that the ray against the skin is traced only where it might meet
/// it (with the same answer everywhere else).
///
/// A ray from `p` towards the light within its cone (half-angle `alpha`) that has drifted a
/// distance `delta` across the light is at depth at most `z(p) - delta cot(alpha)`. It cannot
/// meet the skin if every part of the skin lies deeper than that wherever it passes: with
/// `near(t)` the least depth of the skin over texel `t` (each triangle's plane at the texel's
/// nearest corner, never less than its nearest vertex), `p` is clear when `z(p)` is less than
/// `min_t near(t) + cot(alpha) texel max(0, cheb(t, t_p) - 1)` (`cheb` the chessboard distance
/// in texels, less one for where `p` and the skin lie in their texels: never more than the true
/// drift). That lower envelope of cones is found in two chamfer passes.
pub struct SkinFront {
    grid: Grid,
    /// Per texel, the bound above (infinite where no skin is in reach).
    nearest: Vec<f32>,
    /// The skin's least depth, and `cot(alpha)` (the depth a ray gains per unit of drift).
    least: f32,
    steep: f32,
    /// Rounding margin, world units.
    margin: f32,
}

impl SkinFront {
    /// Texels across the skin's extent.
    pub const RESOLUTION: u32 = 256;

    /// The map of `skin` towards unit `l`, rays within the cone of half-angle `alpha` radians
    /// about it.
    pub fn new(skin: &crate::skin::Mesh, l: Vec3, alpha: f32) -> SkinFront {
        let l = l.normalize_or(Vec3::Z);
        let depth = |p: Vec3| -p.dot(l);
        let least = skin.positions.iter().filter(|p| p.is_finite()).fold(f32::INFINITY, |m, &p| m.min(depth(p)));
        let extent = skin.positions.iter().filter(|p| p.is_finite()).fold(0.0f32, |m, p| m.max(p.abs().max_element()));
        let margin = 1e-5 * extent.max(1e-6);
        // The cone a little wider than `alpha`, for the rounding of the directions drawn in it;
        // past 1.5 rad no drift bound is kept (slope 0: only points nearer the light than all of
        // the skin are cleared).
        let wide = alpha.max(0.0) * 1.01 + 1e-5;
        let steep = if wide < 1.5 { 1.0 / wide.tan() } else { 0.0 };
        let grid = Grid::over(&skin.positions, 0.0, l, Self::RESOLUTION);
        let mut nearest = vec![f32::INFINITY; grid.nx * grid.ny];
        if grid.nx > 0 {
            for t in &skin.triangles {
                let v = t.map(|i| skin.positions[i as usize]);
                if !v.iter().all(|p| p.is_finite()) {
                    continue;
                }
                // In texel units across, the depth over the triangle's plane z = z0 + g.(q - q0).
                let q = v.map(|p| (grid.across(p) - grid.lo) * grid.inv_texel);
                let z = v.map(depth);
                let pad = Vec2::splat(margin * grid.inv_texel);
                let (lo, hi) = (q[0].min(q[1]).min(q[2]) - pad, q[0].max(q[1]).max(q[2]) + pad);
                let lowest = z[0].min(z[1]).min(z[2]);
                // The plane's gradient in f64, where the triangle is not nearly edge on (there
                // its least vertex stands for it): a gradient from a determinant of rounding
                // errors could put the plane above the triangle.
                let (e1, e2) = ((q[1] - q[0]).as_dvec2(), (q[2] - q[0]).as_dvec2());
                let (d1, d2) = (f64::from(z[1]) - f64::from(z[0]), f64::from(z[2]) - f64::from(z[0]));
                let det = e1.perp_dot(e2);
                let slope = (det.abs() > 1e-3 * e1.length() * e2.length()).then(|| glam::DVec2::new(d1 * e2.y - d2 * e1.y, d2 * e1.x - d1 * e2.x) / det);
                let (x0, y0) = (lo.x.max(0.0) as usize, lo.y.max(0.0) as usize);
                let (x1, y1) = ((hi.x.max(0.0) as usize).min(grid.nx - 1), (hi.y.max(0.0) as usize).min(grid.ny - 1));
                for y in y0..=y1 {
                    for x in x0..=x1 {
                        // The plane at the texel's corner it falls towards.
                        let at = slope.map_or(lowest, |g| {
                            let corner = glam::DVec2::new(if g.x > 0.0 { x as f64 } else { x as f64 + 1.0 }, if g.y > 0.0 { y as f64 } else { y as f64 + 1.0 });
                            ((f64::from(z[0]) + g.dot(corner - q[0].as_dvec2())) as f32 - margin).max(lowest)
                        });
                        let n = &mut nearest[y * grid.nx + x];
                        *n = n.min(at);
                    }
                }
            }
            // The lower envelope of cones of slope `steep` per texel of chessboard distance:
            // forward and backward chamfer passes over the eight neighbours.
            let w = steep / grid.inv_texel;
            let (nx, ny) = (grid.nx, grid.ny);
            for y in 0..ny {
                for x in 0..nx {
                    let mut m = nearest[y * nx + x];
                    if x > 0 {
                        m = m.min(nearest[y * nx + x - 1] + w);
                    }
                    if y > 0 {
                        for k in x.saturating_sub(1)..=(x + 1).min(nx - 1) {
                            m = m.min(nearest[(y - 1) * nx + k] + w);
                        }
                    }
                    nearest[y * nx + x] = m;
                }
            }
            for y in (0..ny).rev() {
                for x in (0..nx).rev() {
                    let mut m = nearest[y * nx + x];
                    if x + 1 < nx {
                        m = m.min(nearest[y * nx + x + 1] + w);
                    }
                    if y + 1 < ny {
                        for k in x.saturating_sub(1)..=(x + 1).min(nx - 1) {
                            m = m.min(nearest[(y + 1) * nx + k] + w);
                        }
                    }
                    nearest[y * nx + x] = m;
                }
            }
            // Less one texel of drift: the least over each texel's neighbours.
            let envelope = nearest.clone();
            for y in 0..ny {
                for x in 0..nx {
                    let mut m = f32::INFINITY;
                    for j in y.saturating_sub(1)..=(y + 1).min(ny - 1) {
                        for k in x.saturating_sub(1)..=(x + 1).min(nx - 1) {
                            m = m.min(envelope[j * nx + k]);
                        }
                    }
                    nearest[y * nx + x] = m;
                }
            }
        }
        SkinFront { grid, nearest, least, steep, margin }
    }

    /// Whether no ray from `p` within the cone can meet the skin (`false`: trace it).
    pub fn clear(&self, p: Vec3) -> bool {
        let g = &self.grid;
        let c = (g.across(p) - g.lo) * g.inv_texel;
        let z = -p.dot(g.l);
        if !(c.is_finite() && z.is_finite()) || g.nx == 0 {
            return false;
        }
        if z < self.least - self.margin {
            // Nearer the light than all of the skin.
            return true;
        }
        let size = Vec2::new(g.nx as f32, g.ny as f32);
        if c.x < 0.0 || c.y < 0.0 || c.x >= size.x || c.y >= size.y {
            // Outside the skin's extent: the drift to reach it, at the least.
            let outside = (Vec2::ZERO.max(-c).max(c - size)).max_element() / g.inv_texel;
            return z < self.least + (outside * self.steep).min(f32::MAX) - self.margin;
        }
        z < self.nearest[c.y as usize * g.nx + c.x as usize] - self.margin
    }

    /// The bytes it holds.
    pub fn bytes(&self) -> u64 {
        self.nearest.len() as u64 * 4
    }
}

/// One piece of a segment: its texel, depth and deposit.
#[derive(Clone, Copy)]
struct Piece {
    texel: u32,
    z: f32,
    tau: f32,
}

impl DeepShadowMap {
    /// The map of `hair` (strands of opacity `alpha`) towards the unit direction `l`,
    /// `resolution` texels (at least 1) across the larger side of its extent across `l`.
    pub fn new(hair: &Hair, l: Vec3, alpha: f32, resolution: u32) -> DeepShadowMap {
        let grid = Grid::new(hair, l.normalize_or(Vec3::Z), resolution);
        // The pieces of runs of strands in parallel, kept in strand order (the same map for any
        // number of threads).
        let n = hair.n_strands();
        let run = 1024;
        let runs: Vec<Vec<Piece>> = (0..n.div_ceil(run))
            .into_par_iter()
            .map(|k| {
                let mut pieces = Vec::new();
                grid.for_each_piece(hair, k * run..((k + 1) * run).min(n), alpha, |piece| pieces.push(piece));
                pieces
            })
            .collect();
        // Counting sort by texel, then each row's texels' entries by depth, summed.
        let mut offsets = vec![0usize; grid.nx * grid.ny + 1];
        for piece in runs.iter().flatten() {
            offsets[piece.texel as usize + 1] += 1;
        }
        for k in 1..offsets.len() {
            offsets[k] += offsets[k - 1];
        }
        let mut next = offsets.clone();
        let mut entries = vec![(0.0f32, 0.0f32); *offsets.last().unwrap_or(&0)];
        for piece in runs.iter().flatten() {
            let k = &mut next[piece.texel as usize];
            entries[*k] = (piece.z, piece.tau);
            *k += 1;
        }
        drop(runs);
        let mut rows = Vec::with_capacity(grid.ny);
        let mut rest = entries.as_mut_slice();
        for y in 0..grid.ny {
            let (row, tail) = rest.split_at_mut(offsets[(y + 1) * grid.nx] - offsets[y * grid.nx]);
            rows.push((y, row));
            rest = tail;
        }
        rows.into_par_iter().for_each(|(y, row)| {
            let start = offsets[y * grid.nx];
            for t in y * grid.nx..(y + 1) * grid.nx {
                let column = &mut row[offsets[t] - start..offsets[t + 1] - start];
                column.sort_unstable_by(|x, y| x.0.total_cmp(&y.0));
                let mut sum = 0.0f32;
                for e in column {
                    sum += e.1;
                    e.1 = sum;
                }
            }
        });
        DeepShadowMap { grid, offsets, entries }
    }

    /// The bytes it holds.
    pub fn bytes(&self) -> u64 {
        (self.offsets.len() * 8 + self.entries.len() * 8) as u64
    }

    /// `bytes` of the map `new` would build, counted without building it.
    pub fn estimate_bytes(hair: &Hair, l: Vec3, resolution: u32) -> u64 {
        let (texels, pieces) = Self::size(hair, l, resolution);
        (texels + 1) * 8 + pieces * 8
    }

    /// The texels and pieces of the map `new` would build (what its cost and size grow with),
    /// without building it: the pieces counted exactly on a groom of up to `SIZE_SAMPLE`
    /// strands, else on every k-th strand and scaled.
    pub fn size(hair: &Hair, l: Vec3, resolution: u32) -> (u64, u64) {
        let grid = Grid::new(hair, l.normalize_or(Vec3::Z), resolution);
        let n = hair.n_strands();
        let step = n.div_ceil(SIZE_SAMPLE).max(1);
        let mut pieces = 0u64;
        grid.for_each_piece(hair, (0..n).step_by(step), 1.0, |_| pieces += 1);
        let counted = n.div_ceil(step).max(1);
        ((grid.nx * grid.ny) as u64, (pieces as f64 * n as f64 / counted as f64).round() as u64)
    }

    /// The optical depth of the strands between `p` and the light, from `bias` nearer the light
    /// than `p` (texels interpolated bilinearly; 0 outside the map).
    pub fn optical_depth(&self, p: Vec3, bias: f32) -> f32 {
        let g = &self.grid;
        if g.nx == 0 {
            return 0.0;
        }
        let c = ((g.across(p) - g.lo) * g.inv_texel - Vec2::splat(0.5)).clamp(Vec2::splat(-2.0), Vec2::new(g.nx as f32 + 1.0, g.ny as f32 + 1.0));
        let z = -p.dot(g.l) - bias;
        let (x0, y0) = (c.x.floor(), c.y.floor());
        let (fx, fy) = (c.x - x0, c.y - y0);
        if !(fx.is_finite() && fy.is_finite() && z.is_finite()) {
            return 0.0;
        }
        let mut tau = 0.0;
        for (dx, dy, w) in [(0, 0, (1.0 - fx) * (1.0 - fy)), (1, 0, fx * (1.0 - fy)), (0, 1, (1.0 - fx) * fy), (1, 1, fx * fy)] {
            let (x, y) = (x0 as i64 + dx, y0 as i64 + dy);
            if w > 0.0 && x >= 0 && y >= 0 && (x as usize) < g.nx && (y as usize) < g.ny {
                tau += w * self.column_depth(y as usize * g.nx + x as usize, z);
            }
        }
        tau
    }

    /// The transmittance `exp(-optical_depth(p, bias))` towards the light.
    pub fn transmittance(&self, p: Vec3, bias: f32) -> f32 {
        (-self.optical_depth(p, bias)).exp()
    }

    /// What texel `t` holds nearer the light than depth `z`.
    fn column_depth(&self, t: usize, z: f32) -> f32 {
        let column = &self.entries[self.offsets[t]..self.offsets[t + 1]];
        let k = column.partition_point(|e| e.0 < z);
        if k == 0 { 0.0 } else { column[k - 1].1 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::accel::HairBvh;
    use crate::bake::transmittance::{self, Ray};
    use crate::sampling::{splitmix, uniforms};

    /// `n` straight strands of 8 CPs and `width`, their roots uniform over the square
    /// [-1, 1]^2 at z = 0, leaning by up to `lean` in x and y, `height` tall.
    fn felt(n: usize, width: f32, height: f32, lean: f32) -> Hair {
        let strands: Vec<Vec<Vec3>> = (0..n)
            .map(|s| {
                let r = uniforms(splitmix(s as u64), 0);
                let q = uniforms(splitmix(s as u64 ^ 77), 1);
                let root = Vec3::new(2.0 * r[0] - 1.0, 2.0 * r[1] - 1.0, 0.0);
                let tip = root + Vec3::new(lean * (2.0 * q[0] - 1.0), lean * (2.0 * q[1] - 1.0), height);
                (0..8).map(|k| root.lerp(tip, k as f32 / 7.0)).collect()
            })
            .collect();
        Hair::from_strands(&strands, width)
    }

    #[test]
    fn an_empty_groom_and_points_beyond_it_see_the_light() {
        let map = DeepShadowMap::new(&Hair::from_strands(&[], 0.01), Vec3::Z, 0.85, 64);
        assert_eq!(map.transmittance(Vec3::ZERO, 0.0), 1.0);
        let hair = felt(200, 0.01, 0.5, 0.2);
        let map = DeepShadowMap::new(&hair, Vec3::Z, 0.85, 64);
        // Above all strands, and far to the side.
        assert_eq!(map.transmittance(Vec3::new(0.1, 0.2, 0.6), 0.0), 1.0);
        assert_eq!(map.transmittance(Vec3::new(9.0, 0.0, -1.0), 0.0), 1.0);
        // NaN in, light out, never NaN.
        assert!(map.transmittance(Vec3::NAN, 0.0) == 1.0);
    }

    #[test]
    fn transmittance_falls_with_depth_into_the_strands() {
        let hair = felt(3000, 0.01, 0.5, 0.3);
        let map = DeepShadowMap::new(&hair, Vec3::new(0.2, 0.1, 1.0), 0.85, 64);
        let mut last = 1.0;
        for k in 0..=10 {
            let t = map.transmittance(Vec3::new(0.05, -0.1, 0.55 - 0.06 * k as f32), 0.0);
            assert!(t <= last + 1e-6 && (0.0..=1.0).contains(&t), "{t} after {last}");
            last = t;
        }
        assert!(last < 0.5, "under the felt: {last}");
    }

    #[test]
    fn its_mean_is_the_mean_of_traced_rays() {
        // Under a felt of random strands (a few crossings deep), the map's transmittance at
        // points on a plane is, on average, what rays traced through the capsules give
        // (`bake::transmittance`, the lights' traced shadows), for a light straight above and
        // one 40 degrees off, at three depths and two resolutions.
        let hair = felt(4000, 0.008, 0.6, 0.4);
        let bvh = HairBvh::new(&hair);
        for l in [Vec3::Z, Vec3::new(0.64, 0.0, 0.77).normalize()] {
            for resolution in [32, 128] {
                let map = DeepShadowMap::new(&hair, l, 0.85, resolution);
                for depth in [0.45f32, 0.3, 0.1] {
                    let (mut mapped, mut traced) = (0.0f64, 0.0f64);
                    let n = 4000;
                    for k in 0..n {
                        let r = uniforms(splitmix(k as u64 ^ 0xfe17), 0);
                        // Points well inside the felt, so that their rays leave through its top.
                        let p = Vec3::new(0.8 * (r[0] - 0.5), 0.8 * (r[1] - 0.5), depth);
                        mapped += f64::from(map.transmittance(p, 0.0));
                        let ray = Ray { origin: p, dir: l, tmin: 0.0, tmax: f32::INFINITY };
                        traced += f64::from(transmittance::through_hair(&bvh, ray, 0.85, |_, _| false).0);
                    }
                    let (mapped, traced) = (mapped / n as f64, traced / n as f64);
                    eprintln!("l {l}, {resolution} texels, depth {depth}: map {mapped:.4}, traced {traced:.4}");
                    assert!((mapped - traced).abs() < 0.03 + 0.05 * traced, "l {l}, {resolution} texels, depth {depth}: map {mapped} vs traced {traced}");
                }
            }
        }
    }

    #[test]
    fn a_single_strand_blocks_its_share_of_a_texel() {
        // One strand across the light at z = 1, width 0.02; a texel of 0.1 sees it over a fifth
        // of its area: tau = 0.85 x 0.2 where the strand lies in the middle of the texel's row.
        let hair = Hair::from_strands(&[vec![Vec3::new(-1.0, 0.0, 1.0), Vec3::new(1.0, 0.0, 1.0)]], 0.02);
        let map = DeepShadowMap::new(&hair, Vec3::Z, 0.85, 20);
        let tau = map.optical_depth(Vec3::new(0.3, 0.0, 0.0), 0.0);
        // The bilinear weights split it between the rows either side of y = 0 (0.1 x 0.1 texels,
        // 0.02 x 2.02 of strand across 21 texels): the total over a column is what matters.
        let column: f32 = (-20..=20).map(|k| map.optical_depth(Vec3::new(0.3, 0.01 * k as f32, 0.0), 0.0) * 0.01).sum();
        let expected = 0.85 * 0.02;
        assert!((column - expected).abs() < 0.05 * expected, "{column} vs {expected} (tau {tau})");
        // Nothing above the strand.
        assert_eq!(map.optical_depth(Vec3::new(0.3, 0.0, 1.5), 0.0), 0.0);
    }

    #[test]
    fn the_skin_front_clears_only_points_whose_rays_miss_the_skin() {
        // Around and inside a torus, lights narrow and wide: wherever the front says clear, every
        // ray of the cone misses the skin (the skin ray it skips would have said so); and it
        // clears most points above the lit side under a narrow one.
        let skin = crate::skin::Mesh::torus(1.0, 0.4, 48, 24);
        let bvh = crate::accel::SkinBvh::new(&skin);
        for (l, alpha_deg) in [(Vec3::new(0.2, -0.3, 0.93), 0.3f32), (Vec3::new(-0.8, 0.1, 0.3), 7.0)] {
            let l = l.normalize();
            let front = SkinFront::new(&skin, l, alpha_deg.to_radians());
            let (mut cleared, mut lit_side, mut lit_cleared) = (0, 0, 0);
            for k in 0..20000u64 {
                let r = uniforms(splitmix(k ^ 0x5eed), 0);
                let q = uniforms(splitmix(k ^ 0xface), 1);
                let p = Vec3::new(3.2 * r[0] - 1.6, 3.2 * r[1] - 1.6, 1.4 * q[0] - 0.7);
                let clear = front.clear(p);
                if clear {
                    cleared += 1;
                    for j in 0..8 {
                        let u = uniforms(splitmix(k), 2 + j);
                        let d = crate::shading::lights::in_cone(l, alpha_deg.to_radians().cos(), u[0], u[1]);
                        assert!(!bvh.blocks_from(p, d, 1e-4), "cleared {p} but its ray {d} meets the skin");
                    }
                }
                // Points just above the surface facing the light.
                let i = (k as usize * 7919) % skin.positions.len();
                let (v, n) = (skin.positions[i], skin.normals[i]);
                if n.dot(l) > 0.5 {
                    lit_side += 1;
                    lit_cleared += usize::from(front.clear(v + 0.1 * n));
                }
            }
            eprintln!("light {l}, {alpha_deg} deg: {cleared} of 20000 cleared, {lit_cleared} of {lit_side} above the lit side");
            assert!(cleared > 1000, "{cleared}");
            // A narrow light (a sun) clears most of the fur over the side facing it.
            if alpha_deg < 1.0 {
                assert!(lit_cleared * 10 > lit_side * 7, "{lit_cleared} of {lit_side} above the lit side");
            }
        }
    }

    #[test]
    fn its_size_is_its_estimate() {
        let hair = felt(500, 0.01, 0.5, 0.3);
        for resolution in [1, 16, 256] {
            let l = Vec3::new(0.3, -0.2, 0.9);
            let map = DeepShadowMap::new(&hair, l, 0.85, resolution);
            assert_eq!(map.bytes(), DeepShadowMap::estimate_bytes(&hair, l, resolution), "{resolution}");
        }
        // Past `SIZE_SAMPLE` strands, counted on a sample: within a few per cent.
        let hair = felt(3 * SIZE_SAMPLE + 17, 0.01, 0.5, 0.3);
        let l = Vec3::new(0.3, -0.2, 0.9);
        let (built, estimated) = (DeepShadowMap::new(&hair, l, 0.85, 128).bytes(), DeepShadowMap::estimate_bytes(&hair, l, 128));
        assert!((estimated as f64 / built as f64 - 1.0).abs() < 0.03, "{estimated} vs {built}");
    }
}
