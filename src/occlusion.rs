//! The virtual-sphere occlusion model (Neulander and van de Panne 1998, extended with an opaque
//! inner sphere in Neulander's "Quick Image-Based Lighting of Hair").
//!
//! A shading point sits at height `h_o` along the occlusion normal `n_o` inside a unit sphere of
//! homogeneous semitransparent material of density `rho` (per unit sphere radius). Its visibility
//! along a unit direction `l` is `exp(-rho * t)`, with `t` the distance from the point
//! `h_o * n_o` to the sphere along `l`. An optional opaque inner sphere of radius
//! `inner_radius` (the skin) blocks rays that start inside it or head inward and pass closer than
//! `inner_radius` to the centre.
//!
//! Everything here is a pure function of its arguments, total over f32: inputs are clamped to
//! their domain (`h_o` to [0,1], `rho` to [0, f32::MAX], `inner_radius` to [0,1]; NaN is treated
//! as 0) and vectors are normalised (a zero or non-finite vector counts as the zero vector), so the
//! results are always finite and in [0,1]. A zero `l` is treated as perpendicular to N_O.

use glam::Vec3;

/// The model's own parameters: the density and the inner (skin) sphere.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Params {
    /// Density rho, per virtual-sphere radius, >= 0.
    pub rho: f32,
    /// Inner (skin) sphere radius ratio r in [0,1); 0 for none.
    pub inner_radius: f32,
}

impl Params {
    /// The model prepared for a point at height `h_o` along `n_o`.
    pub fn occluder(&self, n_o: Vec3, h_o: f32) -> Occluder {
        Occluder::new(n_o, h_o, self.rho, self.inner_radius)
    }
}

/// The geometry of one query, after clamping: height and `b = h mu`.
#[derive(Clone, Copy, Debug)]
struct Query {
    h: f32,
    b: f32,
}

/// Normalised occlusion normal and clamped height: a zero occlusion normal leaves the point
/// without a direction, so it is taken at the centre. `max`/`min` (not `clamp`) turn NaN into 0.
#[inline]
fn normal_and_height(n_o: Vec3, h_o: f32) -> (Vec3, f32) {
    let n = n_o.normalize_or_zero();
    let h = if n == Vec3::ZERO { 0.0 } else { h_o.max(0.0).min(1.0) };
    (n, h)
}

/// `n` unit or zero, `l` unit or zero, `h` in [0,1].
#[inline]
fn query_unit(n: Vec3, h: f32, l: Vec3) -> Query {
    let mu = n.dot(l).max(-1.0).min(1.0);
    Query { h, b: h * mu }
}

#[inline]
fn query(n_o: Vec3, h_o: f32, l: Vec3) -> Query {
    let (n, h) = normal_and_height(n_o, h_o);
    query_unit(n, h, l.normalize_or_zero())
}

#[inline]
fn distance_to_unit_sphere(q: Query) -> f32 {
    // t solves t^2 + 2 b t - (1 - h^2) = 0, t = -b + sqrt(b^2 + 1 - h^2).
    // 1 - h^2 is formed as (1 - h)(1 + h), exact to an ulp even for h a hair below 1, and the
    // square root's argument is a sum of two non-negative terms, so it never cancels.
    let one_minus_h2 = (1.0 - q.h) * (1.0 + q.h);
    let root = (q.b * q.b + one_minus_h2).sqrt();
    if q.b <= 0.0 {
        root - q.b
    } else {
        // -b + root cancels when b ~ root (h mu near 1); multiply through by (b + root) instead.
        one_minus_h2 / (q.b + root)
    }
}

/// Distance from the point `h_o * n_o` to the unit sphere along the direction `l`:
/// `t = -h mu + sqrt(1 - h^2 (1 - mu^2))`, `mu = n_o . l`, computed without cancellation.
///
/// Units: radii of the virtual sphere. Domain: `h_o` in [0,1] (clamped), `n_o` and `l` any
/// non-zero vectors (normalised here). Range: [0, 2].
pub fn path_length(n_o: Vec3, h_o: f32, l: Vec3) -> f32 {
    distance_to_unit_sphere(query(n_o, h_o, l))
}

#[inline]
fn clamp_rho(rho: f32) -> f32 {
    rho.max(0.0).min(f32::MAX)
}

#[inline]
fn clamp_radius(r: f32) -> f32 {
    r.max(0.0).min(1.0)
}

/// The occlusion model of one shading point, prepared for many directions: the clamping and
/// normalisation of [`visibility`] done once. `Occluder::new(n, h, rho, r).visibility(l)` equals
/// `visibility(n, h, l, rho, r)` for unit `l`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Occluder {
    n: Vec3,
    h: f32,
    rho: f32,
    inner_radius: f32,
}

impl Occluder {
    pub fn new(n_o: Vec3, h_o: f32, rho: f32, inner_radius: f32) -> Self {
        let (n, h) = normal_and_height(n_o, h_o);
        Occluder { n, h, rho: clamp_rho(rho), inner_radius: clamp_radius(inner_radius) }
    }

    /// Visibility along `l`, which must be unit length (or zero: treated as perpendicular to N_O).
    #[inline]
    pub fn visibility(&self, l: Vec3) -> f32 {
        let q = query_unit(self.n, self.h, l);
        // Blocked by the inner sphere when the ray starts inside the skin, or heads inward
        // (b < 0) with its line passing closer than r to the centre: `h |n x l| < r`. The seed's
        // `h^2 (1 - mu^2) < r^2` alone is the line test (a ray pointing away from the skin never
        // meets it), and |n x l| rather than sqrt(1 - mu^2), which has no correct digits when mu
        // is near +-1, exactly where the silhouette test needs them. The cross product is formed
        // only where the test reads it.
        let r = self.inner_radius;
        if r > 0.0 && (q.h < r || (q.b < 0.0 && q.h * self.n.cross(l).length().min(1.0) < r)) {
            return 0.0;
        }
        // rho * t is at most f32::MAX * 2 = inf, never inf * 0 = NaN: t = 0 gives exactly 1.
        (-self.rho * distance_to_unit_sphere(q)).exp()
    }
}

/// Fractional visibility along `l` of a point at height `h_o` on the occlusion normal `n_o`:
/// `exp(-rho * path_length(n_o, h_o, l))`, or 0 when the ray meets the opaque inner sphere of
/// radius `inner_radius` (0 means no inner sphere).
///
/// Units: `rho` is optical density per virtual-sphere radius; `inner_radius` is the ratio of the
/// inner to the outer sphere. Domain: everything is clamped (see the module doc). Range: [0,1].
pub fn visibility(n_o: Vec3, h_o: f32, l: Vec3, rho: f32, inner_radius: f32) -> f32 {
    Occluder::new(n_o, h_o, rho, inner_radius).visibility(l.normalize_or_zero())
}

/// The model's visibility averaged over the whole sphere of directions: the unoccluded fraction
/// `(1/4pi) * integral over the sphere of visibility`, which by symmetry is
/// `(1/2) * integral_{mu_min}^{1} exp(-rho t(mu)) dmu`, with `mu_min = -sqrt(1 - r^2/h^2)` the
/// edge of the inner sphere's shadow (or -1 without one). 0 when `h_o < inner_radius`.
///
/// Computed in f64 by adaptive Simpson quadrature to an absolute error below 1e-9, with panel
/// breaks where the integrand bends (mu = 0 and the width `sqrt(1 - h^2)` of the knee near the
/// surface). Non-decreasing in `h_o` (a higher point has less material above it and, with a skin,
/// a narrower shadow cone) and non-increasing in `rho`; the tests check both.
pub fn mean_visibility(h_o: f32, rho: f32, inner_radius: f32) -> f32 {
    sphere_moments(h_o, rho, inner_radius, [0])[0].clamp(0.0, 1.0) as f32
}

/// The model's first moment of visibility about N_O: `(1/4pi) * integral V(w) (N_O . w) dw`
/// `= (1/2) * integral_{mu_min}^{1} mu exp(-rho t(mu)) dmu`, how much of the visibility leans
/// towards N_O (0 for a point at the centre, 1/4 for a point on a sphere of no density; the
/// traced counterpart is `bake::raytrace::Output::moment`). Same quadrature and domain as
/// [`mean_visibility`]. Range [0, 1/4]: the visibility never falls towards N_O, and the outward
/// half contributes at most `(1/2) integral_0^1 mu dmu`.
pub fn first_moment(h_o: f32, rho: f32, inner_radius: f32) -> f32 {
    sphere_moments(h_o, rho, inner_radius, [1])[0].clamp(0.0, 0.25) as f32
}

/// Both of the model's moments at once, `(mean_visibility, first_moment)`: one quadrature of
/// the pair, each component to the same 1e-9 as alone (the panels are split until both have
/// converged), for about the cost of the dearer of the two calls (the density fit's curves need
/// both at every height). Agrees with the two calls to within their tolerance (tested).
pub fn mean_and_first_moment(h_o: f32, rho: f32, inner_radius: f32) -> (f32, f32) {
    let [m0, m1] = sphere_moments(h_o, rho, inner_radius, [0, 1]);
    (m0.clamp(0.0, 1.0) as f32, m1.clamp(0.0, 0.25) as f32)
}

/// `(1/2) integral_{mu_min}^{1} mu^k exp(-rho t(mu)) dmu` for each k of `powers`, each 0 (the
/// mean) or 1 (the first moment; any other k counts as 1), in f64, one adaptive quadrature of
/// all of them.
fn sphere_moments<const N: usize>(h_o: f32, rho: f32, inner_radius: f32, powers: [u32; N]) -> [f64; N] {
    let h = f64::from(h_o.max(0.0).min(1.0));
    let rho = f64::from(clamp_rho(rho));
    let r = f64::from(clamp_radius(inner_radius));
    if r > 0.0 && h < r {
        return [0.0; N];
    }
    let mu_min = if r > 0.0 {
        let ratio = r / h;
        -((1.0 - ratio) * (1.0 + ratio)).max(0.0).sqrt()
    } else {
        -1.0
    };
    let one_minus_h2 = (1.0 - h) * (1.0 + h);
    let integrand = |mu: f64| -> [f64; N] {
        let b = h * mu;
        let root = (b * b + one_minus_h2).sqrt();
        let t = if b <= 0.0 { root - b } else { one_minus_h2 / (b + root) };
        let v = (-rho * t).exp();
        powers.map(|k| if k == 0 { v } else { mu * v })
    };
    let knee = one_minus_h2.sqrt();
    let mut breaks = vec![mu_min, 1.0, 0.0];
    for k in [1.0, 4.0, 16.0, 64.0] {
        breaks.push(k * knee);
        breaks.push(-k * knee);
    }
    breaks.retain(|&x| x >= mu_min && x <= 1.0);
    breaks.sort_by(f64::total_cmp);
    breaks.dedup();
    let mut total = [0.0; N];
    for pair in breaks.windows(2) {
        total = add(total, adaptive_simpson(&integrand, pair[0], pair[1], 1e-9, 40));
    }
    total.map(|t| 0.5 * t)
}

#[inline]
fn add<const N: usize>(a: [f64; N], b: [f64; N]) -> [f64; N] {
    std::array::from_fn(|k| a[k] + b[k])
}

/// Simpson's rule on a panel of width `6 sixth`, component by component:
/// `sixth (f_a + 4 f_m + f_b)`.
#[inline]
fn simpson<const N: usize>(sixth: f64, fa: [f64; N], fm: [f64; N], fb: [f64; N]) -> [f64; N] {
    std::array::from_fn(|k| sixth * (fa[k] + 4.0 * fm[k] + fb[k]))
}

/// Adaptive Simpson quadrature of `f` (N components at once) over [a, b] to absolute tolerance
/// `tol` in every component.
fn adaptive_simpson<const N: usize>(f: &impl Fn(f64) -> [f64; N], a: f64, b: f64, tol: f64, depth: u32) -> [f64; N] {
    if b <= a {
        return [0.0; N];
    }
    // Start from eight panels so that a narrow feature cannot hide between the first samples.
    let n = 8;
    let width = (b - a) / n as f64;
    (0..n)
        .map(|i| {
            let (x0, x1) = (a + width * i as f64, a + width * (i + 1) as f64);
            let (f0, fm, f1) = (f(x0), f(0.5 * (x0 + x1)), f(x1));
            let whole = simpson((x1 - x0) / 6.0, f0, fm, f1);
            simpson_step(f, x0, x1, f0, fm, f1, whole, tol / n as f64, depth)
        })
        .fold([0.0; N], add)
}

#[allow(clippy::too_many_arguments)]
fn simpson_step<const N: usize>(
    f: &impl Fn(f64) -> [f64; N],
    a: f64,
    b: f64,
    fa: [f64; N],
    fm: [f64; N],
    fb: [f64; N],
    whole: [f64; N],
    tol: f64,
    depth: u32,
) -> [f64; N] {
    let m = 0.5 * (a + b);
    let (lm, rm) = (0.5 * (a + m), 0.5 * (m + b));
    let (flm, frm) = (f(lm), f(rm));
    let left = simpson((m - a) / 6.0, fa, flm, fm);
    let right = simpson((b - m) / 6.0, fm, frm, fb);
    let delta: [f64; N] = std::array::from_fn(|k| left[k] + right[k] - whole[k]);
    if depth == 0 || delta.iter().all(|d| d.abs() <= 15.0 * tol) {
        return std::array::from_fn(|k| left[k] + right[k] + delta[k] / 15.0);
    }
    add(simpson_step(f, a, m, fa, flm, fm, left, 0.5 * tol, depth - 1), simpson_step(f, m, b, fm, frm, fb, right, 0.5 * tol, depth - 1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn point_at_centre_is_one_radius_from_the_surface_in_every_direction() {
        for l in [Vec3::X, Vec3::NEG_Y, Vec3::new(1.0, 2.0, 3.0)] {
            assert_eq!(path_length(Vec3::Z, 0.0, l), 1.0);
        }
    }

    #[test]
    fn point_on_the_surface_looking_out_sees_no_material() {
        assert_eq!(path_length(Vec3::Z, 1.0, Vec3::Z), 0.0);
        assert_eq!(visibility(Vec3::Z, 1.0, Vec3::Z, f32::INFINITY, 0.0), 1.0);
        assert_eq!(path_length(Vec3::Z, 1.0, Vec3::NEG_Z), 2.0);
    }

    #[test]
    fn outward_ray_from_the_skin_is_not_blocked() {
        // The regression the issue names: the line test alone would block this ray.
        let v = visibility(Vec3::Z, 0.5, Vec3::new(0.1, 0.0, 1.0), 1.0, 0.4);
        assert!(v > 0.0);
        let v = visibility(Vec3::Z, 0.5, Vec3::new(0.1, 0.0, -1.0), 1.0, 0.4);
        assert_eq!(v, 0.0);
    }

    #[test]
    fn mean_visibility_closed_forms() {
        // h = 0: every direction travels one radius.
        let rho = 2.5f32;
        assert!((mean_visibility(0.0, rho, 0.0) - (-rho).exp()).abs() < 1e-6);
        // h = 1, no skin: half the sphere is free, the other half sees t = -2 mu.
        let rho = 3.0f64;
        let expect = 0.5 + (1.0 - (-2.0 * rho).exp()) / (4.0 * rho);
        assert!((f64::from(mean_visibility(1.0, rho as f32, 0.0)) - expect).abs() < 1e-6);
        // rho = 0 with a skin: the unshadowed fraction of the sphere, (1 + sqrt(1 - r^2/h^2)) / 2.
        let (h, r) = (0.8f64, 0.5f64);
        let expect = 0.5 * (1.0 + (1.0 - r * r / (h * h)).sqrt());
        assert!((f64::from(mean_visibility(h as f32, 0.0, r as f32)) - expect).abs() < 1e-6);
    }

    #[test]
    fn first_moment_closed_forms() {
        // h = 0: the same path in every direction, so nothing leans anywhere.
        assert!(first_moment(0.0, 2.0, 0.0).abs() < 1e-7);
        // h = 1, no skin: (1/2)(1/2 + integral_{-1}^{0} mu exp(2 rho mu) dmu).
        let rho = 3.0f64;
        let a = 2.0 * rho;
        let inward = -1.0 / (a * a) + (-a).exp() * (1.0 / a + 1.0 / (a * a));
        let expect = 0.5 * (0.5 + inward);
        assert!((f64::from(first_moment(1.0, rho as f32, 0.0)) - expect).abs() < 1e-6);
        // rho = 0 with a skin: (1/4)(1 - mu_min^2) = r^2 / (4 h^2).
        let (h, r) = (0.8f64, 0.5f64);
        assert!((f64::from(first_moment(h as f32, 0.0, r as f32)) - r * r / (4.0 * h * h)).abs() < 1e-6);
        // Against a brute-force sum over directions of the visibility itself.
        let (h, rho, r) = (0.7f32, 2.0f32, 0.4f32);
        let n = 2_000_000usize;
        let brute: f64 = (0..n)
            .map(|i| {
                let mu = -1.0 + 2.0 * (i as f64 + 0.5) / n as f64;
                let l = Vec3::new((1.0 - mu * mu).sqrt() as f32, 0.0, mu as f32);
                mu * f64::from(visibility(Vec3::Z, h, l, rho, r))
            })
            .sum::<f64>()
            / n as f64;
        assert!((f64::from(first_moment(h, rho, r)) - brute).abs() < 1e-4, "{} {brute}", first_moment(h, rho, r));
    }

    #[test]
    fn the_paired_quadrature_agrees_with_the_two_alone() {
        // One quadrature of both moments refines until both converge: each within the 1e-9 of
        // the calls alone (plus the f32 rounding of both), over heights from the centre to the
        // surface, thin to dense spheres, with and without a skin.
        for rho in [0.0f32, 1.0 / 16.0, 2.0, 6.0, 64.0] {
            for r in [0.0f32, 0.4, 0.9] {
                for i in 0..=50 {
                    let h = i as f32 / 50.0;
                    let (mean, moment) = mean_and_first_moment(h, rho, r);
                    let (m0, m1) = (mean_visibility(h, rho, r), first_moment(h, rho, r));
                    let tol = |x: f32| 2e-9 + 2.0 * f32::EPSILON * x.abs();
                    assert!((mean - m0).abs() <= tol(m0), "rho {rho} r {r} h {h}: mean {mean} against {m0}");
                    assert!((moment - m1).abs() <= tol(m1), "rho {rho} r {r} h {h}: moment {moment} against {m1}");
                }
            }
        }
    }
}
