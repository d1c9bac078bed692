//! Kajiya-Kay hair shading against the prefiltered environment, each lookup weighted by the
//! virtual-sphere visibility (Neulander, "Quick Image-Based Lighting of Hair").
//!
//! Kajiya and Kay (1989) fold the Lambertian and Phong responses of a thin cylinder, summed over
//! its normals orthogonal to the tangent T, into functions of T alone. With occlusion that varies
//! with direction this folding is no longer possible, so the sum is kept explicit over K shading
//! normals `n_k = cos(a_k) u + sin(a_k) w`, `a_k = phase + 2 pi k / K`, where `u` is the normal
//! facing the viewer, `w = T x u` and `phase` a per-strand rotation of the set (the renderer
//! draws it from a hash of the strand index, so that a sharp highlight falling between two of
//! the K directions shows on some strands instead of vanishing from all of them):
//!
//! - diffuse: `c_d (1/K) sum_k V(n_k) D(n_k)`. Without occlusion this is a K-point quadrature
//!   of `(c_d / pi^2) * integral L(w) sin(T, w) dw`, Kajiya-Kay's diffuse term normalised so that
//!   a white furnace returns `c_d` (averaging `D`, the cosine-filtered environment, over the circle
//!   of normals integrates `max(0, n.w)` over the circle, which is `2 sin(T, w)`); it converges as
//!   K grows and is exact for any K in a constant environment.
//! - specular: `c_s (1/K) sum_k V(r_k) S(r_k)` over K directions `r_k` on Kajiya-Kay's cone of
//!   mirror directions: `r_k = -(V.T) T + |V_perp| (cos(a_k) u + sin(a_k) w)`, the
//!   reflections of the view vector V about the normals orthogonal to T. `S` is the
//!   Phong-filtered environment, so this is the environment seen through the cone-shaped
//!   Kajiya-Kay highlight, normalised so that a white furnace returns `c_s`.
//!
//! `V(d) = occlusion::visibility(N_O, h_O, d, rho, r)` is evaluated once per lookup, at the lobe's
//! centre. Skin is Lambertian, `c_skin D(n) V(n)` with its own occlusion normal `n` at height `r`;
//! calibrated, `c_skin P(b) V_skin` with its traced visibility, through the lobe of a slab of fur
//! about its traced bent normal b (`prefiltering`, `bake::calibrate::SkinCalibration`).
//!
//! The renderer asks a `Shader` for the colour of every tessellated hair point and skin vertex:
//! `Prefiltering` is the seed's method above, `reference::Reference` its measuring stick (Monte
//! Carlo against the full environment).

pub mod lights;
pub mod prefiltering;
pub mod reference;
pub mod shadow_map;

pub use prefiltering::Prefiltering;

use crate::environment::prefilter::Prefiltered;
use crate::occlusion::{self, visibility};
use glam::Vec3;

/// A tessellated hair point to shade, with where it sits on its strand.
#[derive(Clone, Copy, Debug)]
pub struct HairSample {
    pub position: Vec3,
    /// Unit tangent of the strand, unit direction towards the eye, N_O and h_O at the point.
    pub tangent: Vec3,
    pub view: Vec3,
    pub n_o: Vec3,
    pub h_o: f32,
    /// The strand, and the global index of the CP that starts the point's span.
    pub strand: usize,
    pub span_start: usize,
    /// Index of the tessellated point along its strand (a seed for stochastic shaders).
    pub vertex: usize,
    /// Strand width at the point, world units.
    pub width: f32,
}

impl HairSample {
    /// The point as Kajiya-Kay shades it, with the set of shading normals turned by `phase`.
    pub fn point(&self, phase: f32) -> HairPoint {
        HairPoint { tangent: self.tangent, view: self.view, n_o: self.n_o, h_o: self.h_o, phase }
    }
}

/// What colours hair points and skin vertices: the seed's prefiltered method (`Prefiltering`), or
/// a reference integrator (`reference::Reference`). Called from worker threads.
pub trait Shader: Sync {
    fn hair(&self, sample: &HairSample) -> Vec3;
    /// Skin vertex `index` at `position` with unit normal `normal`.
    fn skin(&self, index: usize, position: Vec3, normal: Vec3) -> Vec3;
}

/// Hair reflectance and the number of shading normals.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Material {
    /// Diffuse colour c_d (furnace albedo of the diffuse term).
    pub diffuse: Vec3,
    /// Specular colour c_s (furnace albedo of the specular term).
    pub specular: Vec3,
    /// K, the number of shading normals (and of specular lookups), >= 1.
    pub normals: u32,
}

/// One hair shading point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HairPoint {
    /// Unit tangent of the strand.
    pub tangent: Vec3,
    /// Unit direction from the point towards the eye.
    pub view: Vec3,
    pub n_o: Vec3,
    pub h_o: f32,
    /// Rotation of the set of shading normals about the tangent, radians.
    pub phase: f32,
}

/// The two terms of a hair sample, linear RGB radiance.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct HairRadiance {
    pub diffuse: Vec3,
    pub specular: Vec3,
}

impl HairRadiance {
    pub fn total(&self) -> Vec3 {
        self.diffuse + self.specular
    }
}

/// Shades one hair point (see the module doc for the formula).
pub fn shade_hair(env: &Prefiltered, material: &Material, occlusion: &occlusion::Params, p: &HairPoint) -> HairRadiance {
    let t = p.tangent.normalize_or(Vec3::Z);
    let v = p.view.normalize_or(Vec3::Z);
    let v_t = v.dot(t);
    let v_perp = v - v_t * t;
    let v_perp_len = v_perp.length();
    // u: the shading normal facing the viewer; any normal when looking along the strand.
    let u = if v_perp_len > 1e-6 { v_perp / v_perp_len } else { t.any_orthonormal_vector() };
    let w = t.cross(u);
    let k = material.normals.max(1);
    let step = std::f32::consts::TAU / k as f32;
    // The K angles by rotation: (c, s) advances by the step's (cos, sin) each normal, one sincos
    // for the set instead of one per normal (the drift over 256 steps stays below 1e-5).
    let (mut s, mut c) = p.phase.sin_cos();
    let (step_s, step_c) = step.sin_cos();
    let occluder = occlusion.occluder(p.n_o, p.h_o);
    let mut diffuse = Vec3::ZERO;
    let mut specular = Vec3::ZERO;
    // A zero specular colour (or one the planner turned off) skips the specular lookups.
    let want_specular = material.specular != Vec3::ZERO;
    for _ in 0..k {
        let n = c * u + s * w;
        (c, s) = (c * step_c - s * step_s, s * step_c + c * step_s);
        let vis = occluder.visibility(n);
        if vis > 0.0 {
            diffuse += vis * env.diffuse(n);
        }
        if want_specular {
            // Unit: -v_t t and v_perp_len n are orthogonal with v_t^2 + v_perp_len^2 = 1.
            let r = -v_t * t + v_perp_len * n;
            let vis = occluder.visibility(r);
            if vis > 0.0 {
                specular += vis * env.specular(r);
            }
        }
    }
    let inv_k = 1.0 / k as f32;
    HairRadiance { diffuse: material.diffuse * diffuse * inv_k, specular: material.specular * specular * inv_k }
}

/// Shades the skin at a point with unit normal `n`: `albedo D(n) V`, V its visibility (the
/// calibrated one, or `skin_visibility`).
pub fn shade_skin(env: &Prefiltered, albedo: Vec3, visibility: f32, n: Vec3) -> Vec3 {
    albedo * env.diffuse(n) * visibility
}

/// The model's visibility of the skin at unit normal `n`: the point on the inner sphere
/// (h_O = r) with N_O = n, seen along n, `exp(-rho (1 - r))`.
pub fn skin_visibility(occlusion: &occlusion::Params, n: Vec3) -> f32 {
    visibility(n, occlusion.inner_radius, n, occlusion.rho, occlusion.inner_radius)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::environment::LatLong;
    use crate::environment::prefilter::{Params, prefilter};

    fn white_furnace() -> Prefiltered {
        prefilter(&LatLong::constant(32, 16, Vec3::ONE), Params { diffuse_size: 4, specular_size: 4, exponent: 20.0 })
    }

    #[test]
    fn white_furnace_matches_the_analytic_kajiya_kay_integral() {
        // The analytic integral of Kajiya-Kay's diffuse term sin(T, L) over the sphere is pi^2;
        // computed here by brute force in f64, independently of the shading code.
        let n = 2000;
        let mut integral = 0.0f64;
        for i in 0..n {
            let theta = std::f64::consts::PI * (i as f64 + 0.5) / n as f64;
            // sin(T, L) = sin(theta) for T = z; dw = sin(theta) dtheta dphi.
            integral += theta.sin() * theta.sin() * std::f64::consts::PI / n as f64 * std::f64::consts::TAU;
        }
        assert!((integral - std::f64::consts::PI.powi(2)).abs() < 1e-5);
        let env = white_furnace();
        let albedo = Vec3::new(0.6, 0.4, 0.2);
        let material = Material { diffuse: albedo, specular: Vec3::ZERO, normals: 8 };
        let occlusion = occlusion::Params { rho: 0.0, inner_radius: 0.0 };
        for (t, v) in [(Vec3::Z, Vec3::X), (Vec3::X, Vec3::new(0.3, 0.4, 0.5)), (Vec3::Y, Vec3::Y)] {
            let p = HairPoint { tangent: t, view: v, n_o: Vec3::Z, h_o: 0.5, phase: 0.3 };
            let got = shade_hair(&env, &material, &occlusion, &p).diffuse;
            let expect = albedo.as_dvec3() * integral / std::f64::consts::PI.powi(2);
            assert!((got.as_dvec3() - expect).length() < 1e-5, "{got} vs {expect}");
        }
    }

    #[test]
    fn white_furnace_specular_returns_its_colour_for_any_k() {
        let env = white_furnace();
        let occlusion = occlusion::Params { rho: 0.0, inner_radius: 0.0 };
        for k in [1, 2, 3, 8, 16] {
            let material = Material { diffuse: Vec3::ZERO, specular: Vec3::splat(0.3), normals: k };
            let p = HairPoint { tangent: Vec3::X, view: Vec3::new(0.2, 0.5, 0.8), n_o: Vec3::Z, h_o: 0.1, phase: 1.0 };
            let got = shade_hair(&env, &material, &occlusion, &p).specular;
            assert!(got.distance(Vec3::splat(0.3)) < 1e-5, "K = {k}: {got}");
        }
    }

    #[test]
    fn occlusion_darkens_and_the_inner_sphere_darkens_more() {
        let env = white_furnace();
        let material = Material { diffuse: Vec3::ONE, specular: Vec3::ONE, normals: 8 };
        let p = HairPoint { tangent: Vec3::X, view: Vec3::Y, n_o: Vec3::Z, h_o: 0.5, phase: 0.3 };
        let open = shade_hair(&env, &material, &occlusion::Params { rho: 0.0, inner_radius: 0.0 }, &p).total();
        let dense = shade_hair(&env, &material, &occlusion::Params { rho: 2.0, inner_radius: 0.0 }, &p).total();
        let skin = shade_hair(&env, &material, &occlusion::Params { rho: 2.0, inner_radius: 0.4 }, &p).total();
        assert!(open.x > dense.x && dense.x > skin.x && skin.x > 0.0, "{open} {dense} {skin}");
    }

    #[test]
    fn looking_along_the_strand_stays_finite() {
        let env = white_furnace();
        let material = Material { diffuse: Vec3::ONE, specular: Vec3::ONE, normals: 4 };
        let p = HairPoint { tangent: Vec3::Z, view: Vec3::Z, n_o: Vec3::ZERO, h_o: f32::NAN, phase: 0.0 };
        let c = shade_hair(&env, &material, &occlusion::Params { rho: 1.0, inner_radius: 0.2 }, &p).total();
        assert!(c.is_finite(), "{c}");
    }
}
