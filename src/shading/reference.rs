//! The measuring stick: the same camera, strands and rasteriser as `render`, but every shading
//! sample integrates Kajiya-Kay against the full-resolution environment by Monte Carlo, with no
//! virtual sphere, no prefiltering and no discrete shading normals.
//!
//! The integrals are the limits the seed's method approximates (`shading`), with visibility
//! `V(w)` inside the integral instead of at the lobe centres:
//!
//! - diffuse: `L_d = (c_d / pi^2) * integral L(w) V(w) sin(T, w) dw`;
//! - specular: `L_s = c_s * integral L(w) V(w) q_s(w) dw` with
//!   `q_s(w) = (1/2pi) integral_phi ((p+1)/2pi) max(0, r(phi).w)^p dphi`, the normalised Phong lobe
//!   averaged over Kajiya-Kay's cone of mirror directions `r(phi)`;
//! - skin: `c_skin / pi * integral L(w) V(w) max(0, n.w) dw`.
//!
//! Each lobe is sampled exactly: drawing `phi` uniformly and then a direction from the
//! cosine (diffuse) or Phong (specular) lobe around `n(phi)` or `r(phi)` draws from the lobe
//! averaged over the circle, whose density is `sin(T, w) / pi^2` for the diffuse term and `q_s`
//! for the specular. Each sample also draws one direction from the environment (`EnvSampler`:
//! piecewise constant in luminance x solid angle, so a small bright sun is found), shared by
//! both terms, and every term combines its two techniques by the balance heuristic; `q_s` is
//! evaluated by quadrature (`cone_phong`). A sample of a hair point casts at most three rays
//! (environment, diffuse lobe, specular lobe), of a skin vertex two.
//!
//! Visibility is either `Traced` (rays through the real hair capsules and skin, by the ray-traced
//! bake's own `bake::transmittance`) or `Model` (the virtual sphere of baked N_O and h_O: the
//! "exact environment" rung of the ladder). Random numbers are a randomised quasi-random sequence
//! per point (`sampling::uniforms`), offset by a hash of (seed, point), so an image is a function
//! of its inputs.

use super::{HairPoint, HairRadiance, HairSample, Material, Shader};
use crate::accel::{HairBvh, SkinBvh};
use crate::bake::transmittance;
use crate::environment::{LatLong, luminance};
use crate::occlusion::{self, visibility};
use crate::sampling::{splitmix, uniforms};
use glam::Vec3;
use std::f32::consts::{PI, TAU};

/// Importance sampling of a lat-long environment: texels drawn with probability proportional
/// to `(luminance + floor) * solid angle`, then a direction uniform in solid angle inside the
/// texel. The floor (1e-3 of the mean luminance) keeps every direction's density positive.
pub struct EnvSampler {
    width: usize,
    height: usize,
    rotation: f32,
    /// Cumulative probabilities of the rows, and of the texels within each row.
    row_cdf: Vec<f32>,
    col_cdf: Vec<f32>,
    /// Probability of each texel, and the solid angle of a texel in each row.
    prob: Vec<f32>,
    row_omega: Vec<f32>,
}

impl EnvSampler {
    pub fn new(env: &LatLong) -> Self {
        let (w, h) = (env.width, env.height);
        let mean = luminance(env.mean()).max(0.0);
        let floor = if mean > 0.0 { 1e-3 * mean } else { 1.0 };
        let mut weights = vec![0.0f64; w * h];
        for y in 0..h {
            let omega = f64::from(env.texel_solid_angle(y));
            for x in 0..w {
                let l = luminance(env.texels[y * w + x]);
                let l = if l.is_finite() && l > 0.0 { l } else { 0.0 };
                weights[y * w + x] = f64::from(l + floor) * omega;
            }
        }
        let total: f64 = weights.iter().sum();
        let mut row_cdf = Vec::with_capacity(h);
        let mut col_cdf = Vec::with_capacity(w * h);
        let mut acc = 0.0f64;
        for y in 0..h {
            let row = &weights[y * w..(y + 1) * w];
            let row_sum: f64 = row.iter().sum();
            let mut c = 0.0f64;
            for &v in row {
                c += v;
                col_cdf.push((c / row_sum) as f32);
            }
            acc += row_sum;
            row_cdf.push((acc / total) as f32);
        }
        let prob = weights.iter().map(|&v| (v / total) as f32).collect();
        let row_omega = (0..h).map(|y| env.texel_solid_angle(y)).collect();
        EnvSampler { width: w, height: h, rotation: env.rotation, row_cdf, col_cdf, prob, row_omega }
    }

    /// A direction from four uniforms in [0,1), and its density per steradian.
    pub fn sample(&self, u: [f32; 4]) -> (Vec3, f32) {
        let y = self.row_cdf.partition_point(|&c| c <= u[0]).min(self.height - 1);
        let row = &self.col_cdf[y * self.width..(y + 1) * self.width];
        let x = row.partition_point(|&c| c <= u[1]).min(self.width - 1);
        let (c0, c1) = ((PI * y as f32 / self.height as f32).cos(), (PI * (y + 1) as f32 / self.height as f32).cos());
        let cos_t = c0 + (c1 - c0) * u[2];
        let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
        let phi = TAU * (x as f32 + u[3]) / self.width as f32 - PI - self.rotation;
        let dir = Vec3::new(sin_t * phi.cos(), sin_t * phi.sin(), cos_t);
        (dir, self.prob[y * self.width + x] / self.row_omega[y])
    }

    /// The density `sample` draws unit `dir` with, per steradian.
    pub fn pdf(&self, dir: Vec3) -> f32 {
        let theta = dir.z.clamp(-1.0, 1.0).acos();
        let y = ((theta / PI * self.height as f32) as usize).min(self.height - 1);
        let turns = ((dir.y.atan2(dir.x) + PI + self.rotation) / TAU).rem_euclid(1.0);
        let x = ((turns * self.width as f32) as usize).min(self.width - 1);
        self.prob[y * self.width + x] / self.row_omega[y]
    }
}

/// A unit vector in the frame (u, w, n) at polar angle `cos_t` from `n`, azimuth `phi`.
pub(crate) fn around(n: Vec3, cos_t: f32, phi: f32) -> Vec3 {
    let (a, b) = n.any_orthonormal_pair();
    let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
    let (s, c) = phi.sin_cos();
    (sin_t * c * a + sin_t * s * b + cos_t * n).normalize_or(n)
}

/// Gauss-Legendre nodes and weights on [0, 1], `GL_N` of them (computed once by Newton's method
/// on the Legendre polynomial).
const GL_N: usize = 24;

fn gauss_legendre() -> &'static [(f32, f32); GL_N] {
    static TABLE: std::sync::OnceLock<[(f32, f32); GL_N]> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let n = GL_N;
        let mut out = [(0.0f32, 0.0f32); GL_N];
        for i in 0..n {
            let mut x = (std::f64::consts::PI * (i as f64 + 0.75) / (n as f64 + 0.5)).cos();
            let mut dp = 1.0;
            for _ in 0..100 {
                let (mut p0, mut p1) = (1.0f64, x);
                for k in 2..=n {
                    let p2 = ((2 * k - 1) as f64 * x * p1 - (k - 1) as f64 * p0) / k as f64;
                    p0 = p1;
                    p1 = p2;
                }
                dp = n as f64 * (x * p1 - p0) / (x * x - 1.0);
                let dx = p1 / dp;
                x -= dx;
                if dx.abs() < 1e-15 {
                    break;
                }
            }
            let w = 2.0 / ((1.0 - x * x) * dp * dp);
            out[i] = (((1.0 - x) / 2.0) as f32, (w / 2.0) as f32);
        }
        out
    })
}

/// `q_s(w)`: the normalised Phong lobe of exponent `p` averaged over the cone of mirror
/// directions of the view `v` about tangent `t` (the specular lobe of the module doc), per
/// steradian. With `r(phi).w = a + b cos(phi - phi_0)`, `a = -(v.t)(t.w)`,
/// `b = |v_perp| sin(t, w)`, it is `((p+1)/2pi) (1/pi) integral_0^pi max(0, a + b cos psi)^p dpsi`,
/// integrated by 24-point Gauss-Legendre over the part where the integrand exceeds 1e-8 of its
/// peak `(a + b)^p` (within 2e-4 of a brute-force average over the cone for p from 8 to 1000,
/// tested).
pub fn cone_phong(t: Vec3, v: Vec3, w: Vec3, p: f32) -> f32 {
    let v_t = v.dot(t);
    let v_perp = (1.0 - v_t * v_t).max(0.0).sqrt();
    let t_w = t.dot(w);
    let a = -v_t * t_w;
    let b = v_perp * (1.0 - t_w * t_w).max(0.0).sqrt();
    let peak = a + b;
    let cut = 1e-8f32.powf(1.0 / p);
    if peak <= 1e-30 {
        return 0.0;
    }
    let norm = (p + 1.0) / TAU;
    if b < 1e-6 {
        // On the cone's axis the lobe does not depend on psi.
        return norm * peak.max(0.0).powf(p);
    }
    // The integrand falls to 1e-8 of its peak where a + b cos psi = cut * peak.
    let end = ((cut * peak - a) / b).clamp(-1.0, 1.0).acos();
    let mut sum = 0.0f32;
    for &(x, wt) in gauss_legendre() {
        let psi = x * end;
        let c = (a + b * psi.cos()).max(0.0) / peak;
        sum += wt * c.powf(p);
    }
    norm * peak.powf(p) * sum * end / PI
}

/// An upper bound of `cone_phong(t, v, w, p)`: the normalised lobe at its peak over the cone,
/// `((p+1)/2pi) max(0, a + b)^p`.
pub fn cone_phong_bound(t: Vec3, v: Vec3, w: Vec3, p: f32) -> f32 {
    let v_t = v.dot(t);
    let t_w = t.dot(w);
    let peak = -v_t * t_w + (1.0 - v_t * v_t).max(0.0).sqrt() * (1.0 - t_w * t_w).max(0.0).sqrt();
    (p + 1.0) / TAU * peak.max(0.0).powf(p)
}

/// The lighting a reference integral needs: the environment, its sampler and the Phong
/// exponent of the specular kernel.
pub struct Lighting<'a> {
    pub env: &'a LatLong,
    pub sampler: &'a EnvSampler,
    pub exponent: f32,
}

/// Monte Carlo estimate, with `samples` samples, of the diffuse and specular integrals of the
/// module doc at a hair point; `visible(w)` is the visibility along unit `w`.
pub fn integrate_hair(
    light: &Lighting,
    material: &Material,
    p: &HairPoint,
    samples: u32,
    key: u64,
    visible: impl Fn(Vec3) -> f32,
) -> HairRadiance {
    let t = p.tangent.normalize_or(Vec3::Z);
    let v = p.view.normalize_or(Vec3::Z);
    let v_t = v.dot(t);
    let v_perp_len = (v - v_t * t).length();
    let (u, w) = t.any_orthonormal_pair();
    let exponent = light.exponent.max(1e-3);
    let diffuse_pdf = |d: Vec3| (1.0 - d.dot(t).powi(2)).max(0.0).sqrt() / (PI * PI);
    let want_diffuse = material.diffuse != Vec3::ZERO;
    let want_specular = material.specular != Vec3::ZERO;
    let (mut diffuse, mut specular) = (Vec3::ZERO, Vec3::ZERO);
    for j in 0..samples.max(1) {
        let r = uniforms(key, j);
        // One environment sample serves both terms.
        let env_sample = light.sampler.sample([r[0], r[1], r[2], r[3]]);
        let mut env_vis = None;
        if want_diffuse {
            // Environment sample, weighted by the balance heuristic against the lobe.
            let (d, pe) = env_sample;
            let f = diffuse_pdf(d);
            if f > 0.0 {
                let vis = visible(d);
                env_vis = Some(vis);
                if vis > 0.0 {
                    diffuse += light.env.lookup(d) * (vis * f / (pe + f));
                }
            }
            // Lobe sample: a normal on the circle, then a cosine-weighted direction about it.
            let phi = TAU * r[4];
            let n = phi.cos() * u + phi.sin() * w;
            let d = around(n, r[5].sqrt(), TAU * r[6]);
            let f = diffuse_pdf(d);
            if f > 0.0 {
                let vis = visible(d);
                if vis > 0.0 {
                    diffuse += light.env.lookup(d) * (vis * f / (light.sampler.pdf(d) + f));
                }
            }
        }
        if want_specular {
            // The environment sample again (its visibility is shared with the diffuse term).
            let (d, pe) = env_sample;
            let q = cone_phong(t, v, d, exponent);
            if q > 0.0 {
                let vis = env_vis.unwrap_or_else(|| visible(d));
                if vis > 0.0 {
                    specular += light.env.lookup(d) * (vis * q / (pe + q));
                }
            }
            // Lobe sample: a mirror direction on the cone, then a Phong direction about it.
            let phi = TAU * r[7];
            let centre = -v_t * t + v_perp_len * (phi.cos() * u + phi.sin() * w);
            let d = around(centre.normalize_or(t), r[8].powf(1.0 / (exponent + 1.0)), TAU * r[9]);
            let q = cone_phong(t, v, d, exponent);
            if q > 0.0 {
                let vis = visible(d);
                if vis > 0.0 {
                    specular += light.env.lookup(d) * (vis * q / (light.sampler.pdf(d) + q));
                }
            }
        }
    }
    let inv = 1.0 / samples.max(1) as f32;
    HairRadiance { diffuse: material.diffuse * diffuse * inv, specular: material.specular * specular * inv }
}

/// Monte Carlo estimate of the skin's Lambertian integral at unit normal `n`.
pub fn integrate_skin(light: &Lighting, albedo: Vec3, n: Vec3, samples: u32, key: u64, visible: impl Fn(Vec3) -> f32) -> Vec3 {
    let mut sum = Vec3::ZERO;
    for j in 0..samples.max(1) {
        let r = uniforms(key, j);
        let (d, pe) = light.sampler.sample([r[0], r[1], r[2], r[3]]);
        let f = n.dot(d).max(0.0) / PI;
        if f > 0.0 {
            let vis = visible(d);
            if vis > 0.0 {
                sum += light.env.lookup(d) * (vis * f / (pe + f));
            }
        }
        let d = around(n, r[4].sqrt(), TAU * r[5]);
        let f = n.dot(d).max(0.0) / PI;
        if f > 0.0 {
            let vis = visible(d);
            if vis > 0.0 {
                sum += light.env.lookup(d) * (vis * f / (light.sampler.pdf(d) + f));
            }
        }
    }
    albedo * sum / samples.max(1) as f32
}

/// How a reference render sees occlusion.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Visibility {
    /// Rays through the real hair and skin.
    Traced,
    /// The virtual sphere of the given attributes (N_O, h_O), exactly integrated.
    Model,
}

/// Options of a reference render.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Options {
    /// Samples per shading point (three rays each for hair, two for skin, when traced).
    pub samples: u32,
    pub seed: u64,
    pub visibility: Visibility,
}

impl Default for Options {
    fn default() -> Self {
        Options { samples: 64, seed: 1, visibility: Visibility::Traced }
    }
}

/// The reference integrator as a `Shader`. `bvhs` (hair, skin) are needed for `Traced`
/// visibility; `Model` reads the occlusion attributes of each sample.
pub struct Reference<'a> {
    pub light: Lighting<'a>,
    pub material: Material,
    pub occlusion: occlusion::Params,
    pub skin_colour: Vec3,
    /// Strand opacity, as the bake's.
    pub opacity: f32,
    pub options: Options,
    pub bvhs: Option<(&'a HairBvh, &'a SkinBvh)>,
    /// Skin contact distance (rays from a skin vertex ignore the surface closer than this).
    pub contact: f32,
}

impl Reference<'_> {
    /// Transmittance along `d` from `origin`, beyond `tmin`, skipping the capsules `skip` names.
    fn traced(&self, origin: Vec3, d: Vec3, tmin: f32, contact: f32, skip: impl Fn(u32, u32) -> bool) -> f32 {
        let (hair, skin) = self.bvhs.expect("traced visibility has its BVHs");
        let ray = transmittance::Ray { origin, dir: d, tmin, tmax: f32::INFINITY };
        transmittance::through_skin_and_hair(skin, hair, ray, contact, self.opacity, skip)
    }
}

impl Shader for Reference<'_> {
    fn hair(&self, s: &HairSample) -> Vec3 {
        let key = splitmix(self.options.seed ^ splitmix(((s.strand as u64) << 24) | s.vertex as u64));
        let p = &s.point(0.0);
        match self.options.visibility {
            Visibility::Traced => {
                let skip = transmittance::own_spans(s.strand, s.span_start);
                let tmin = s.width.max(1e-6);
                integrate_hair(&self.light, &self.material, p, self.options.samples, key, |d| {
                    self.traced(s.position, d, tmin, tmin, skip)
                })
                .total()
            }
            Visibility::Model => {
                let o = self.occlusion.occluder(p.n_o, p.h_o);
                integrate_hair(&self.light, &self.material, p, self.options.samples, key, |d| o.visibility(d)).total()
            }
        }
    }

    fn skin(&self, index: usize, position: Vec3, n: Vec3) -> Vec3 {
        let key = splitmix(self.options.seed ^ splitmix(0xFFFF_FFFF_0000_0000 | index as u64));
        match self.options.visibility {
            Visibility::Traced => integrate_skin(&self.light, self.skin_colour, n, self.options.samples, key, |d| {
                self.traced(position, d, self.contact, self.contact, |_, _| false)
            }),
            Visibility::Model => {
                let r = self.occlusion.inner_radius;
                integrate_skin(&self.light, self.skin_colour, n, self.options.samples, key, |d| {
                    visibility(n, r, d, self.occlusion.rho, r)
                })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Midpoint quadrature over the sphere on an `nt` x `np` grid in (theta, phi), in f64:
    /// the sum of `f(direction, solid angle of the cell)`.
    fn sphere_sum(nt: usize, np: usize, mut f: impl FnMut(glam::DVec3, f64) -> f64) -> f64 {
        let mut sum = 0.0f64;
        for i in 0..nt {
            let theta = std::f64::consts::PI * (i as f64 + 0.5) / nt as f64;
            for j in 0..np {
                let phi = std::f64::consts::TAU * (j as f64 + 0.5) / np as f64;
                let d = glam::DVec3::new(theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos());
                sum += f(d, theta.sin() * (std::f64::consts::PI / nt as f64) * (std::f64::consts::TAU / np as f64));
            }
        }
        sum
    }

    fn sky(w: usize, h: usize) -> LatLong {
        // A bright spot and a gradient: far from constant, so importance sampling matters.
        LatLong::from_fn(w, h, |d| {
            let spot = if d.dot(Vec3::new(0.6, 0.0, 0.8)) > 0.99 { 200.0 } else { 0.0 };
            Vec3::splat(0.2 + d.z.max(0.0) + spot)
        })
    }

    /// A black sky with one bright spot of half-angle ~1.8 degrees straight up.
    fn spot_sky() -> LatLong {
        LatLong::from_fn(256, 128, |d| if d.z > 0.9995 { Vec3::splat(100.0) } else { Vec3::ZERO })
    }

    /// The reference's traced radiance at a hair point at the origin (tangent +x, on `strand`'s
    /// span `span_start`) among `hair`'s strands (width 0.2) under `skin`.
    fn traced_at(hair: &crate::strands::Hair, skin: &crate::skin::Mesh, strand: usize, span_start: usize) -> Vec3 {
        let env = spot_sky();
        let sampler = EnvSampler::new(&env);
        let (hair_bvh, skin_bvh) = (HairBvh::new(hair), SkinBvh::new(skin));
        let shader = Reference {
            light: Lighting { env: &env, sampler: &sampler, exponent: 20.0 },
            material: Material { diffuse: Vec3::ONE, specular: Vec3::ZERO, normals: 8 },
            occlusion: occlusion::Params { rho: 2.0, inner_radius: 0.0 },
            skin_colour: Vec3::ONE,
            opacity: 0.5,
            options: Options { samples: 64, seed: 3, visibility: Visibility::Traced },
            bvhs: Some((&hair_bvh, &skin_bvh)),
            contact: 1e-4,
        };
        let sample = HairSample { position: Vec3::ZERO, tangent: Vec3::X, view: Vec3::Y, n_o: Vec3::Z, h_o: 1.0, strand, span_start, vertex: 0, width: 0.01 };
        shader.hair(&sample)
    }

    /// A straight strand along x at height z over the origin, 2 CPs.
    fn bar(z: f32) -> Vec<Vec3> {
        vec![Vec3::new(-1.0, 0.0, z), Vec3::new(1.0, 0.0, z)]
    }

    /// A tiny triangle far below: a skin that blocks nothing.
    fn no_skin() -> crate::skin::Mesh {
        let at = Vec3::new(0.0, 0.0, -100.0);
        crate::skin::Mesh { positions: vec![at, at + Vec3::X * 1e-3, at + Vec3::Y * 1e-3], normals: vec![Vec3::Z; 3], triangles: vec![[0, 1, 2]] }
    }

    #[test]
    fn behind_n_capsules_a_point_sees_exactly_one_minus_alpha_to_the_n() {
        // The point (strand 0, a short strand of its own at the origin) under n parallel bars of
        // radius 0.1 at heights 1, 1.1, ...: every direction the spot lights crosses all n, so
        // with the same samples the radiance is (1 - 0.5)^n times the unoccluded one, to
        // rounding (the transmittance is a product of exact halvings).
        let own = vec![Vec3::new(0.0, -0.05, 0.0), Vec3::new(0.0, 0.05, 0.0)];
        let open = traced_at(&crate::strands::Hair::from_strands(std::slice::from_ref(&own), 0.2), &no_skin(), 0, 0);
        assert!(open.x > 0.005, "the spot lights the point: {open}");
        for n in 1..=4 {
            let mut strands = vec![own.clone()];
            strands.extend((0..n).map(|k| bar(1.0 + 0.1 * k as f32)));
            let got = traced_at(&crate::strands::Hair::from_strands(&strands, 0.2), &no_skin(), 0, 0);
            let expect = open * 0.5f32.powi(n);
            assert!((got - expect).abs().max_element() <= 1e-5 * open.x, "n = {n}: {got} vs {expect}");
        }
    }

    #[test]
    fn skin_above_blocks_completely_and_the_own_span_is_skipped() {
        // A skin quad at z = 2 over everything the spot lights: nothing at all.
        let (a, b, c, d) = (Vec3::new(-5.0, -5.0, 2.0), Vec3::new(5.0, -5.0, 2.0), Vec3::new(5.0, 5.0, 2.0), Vec3::new(-5.0, 5.0, 2.0));
        let roof = crate::skin::Mesh { positions: vec![a, b, c, d], normals: vec![Vec3::NEG_Z; 4], triangles: vec![[0, 1, 2], [0, 2, 3]] };
        let own = vec![Vec3::new(0.0, -0.05, 0.0), Vec3::new(0.0, 0.05, 0.0)];
        let hair = crate::strands::Hair::from_strands(std::slice::from_ref(&own), 0.2);
        assert_eq!(traced_at(&hair, &roof, 0, 0), Vec3::ZERO);
        // A strand that rises at x = 1 and folds back over the point: its span 1 passes 0.25
        // above it. On the point's own strand it is skipped (the point sits on it); the same fold on
        // another strand blocks like any capsule.
        let fold = vec![Vec3::new(1.0, 0.0, -0.5), Vec3::new(1.0, 0.0, 0.0), Vec3::new(-1.0, 0.0, 0.5)];
        let open = traced_at(&crate::strands::Hair::from_strands(std::slice::from_ref(&own), 0.2), &no_skin(), 0, 0);
        let on_own = traced_at(&crate::strands::Hair::from_strands(std::slice::from_ref(&fold), 0.2), &no_skin(), 0, 0);
        assert!((on_own - open).abs().max_element() <= 1e-5 * open.x, "own fold: {on_own} vs open {open}");
        let other = traced_at(&crate::strands::Hair::from_strands(&[own, fold], 0.2), &no_skin(), 0, 0);
        assert!((other - open * 0.5).abs().max_element() <= 1e-5 * open.x, "another strand's fold: {other} vs {}", open * 0.5);
    }

    #[test]
    fn the_reference_and_the_bake_agree_on_a_slab_s_unoccluded_fraction() {
        // A slab of 1,600 random-ish strands; at CPs in its middle the reference's traced
        // visibility, averaged over 4,096 uniform directions, and the bake's fraction (4,096
        // rays) estimate the same thing with the same transmittance: they agree within their
        // noise (sd about 0.005 each).
        let mut strands = Vec::new();
        for k in 0..1600u64 {
            let (u, v) = (crate::sampling::weyl(k as f64), crate::sampling::weyl(k as f64 * 1.618 + 0.3));
            let (x, y) = (u as f32 * 2.0 - 1.0, v as f32 * 2.0 - 1.0);
            let lean = Vec3::new(0.3 * (k as f32 * 0.7).sin(), 0.3 * (k as f32 * 1.3).cos(), 1.0);
            strands.push((0..6).map(|j| Vec3::new(x, y, -0.3) + lean * (0.12 * j as f32)).collect::<Vec<_>>());
        }
        let hair = crate::strands::Hair::from_strands(&strands, 0.01);
        let skin = no_skin();
        let (hair_bvh, skin_bvh) = (HairBvh::new(&hair), SkinBvh::new(&skin));
        let params = crate::bake::raytrace::Params {
            rays: 4096,
            ao_radius: f32::INFINITY,
            opacity: 0.5,
            occlusion: occlusion::Params { rho: 2.0, inner_radius: 0.0 },
            direction_frame: glam::Quat::IDENTITY,
        };
        let points: Vec<u32> = (0..8).map(|s| (s * 200 * 6 + 2) as u32).collect();
        let never = std::sync::atomic::AtomicBool::new(false);
        let bake = crate::bake::raytrace::bake_points(&hair, &skin, &skin_bvh, &hair_bvh, &params, &points, &|_, _| {}, &never).unwrap();
        let env = spot_sky();
        let sampler = EnvSampler::new(&env);
        let shader = Reference {
            light: Lighting { env: &env, sampler: &sampler, exponent: 20.0 },
            material: Material { diffuse: Vec3::ONE, specular: Vec3::ZERO, normals: 8 },
            occlusion: params.occlusion,
            skin_colour: Vec3::ONE,
            opacity: 0.5,
            options: Options::default(),
            bvhs: Some((&hair_bvh, &skin_bvh)),
            contact: 1e-4,
        };
        let owner = hair.strand_of_points();
        for (k, &i) in points.iter().enumerate() {
            let (own, start) = (owner[i as usize], i);
            let skip = |strand: u32, index: u32| strand == own && index + 1 >= start && index <= start + 1;
            let tmin = hair.widths[i as usize];
            let mut sum = 0.0f64;
            for j in 0..4096u32 {
                let r = uniforms(99 + k as u64, j);
                let z = 1.0 - 2.0 * r[0];
                let phi = TAU * r[1];
                let d = Vec3::new((1.0 - z * z).max(0.0).sqrt() * phi.cos(), (1.0 - z * z).max(0.0).sqrt() * phi.sin(), z);
                sum += f64::from(shader.traced(hair.points[i as usize], d, tmin, tmin, skip));
            }
            let reference = sum / 4096.0;
            let baked = f64::from(bake.fraction[k]);
            assert!(baked > 0.05 && baked < 0.95, "CP {i}: fraction {baked} says little");
            assert!((reference - baked).abs() < 0.03, "CP {i}: reference {reference} vs bake {baked}");
        }
    }

    #[test]
    fn the_sampler_density_integrates_to_one_and_matches_its_samples() {
        let env = sky(64, 32);
        let s = EnvSampler::new(&env);
        // Integral of the density over the sphere by a fine quadrature in f64.
        // Cells aligned with the texels, so the piecewise-constant density is integrated exactly
        // up to the midpoint rule in theta.
        let total = sphere_sum(320, 640, |d, dw| f64::from(s.pdf(d.as_vec3())) * dw);
        assert!((total - 1.0).abs() < 1e-4, "density integrates to {total}");
        // The density a sample reports is the density at its direction.
        for k in 0..200u32 {
            let r = uniforms(7, k);
            let (d, p) = s.sample([r[0], r[1], r[2], r[3]]);
            assert!((d.length() - 1.0).abs() < 1e-5);
            assert!((s.pdf(d) - p).abs() <= 1e-3 * p, "sample {k}: {} vs {p}", s.pdf(d));
        }
    }

    #[test]
    fn white_furnace_returns_the_albedos() {
        let env = LatLong::constant(32, 16, Vec3::ONE);
        let sampler = EnvSampler::new(&env);
        let light = Lighting { env: &env, sampler: &sampler, exponent: 60.0 };
        let material = Material { diffuse: Vec3::new(0.6, 0.4, 0.2), specular: Vec3::splat(0.3), normals: 8 };
        let p = HairPoint { tangent: Vec3::new(0.3, -0.2, 0.9).normalize(), view: Vec3::X, n_o: Vec3::Z, h_o: 0.5, phase: 0.0 };
        let got = integrate_hair(&light, &material, &p, 20_000, 3, |_| 1.0);
        assert!(got.specular.distance(material.specular) < 0.01 * material.specular.length(), "{}", got.specular);
        assert!(got.diffuse.distance(material.diffuse) < 0.01 * material.diffuse.length(), "{}", got.diffuse);
        let skin = integrate_skin(&light, Vec3::splat(0.5), Vec3::Y, 20_000, 4, |_| 1.0);
        assert!(skin.distance(Vec3::splat(0.5)) < 0.005, "{skin}");
    }

    /// `(1/pi^2) integral L(w) sin(T, w) dw` by a fine quadrature over the map's own texels in
    /// f64, independently of the sampler.
    fn diffuse_by_quadrature(env: &LatLong, t: Vec3, visible: impl Fn(Vec3) -> f64) -> f64 {
        let sum = sphere_sum(720, 1440, |d, dw| {
            let d = d.as_vec3();
            let sin_tw = (1.0 - f64::from(d.dot(t)).powi(2)).max(0.0).sqrt();
            f64::from(luminance(env.lookup(d))) * visible(d) * sin_tw * dw
        });
        sum / std::f64::consts::PI.powi(2)
    }

    #[test]
    fn diffuse_matches_quadrature_under_a_bright_spot_with_occlusion() {
        let env = sky(128, 64);
        let sampler = EnvSampler::new(&env);
        let light = Lighting { env: &env, sampler: &sampler, exponent: 60.0 };
        let material = Material { diffuse: Vec3::ONE, specular: Vec3::ZERO, normals: 8 };
        let t = Vec3::new(1.0, 0.0, 0.3).normalize();
        let p = HairPoint { tangent: t, view: Vec3::Y, n_o: Vec3::Z, h_o: 0.0, phase: 0.0 };
        // A half-space occluder: light only from x > 0.
        let expect = diffuse_by_quadrature(&env, t, |d| if d.x > 0.0 { 1.0 } else { 0.0 });
        let got = integrate_hair(&light, &material, &p, 40_000, 11, |d| if d.x > 0.0 { 1.0 } else { 0.0 });
        let got = f64::from(luminance(got.diffuse));
        assert!((got - expect).abs() < 0.01 * expect, "{got} vs {expect}");
    }

    #[test]
    fn specular_matches_the_cone_averaged_phong_integral_by_quadrature() {
        // A smooth, far from constant environment.
        let env = LatLong::from_fn(128, 64, |d| Vec3::splat(0.1 + (d.x + 0.5 * d.z).max(0.0).powi(3)));
        let sampler = EnvSampler::new(&env);
        let exponent = 30.0f64;
        let light = Lighting { env: &env, sampler: &sampler, exponent: exponent as f32 };
        let t = Vec3::new(0.2, 1.0, 0.1).normalize();
        let view = Vec3::new(0.9, -0.2, 0.4).normalize();
        let material = Material { diffuse: Vec3::ZERO, specular: Vec3::ONE, normals: 8 };
        let p = HairPoint { tangent: t, view, n_o: Vec3::Z, h_o: 0.0, phase: 0.0 };
        let got = f64::from(luminance(integrate_hair(&light, &material, &p, 40_000, 5, |_| 1.0).specular));
        // integral L(w) q_s(w) dw, q_s the Phong lobe averaged over the cone, all in f64.
        let (t, v) = (t.as_dvec3(), view.as_dvec3());
        let v_t = v.dot(t);
        let v_perp = v - v_t * t;
        let u = v_perp.normalize();
        let w = t.cross(u);
        let (nt, np, nc) = (360, 720, 256);
        let cone: Vec<glam::DVec3> = (0..nc)
            .map(|k| {
                let a = std::f64::consts::TAU * k as f64 / nc as f64;
                -v_t * t + v_perp.length() * (a.cos() * u + a.sin() * w)
            })
            .collect();
        let expect = sphere_sum(nt, np, |d, dw| {
            let q: f64 = cone.iter().map(|r| r.dot(d).max(0.0).powf(exponent)).sum::<f64>() / nc as f64 * (exponent + 1.0)
                / std::f64::consts::TAU;
            f64::from(luminance(env.lookup(d.as_vec3()))) * q * dw
        });
        assert!((got - expect).abs() < 0.01 * expect, "{got} vs {expect}");
    }

    #[test]
    fn the_cone_lobe_matches_brute_force_and_integrates_to_one() {
        let t = Vec3::new(0.3, 0.1, 1.0).normalize();
        for (v, p) in [(Vec3::new(1.0, 0.2, -0.3).normalize(), 60.0f32), (Vec3::new(0.1, 0.9, 0.5).normalize(), 8.0), (t, 60.0), (Vec3::X, 1000.0)] {
            let (t64, v64) = (t.as_dvec3(), v.as_dvec3());
            let v_t = v64.dot(t64);
            let v_perp = v64 - v_t * t64;
            let (u, w) = if v_perp.length() > 1e-9 {
                let u = v_perp.normalize();
                (u, t64.cross(u))
            } else {
                let (a, b) = t.any_orthonormal_pair();
                (a.as_dvec3(), b.as_dvec3())
            };
            let nc = 4096;
            let brute = |d: glam::DVec3| -> f64 {
                (0..nc)
                    .map(|k| {
                        let a = std::f64::consts::TAU * (k as f64 + 0.5) / nc as f64;
                        let r = -v_t * t64 + v_perp.length() * (a.cos() * u + a.sin() * w);
                        r.dot(d).max(0.0).powf(f64::from(p))
                    })
                    .sum::<f64>()
                    / nc as f64
                    * (f64::from(p) + 1.0)
                    / std::f64::consts::TAU
            };
            // Pointwise, at directions near the cone and away from it.
            for k in 0..40 {
                let r = uniforms(99, k);
                let phi = std::f64::consts::TAU * f64::from(r[0]);
                let centre = -v_t * t64 + v_perp.length() * (phi.cos() * u + phi.sin() * w);
                let d = around(centre.as_vec3().normalize_or(t), 1.0 - 0.05 * r[1], TAU * r[2]);
                let (got, expect) = (f64::from(cone_phong(t, v, d, p)), brute(d.as_dvec3()));
                assert!((got - expect).abs() <= 2e-4 * expect.max(1e-3), "p {p} v {v} dir {d}: {got} vs {expect}");
                assert!(got <= f64::from(cone_phong_bound(t, v, d, p)) * (1.0 + 1e-5), "the bound holds at {d}");
            }
            // Over the sphere: a density.
            let total = sphere_sum(600, 1200, |d, dw| f64::from(cone_phong(t, v, d.as_vec3(), p)) * dw);
            if p <= 60.0 {
                assert!((total - 1.0).abs() < 2e-3, "p {p}: integrates to {total}");
            }
        }
    }
}
