//! The HDR environment: a latitude-longitude radiance map, loaded from OpenEXR or Radiance
//! `.hdr` (`load`), or drawn by the built-in procedural sky (`sky`), and its prefiltered
//! diffuse and specular versions (`prefilter`), stored as cube maps (`cube`).
//!
//! Convention (world z up): row 0 is the zenith. Texel (x, y) of a W x H map is centred on
//! `theta = pi (y + 1/2) / H` from +z and `phi = 2 pi (x + 1/2) / W - pi - rotation` around z, the
//! direction `(sin theta cos phi, sin theta sin phi, cos theta)`; so the image's centre column
//! faces +x when `rotation` is 0. Radiance is linear RGB in the file's units.

pub mod cube;
pub mod lights;
pub mod load;
pub mod prefilter;
pub mod sky;

use glam::Vec3;
use std::f32::consts::{PI, TAU};

/// Calls `visit` with the index ranges (row-major, `y * width + x`, ascending and disjoint) of
/// the texels of a `width` x `height` lat-long layout rotated by `rotation` whose centres can lie
/// within the cone of directions `w` with `r.w > cos_cone` about unit `r`: a superset of them,
/// widened by a milliradian, a row each side and a texel each side of every row's span, so that
/// a kernel that vanishes outside the cone, summed over these ranges in order, gives the sum
/// over all texels term for term (the prefilter's and the planner's quadratures).
///
/// Row y (centre polar angle `theta_y`) meets the cone of half-angle `alpha` about
/// `(theta_r, phi_r)` within the azimuths `|phi - phi_r| <= d` with
/// `cos d = (cos alpha - cos theta_y cos theta_r) / (sin theta_y sin theta_r)`; rows with no
/// solution are skipped, rows where every azimuth is inside are visited whole.
pub fn cone_spans(width: usize, height: usize, rotation: f32, r: glam::DVec3, cos_cone: f64, mut visit: impl FnMut(std::ops::Range<usize>)) {
    use std::f64::consts::{PI, TAU};
    let (w, h) = (width, height);
    if w == 0 || h == 0 {
        return;
    }
    let alpha = cos_cone.clamp(-1.0, 1.0).acos() + 1e-3;
    if alpha >= PI {
        return visit(0..w * h);
    }
    let theta_r = r.z.clamp(-1.0, 1.0).acos();
    let (sin_r, cos_r) = theta_r.sin_cos();
    let phi_r = r.y.atan2(r.x);
    let row_of = |theta: f64| theta / PI * h as f64 - 0.5;
    let y_lo = (row_of(theta_r - alpha).floor() as i64 - 1).max(0) as usize;
    let y_hi = (row_of(theta_r + alpha).ceil() as i64 + 1).clamp(0, h as i64 - 1) as usize;
    // The cone centre's column, in [-0.5, w - 0.5), as `LatLong::texel_direction` places them.
    let x_c = ((phi_r + PI + f64::from(rotation)) / TAU).rem_euclid(1.0) * w as f64 - 0.5;
    let w_i = w as i64;
    for y in y_lo..=y_hi {
        let row = y * w;
        let (sin_y, cos_y) = (PI * (y as f64 + 0.5) / h as f64).sin_cos();
        let denominator = sin_y * sin_r;
        let cos_half = if denominator > 1e-12 { (alpha.cos() - cos_y * cos_r) / denominator } else { -1.0 };
        if cos_half > 1.0 {
            continue;
        }
        let half = if cos_half <= -1.0 { w as f64 } else { cos_half.acos() * w as f64 / TAU + 1.0 };
        let (lo, hi) = ((x_c - half).floor() as i64, (x_c + half).ceil() as i64);
        if hi - lo + 1 >= w_i {
            visit(row..row + w);
        } else if lo < 0 {
            visit(row..row + hi as usize + 1);
            visit(row + (lo + w_i) as usize..row + w);
        } else if hi >= w_i {
            visit(row..row + (hi - w_i) as usize + 1);
            visit(row + lo as usize..row + w);
        } else {
            visit(row + lo as usize..row + hi as usize + 1);
        }
    }
}

/// A lat-long radiance map.
#[derive(Clone, Debug, PartialEq)]
pub struct LatLong {
    pub width: usize,
    pub height: usize,
    /// Row-major, row 0 at the zenith.
    pub texels: Vec<Vec3>,
    /// Rotation of the map about +z, radians (positive turns the lighting counter-clockwise).
    pub rotation: f32,
}

impl LatLong {
    /// A map filled with one radiance.
    pub fn constant(width: usize, height: usize, radiance: Vec3) -> Self {
        LatLong { width, height, texels: vec![radiance; width * height], rotation: 0.0 }
    }

    /// A map whose texels are `f(direction of the texel centre)`.
    pub fn from_fn(width: usize, height: usize, f: impl Fn(Vec3) -> Vec3) -> Self {
        let mut map = LatLong::constant(width, height, Vec3::ZERO);
        for y in 0..height {
            for x in 0..width {
                map.texels[y * width + x] = f(map.texel_direction(x, y));
            }
        }
        map
    }

    /// Unit direction at the centre of texel (x, y).
    pub fn texel_direction(&self, x: usize, y: usize) -> Vec3 {
        let theta = PI * (y as f32 + 0.5) / self.height as f32;
        let phi = TAU * (x as f32 + 0.5) / self.width as f32 - PI - self.rotation;
        let (st, ct) = theta.sin_cos();
        Vec3::new(st * phi.cos(), st * phi.sin(), ct)
    }

    /// Solid angle of a texel in row y, steradians: `(2 pi / W) (cos theta_top - cos theta_bottom)`.
    pub fn texel_solid_angle(&self, y: usize) -> f32 {
        let t0 = PI * y as f32 / self.height as f32;
        let t1 = PI * (y + 1) as f32 / self.height as f32;
        TAU / self.width as f32 * (t0.cos() - t1.cos())
    }

    /// Bilinear radiance along `dir` (any non-zero vector; a zero vector looks up the zenith).
    /// Wraps around in phi and clamps at the poles. Angles come from [`fast_atan2`], whose error
    /// (< 1e-5 rad) is far below a texel of any map we filter (> 1e-3 rad).
    #[inline]
    pub fn lookup(&self, dir: Vec3) -> Vec3 {
        let d = if dir == Vec3::ZERO || !dir.is_finite() { Vec3::Z } else { dir };
        // sqrt, not hypot: the inputs are bounded, and libm's hypot costs as much as the rest.
        let theta = fast_atan2((d.x * d.x + d.y * d.y).sqrt(), d.z);
        let phi = fast_atan2(d.y, d.x) + self.rotation;
        let (w, h) = (self.width as f32, self.height as f32);
        // Everything below is made non-negative before truncating, so `as` (one instruction)
        // acts as floor (a libm call on baseline x86-64).
        let turns = (phi + PI) * (1.0 / TAU);
        let mut turns = turns - (turns as i32) as f32;
        if turns < 0.0 {
            turns += 1.0;
        }
        let mut fx = turns * w - 0.5;
        if fx < 0.0 {
            fx += w;
        }
        let fy = (theta * (h / PI) - 0.5).clamp(0.0, h - 1.0);
        let (x0, y0) = ((fx as usize) as f32, (fy as usize) as f32);
        let (tx, ty) = (fx - x0, fy - y0);
        let xa = (x0 as usize).min(self.width - 1);
        let xb = if xa + 1 >= self.width { 0 } else { xa + 1 };
        let ya = y0 as usize;
        let yb = (ya + 1).min(self.height - 1);
        let row_a = &self.texels[ya * self.width..(ya + 1) * self.width];
        let row_b = &self.texels[yb * self.width..(yb + 1) * self.width];
        let top = row_a[xa].lerp(row_a[xb], tx);
        let bottom = row_b[xa].lerp(row_b[xb], tx);
        top.lerp(bottom, ty)
    }

    /// Mean radiance weighted by solid angle (the irradiance of a constant map with this value).
    pub fn mean(&self) -> Vec3 {
        let mut sum = glam::DVec3::ZERO;
        let mut total = 0.0f64;
        for y in 0..self.height {
            let w = f64::from(self.texel_solid_angle(y));
            for x in 0..self.width {
                sum += self.texels[y * self.width + x].as_dvec3() * w;
            }
            total += w * self.width as f64;
        }
        (sum / total).as_vec3()
    }
}

/// The Rec. 709 luminance weights of linear RGB.
pub const LUMINANCE_WEIGHTS: [f64; 3] = [0.2126, 0.7152, 0.0722];

/// Rec. 709 luminance of linear RGB radiance, in f32 (the weights rounded to f32).
pub fn luminance(c: Vec3) -> f32 {
    let [r, g, b] = LUMINANCE_WEIGHTS;
    r as f32 * c.x + g as f32 * c.y + b as f32 * c.z
}

/// The same luminance in f64, for statistics summed over many pixels (`measure`), of the first
/// three channels of an RGBA pixel.
pub fn luminance_f64(c: [f32; 4]) -> f64 {
    let [r, g, b] = LUMINANCE_WEIGHTS;
    r * f64::from(c[0]) + g * f64::from(c[1]) + b * f64::from(c[2])
}

/// atan2(y, x) in (-pi, pi] by octant reduction and a degree-11 odd minimax polynomial for
/// atan on [0,1]; absolute error below 1e-5 rad (tested against `f32::atan2`). 0 for (0, 0).
#[inline]
pub fn fast_atan2(y: f32, x: f32) -> f32 {
    let (ax, ay) = (x.abs(), y.abs());
    let (lo, hi) = (ax.min(ay), ax.max(ay));
    let a = if hi > 0.0 { lo / hi } else { 0.0 };
    let s = a * a;
    let mut r = a
        * (0.999_977_26
            + s * (-0.332_623_47 + s * (0.193_543_46 + s * (-0.116_432_87 + s * (0.052_653_32 + s * -0.011_721_2)))));
    if ay > ax {
        r = std::f32::consts::FRAC_PI_2 - r;
    }
    if x < 0.0 {
        r = PI - r;
    }
    if y < 0.0 { -r } else { r }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cone_spans_hold_every_texel_in_the_cone_and_few_more() {
        let dirs: Vec<Vec3> = crate::sampling::fibonacci_directions(200).into_iter().chain([Vec3::Z, -Vec3::Z, Vec3::new(0.0, 1e-5, -1.0).normalize()]).collect();
        for (w, h, rotation) in [(64, 32, 0.0f32), (37, 19, 1.3), (8, 4, -2.9), (1, 1, 0.0)] {
            let mut map = LatLong::constant(w, h, Vec3::ONE);
            map.rotation = rotation;
            for &r in &dirs {
                for cos_cone in [-1.0f64, -0.3, 0.0, 0.5, 0.9, 0.999] {
                    let mut seen = vec![false; w * h];
                    let mut last = 0;
                    crate::environment::cone_spans(w, h, rotation, r.as_dvec3(), cos_cone, |range| {
                        assert!(range.start >= last && range.end <= w * h && range.start < range.end, "ranges ascend, disjoint, inside");
                        last = range.end;
                        range.for_each(|i| seen[i] = true);
                    });
                    let (mut inside, mut visited) = (0, 0);
                    for y in 0..h {
                        for x in 0..w {
                            let c = f64::from(map.texel_direction(x, y).dot(r));
                            if c > cos_cone {
                                inside += 1;
                                assert!(seen[y * w + x], "{w}x{h} rot {rotation}: texel ({x}, {y}) at cos {c} inside the cone {cos_cone} about {r} was left out");
                            }
                            visited += usize::from(seen[y * w + x]);
                        }
                    }
                    // Not the whole map for a narrow cone on a fine map: it culls.
                    if w >= 64 && cos_cone >= 0.9 {
                        assert!(visited < w * h / 4, "{visited} of {} visited for {inside} inside", w * h);
                    }
                }
            }
        }
    }

    #[test]
    fn fast_atan2_is_within_1e5_of_atan2() {
        let mut worst = 0.0f32;
        for i in 0..2000 {
            for j in 0..50 {
                let a = std::f32::consts::TAU * i as f32 / 2000.0;
                let r = 1e-3 + j as f32 * 0.5;
                let (y, x) = (r * a.sin(), r * a.cos());
                let e = (fast_atan2(y, x) - y.atan2(x)).abs();
                // Across the branch cut both are right up to 2 pi.
                let e = e.min((e - TAU).abs());
                worst = worst.max(e);
            }
        }
        assert!(worst < 1e-5, "worst error {worst}");
        assert_eq!(fast_atan2(0.0, 0.0), 0.0);
        assert!((fast_atan2(0.0, -1.0) - PI).abs() < 1e-6);
    }

    #[test]
    fn texel_directions_round_trip_through_lookup() {
        let mut map = LatLong::from_fn(16, 8, |d| d);
        map.rotation = 0.0;
        for y in 0..8 {
            for x in 0..16 {
                let d = map.texel_direction(x, y);
                assert!(map.lookup(d).distance(map.texels[y * 16 + x]) < 1e-5, "{x} {y}");
            }
        }
        map.rotation = 0.7;
        let rotated = LatLong { rotation: 0.7, ..LatLong::from_fn(16, 8, |d| d) };
        let d = rotated.texel_direction(3, 2);
        assert!(rotated.lookup(d).distance(rotated.texels[2 * 16 + 3]) < 1e-5);
    }

    #[test]
    fn solid_angles_cover_the_sphere() {
        let map = LatLong::constant(32, 16, Vec3::ONE);
        let total: f32 = (0..16).map(|y| map.texel_solid_angle(y) * 32.0).sum();
        assert!((total - 4.0 * PI).abs() < 1e-4);
        assert!(map.mean().distance(Vec3::ONE) < 1e-6);
    }

    #[test]
    fn centre_column_faces_plus_x() {
        let map = LatLong::constant(64, 32, Vec3::ONE);
        let d = map.texel_direction(32, 16);
        assert!(d.x > 0.99, "{d}");
    }
}
