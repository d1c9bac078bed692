//! The lights taken out of the environment (`environment::lights`), each an area light shadowed
//! by a traced ray, beside the seed's method on the residual map: the seed's future work, for the
//! compact bright regions (a sun, a window) its virtual sphere cannot shadow, and the broad ones
//! whose light it passes too easily near the fur's horizon.
//!
//! A light is a cone of half-angle `alpha` about unit `l` carrying `P` (per channel, the radiance
//! above the residual times the solid angle, W/m^2). Its part of the reference integrals
//! (`shading::reference`), each times its transmittance (`Shadows`, below):
//!
//! - hair diffuse: `(c_d / pi^2) P E[sin(T, w)]`, the mean over the cone approximated by
//!   `sqrt(E[sin^2])`, exact in closed form: `E[(T.w)^2] = m (T.l)^2 + (1 - m)(1 - (T.l)^2) / 2`,
//!   `m = E[cos^2 theta] = (1 + c + c^2) / 3`, `c = cos alpha` (w uniform in solid angle);
//! - hair specular: `c_s P q_s'(l)`, `q_s` (`reference::cone_phong`) with the Phong lobe widened by
//!   the disc. Averaged around Kajiya-Kay's cone, the lobe `cos^p` is a ridge across which it
//!   falls like a Gaussian of variance `1/p`; across it, a disc of radius `alpha` spreads as the
//!   semicircle law. The light is the lobe of the exponent `p'` whose ridge has the peak of that
//!   Gaussian averaged over the disc (`widened_exponent`, by quadrature once per light; the same
//!   integral either way): glints as wide as the light, not a delta's, `p' -> 1 / (1/p + alpha^2
//!   / 4)` for a light narrower than the lobe and `8 / (pi alpha^2)` for a wider one;
//! - skin: `(c_skin / pi) P E[max(0, n.w) V(w)]` over the cone, the cosine and the
//!   transmittance taken along the same rays (`Shadows::skin_lit`).
//!
//! Each term is multiplied by the transmittance from the point towards the light (`Shadows`),
//! through the current frame's strands and skin, by one of two `Technique`s:
//!
//! - **Rays**: the bake's own `bake::transmittance`, so that the lights and the reference agree
//!   on what a strand blocks; the rules of the reference apply (a hair point skips its own span
//!   and its two neighbours and starts a strand width away; a skin vertex ignores the surface
//!   within the contact distance).
//! - **Maps**: a deep shadow map of the strands per light (`shadow_map::DeepShadowMap`: the
//!   mean of those rays' transmittance over a texel, looked up at the point's depth a strand
//!   width nearer the light), and the skin's ray traced only where the skin's front
//!   (`shadow_map::SkinFront`) cannot rule a hit out, with the same answer.
//!
//! The skin's shadow is the mean over the light's cone, so shadows have their penumbra: a hair
//! point traces one ray to a point of the cone drawn from a hash of the point (a pixel averages
//! many), a skin vertex `SKIN_SHADOW_RAYS` stratified over it (a vertex stands for the skin
//! around it); with rays, the strands' transmittance is taken along the same rays. Away from
//! the glint, where the lobe's bound is under `NO_GLINT`, a light's specular quadrature is
//! skipped.

use super::shadow_map::{DeepShadowMap, SkinFront};
use super::{HairRadiance, HairSample, Material, Prefiltering, Shader};
use crate::accel::{HairBvh, SkinBvh};
use crate::bake::transmittance;
use crate::environment::lights::Light;
use crate::sampling::{splitmix, uniforms};
use crate::skin::Mesh;
use crate::strands::Hair;
use glam::Vec3;
use rayon::prelude::*;
use std::sync::Arc;
use std::f32::consts::PI;

/// The lobe value (per steradian) below which a light's glint is left out (`light_hair`).
pub const NO_GLINT: f32 = 1e-5;

/// Shadow rays per skin vertex and light.
pub const SKIN_SHADOW_RAYS: u32 = 4;

/// The direction of the light's cone (axis `l`, `cos alpha = c`) for uniforms `u`, `v` in [0,1):
/// uniform in solid angle.
pub fn in_cone(l: Vec3, c: f32, u: f32, v: f32) -> Vec3 {
    super::reference::around(l, 1.0 - u * (1.0 - c), std::f32::consts::TAU * v)
}

/// `E[sin(T, w)]` over the cone of unit axis `l` and `cos alpha = c` (w uniform in solid angle),
/// as `sqrt(E[sin^2])` (module doc).
pub fn mean_sine(t: Vec3, l: Vec3, c: f32) -> f32 {
    let m = (1.0 + c + c * c) / 3.0;
    let tl2 = t.dot(l).powi(2).min(1.0);
    let cos2 = m * tl2 + (1.0 - m) * (1.0 - tl2) * 0.5;
    (1.0 - cos2).max(0.0).sqrt()
}

/// The Phong exponent of the lobe `cos^p` widened by a disc of angular radius `alpha` radians
/// (module doc): with `s^2 = 1/p`, the peak `m = E[g_s(x)]` of the normal density `g_s` averaged
/// over `x = alpha sin(theta)`, theta of density `(2/pi) cos^2(theta)` on `[-pi/2, pi/2]` (the
/// semicircle law; midpoint rule, 512 points), gives `p' = 2 pi m^2`. `p` for a point.
pub fn widened_exponent(p: f32, alpha: f32) -> f32 {
    let p = f64::from(p.max(1e-3));
    let alpha = f64::from(alpha);
    if alpha * alpha * p < 1e-9 {
        return p as f32;
    }
    let n = 512;
    let mut m = 0.0f64;
    for i in 0..n {
        let theta = std::f64::consts::PI * ((i as f64 + 0.5) / n as f64 - 0.5);
        let x = alpha * theta.sin();
        m += theta.cos().powi(2) * (-0.5 * p * x * x).exp();
    }
    // (2/pi) dtheta = (2/pi)(pi/n); g_s(x) = sqrt(p / 2pi) exp(-p x^2 / 2).
    let m = m * 2.0 / n as f64 * (p / std::f64::consts::TAU).sqrt();
    (std::f64::consts::TAU * m * m) as f32
}

/// The unshadowed Kajiya-Kay terms of `light` at a hair point of unit tangent `t` seen from unit
/// direction `v`; `widened` is the specular exponent widened by the light
/// (`widened_exponent(p, light.angular_radius())`, module doc).
pub fn light_hair(light: &Light, material: &Material, widened: f32, t: Vec3, v: Vec3) -> HairRadiance {
    let diffuse = light_hair_diffuse(light, material, t);
    let specular = if has_glint(light, material, widened, t, v) { light_hair_glint(light, material, widened, t, v) } else { Vec3::ZERO };
    HairRadiance { diffuse, specular }
}

/// `light`'s power, finite even for a map near f32's range (an infinite power times a zero
/// term is NaN).
fn finite_power(light: &Light) -> Vec3 {
    light.power.as_vec3().min(Vec3::splat(f32::MAX))
}

/// The diffuse half of `light_hair`.
fn light_hair_diffuse(light: &Light, material: &Material, t: Vec3) -> Vec3 {
    if material.diffuse != Vec3::ZERO { material.diffuse * finite_power(light) * (mean_sine(t, light.direction, light.angular_radius().cos()) / (PI * PI)) } else { Vec3::ZERO }
}

/// Whether `light_hair` integrates a glint: not away from it, where the lobe's peak bounds it
/// under `NO_GLINT` per steradian (at most 1e-4 of the light's diffuse for like colours).
fn has_glint(light: &Light, material: &Material, widened: f32, t: Vec3, v: Vec3) -> bool {
    material.specular != Vec3::ZERO && super::reference::cone_phong_bound(t, v, light.direction, widened) >= NO_GLINT
}

/// The specular half of `light_hair` where it `has_glint`: the lobe's quadrature.
fn light_hair_glint(light: &Light, material: &Material, widened: f32, t: Vec3, v: Vec3) -> Vec3 {
    material.specular * finite_power(light) * super::reference::cone_phong(t, v, light.direction, widened)
}

/// `(albedo / pi) P`: the light `light` gives a Lambertian skin of albedo `albedo`, per unit of
/// `E[max(0, n.w) V(w)]` over its cone (`Shadows::skin_lit`; `max(0, n.l)` for a point light
/// unshadowed).
pub fn light_skin(light: &Light, albedo: Vec3) -> Vec3 {
    albedo * light.power.as_vec3().min(Vec3::splat(f32::MAX)) / PI
}

/// Whether some of the cone of `light` lies above the horizon of the unit normal `n`: its axis
/// within 90 degrees plus its half-angle of `n`.
pub fn above_horizon(light: &Light, n: Vec3) -> bool {
    n.dot(light.direction) > -light.angular_radius().sin()
}

/// How the lights' shadows through the strands are found (the skin's are always traced).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Technique {
    /// A ray per shading point and light through a BVH of the frame's strand segments.
    Rays,
    /// A deep shadow map per light of the frame's strands (`shadow_map`), `resolution` texels
    /// across.
    Maps { resolution: u32 },
}

impl Technique {
    /// The technique in a word or two, for plans and ladders.
    pub fn name(&self) -> String {
        match self {
            Technique::Rays => "rays".into(),
            Technique::Maps { resolution } => format!("maps {resolution}"),
        }
    }
}

/// What the strands of a frame hold back from the lights.
enum Strands {
    Traced(HairBvh),
    /// One map per light, in the lights' order, with the skin's front towards it (which points'
    /// rays against the skin can be skipped).
    Mapped(Vec<(DeepShadowMap, SkinFront)>),
}

/// What shadows the lights in one frame: its strands (a BVH, or a deep shadow map per light;
/// built per frame: the strands move), a BVH of its skin, the strand opacity and the skin's
/// contact distance.
pub struct Shadows {
    strands: Strands,
    skin: Arc<SkinBvh>,
    opacity: f32,
    contact: f32,
}

impl Shadows {
    /// The shadowing geometry of a frame's `hair` and `skin`, strands of opacity `opacity`,
    /// traced.
    pub fn new(hair: &Hair, skin: &Mesh, opacity: f32) -> Shadows {
        Self::build(hair, skin, None, opacity, &[], Technique::Rays)
    }

    /// The same by `technique`: maps (towards each of `lights`, built in parallel) or a BVH;
    /// the skin's BVH `skin_bvh` where the caller has it (built beside the strands' where not).
    pub fn build(hair: &Hair, skin: &Mesh, skin_bvh: Option<Arc<SkinBvh>>, opacity: f32, lights: &[Light], technique: Technique) -> Shadows {
        let (strands, skin_bvh) = rayon::join(
            || match technique {
                Technique::Rays => Strands::Traced(HairBvh::new(hair)),
                Technique::Maps { resolution } => Strands::Mapped(
                    lights
                        .par_iter()
                        .map(|l| rayon::join(|| DeepShadowMap::new(hair, l.direction, opacity, resolution), || SkinFront::new(skin, l.direction, l.angular_radius())))
                        .collect(),
                ),
            },
            || skin_bvh.unwrap_or_else(|| Arc::new(SkinBvh::new(skin))),
        );
        Shadows { strands, skin: skin_bvh, opacity, contact: transmittance::skin_contact_of(skin) }
    }

    /// The bytes of its BVHs and maps, roughly (a capsule and its share of the tree per
    /// segment, a triangle and its share per skin triangle).
    pub fn approximate_bytes(&self) -> u64 {
        let strands = match &self.strands {
            Strands::Traced(bvh) => bvh.n_segments() as u64 * 80,
            Strands::Mapped(maps) => maps.iter().map(|(map, front)| map.bytes() + front.bytes()).sum(),
        };
        strands + self.skin.n_triangles() as u64 * 96
    }

    /// `approximate_bytes` of the shadows `build` would make.
    pub fn estimate_bytes(hair: &Hair, skin: &Mesh, lights: &[Light], technique: Technique) -> u64 {
        let strands = match technique {
            Technique::Rays => hair.n_points().saturating_sub(hair.n_strands()) as u64 * 80,
            Technique::Maps { resolution } => {
                let front = u64::from(SkinFront::RESOLUTION + 1).pow(2) * 4;
                lights.iter().map(|l| DeepShadowMap::estimate_bytes(hair, l.direction, resolution) + front).sum()
            }
        };
        strands + skin.triangles.len() as u64 * 96
    }

    /// Mean transmittance from hair sample `s` towards `light`, the `index`th: one ray to a
    /// point of its cone drawn from a hash of the sample.
    pub fn hair_to(&self, s: &HairSample, index: usize, light: &Light) -> f32 {
        let ray = || {
            let key = splitmix(((s.strand as u64) << 24) ^ s.vertex as u64 ^ 0x6C69_6768_7473);
            let r = uniforms(key, 0);
            in_cone(light.direction, light.angular_radius().cos(), r[0], r[1])
        };
        match &self.strands {
            // The skin's front clears most points without their ray, so it is drawn only if needed.
            Strands::Mapped(maps) => self.through_skin_and_map(s.position, ray, s.width.max(1e-6), &maps[index]),
            Strands::Traced(_) => self.from_hair(s, index, ray()),
        }
    }

    /// `E[max(0, n.w) V(w)]` over the cone of `light`, the `index`th (w uniform in solid angle,
    /// V the transmittance from skin vertex `vertex` at `position`, unit normal `n`), from
    /// `SKIN_SHADOW_RAYS` rays stratified over the cone: each ray's cosine times its
    /// transmittance, so that a broad light across the skin's horizon gives the skin the part of
    /// it above (its centre's cosine would give it nothing, or too little: the mean of a clamped
    /// cosine is more than the cosine of the mean), and where the fur passes more light, at
    /// higher elevations, the cosine is larger too. Rays below the horizon are not traced.
    pub fn skin_lit(&self, vertex: usize, position: Vec3, n: Vec3, index: usize, light: &Light) -> f32 {
        let c = light.angular_radius().cos();
        let key = splitmix(vertex as u64 ^ 0x736B_696E_7368);
        let mut sum = 0.0;
        for j in 0..SKIN_SHADOW_RAYS {
            let r = uniforms(key, j);
            let w = in_cone(light.direction, c, r[0], r[1]);
            let cos = n.dot(w);
            if cos > 0.0 {
                sum += cos * self.from_skin(position, index, w);
            }
        }
        sum / SKIN_SHADOW_RAYS as f32
    }

    /// Transmittance from hair sample `s` along unit `d` towards the `index`th light (a map
    /// looks up the strands along the light's axis).
    pub fn from_hair(&self, s: &HairSample, index: usize, d: Vec3) -> f32 {
        let tmin = s.width.max(1e-6);
        match &self.strands {
            Strands::Traced(hair) => {
                let skip = transmittance::own_spans(s.strand, s.span_start);
                let ray = transmittance::Ray { origin: s.position, dir: d, tmin, tmax: f32::INFINITY };
                transmittance::through_skin_and_hair(&self.skin, hair, ray, tmin, self.opacity, skip)
            }
            Strands::Mapped(maps) => self.through_skin_and_map(s.position, || d, tmin, &maps[index]),
        }
    }

    /// Transmittance from the skin point `position` along unit `d` towards the `index`th light.
    pub fn from_skin(&self, position: Vec3, index: usize, d: Vec3) -> f32 {
        match &self.strands {
            Strands::Traced(hair) => {
                let ray = transmittance::Ray { origin: position, dir: d, tmin: self.contact, tmax: f32::INFINITY };
                transmittance::through_skin_and_hair(&self.skin, hair, ray, self.contact, self.opacity, |_, _| false)
            }
            Strands::Mapped(maps) => self.through_skin_and_map(position, || d, self.contact, &maps[index]),
        }
    }

    /// 0 where the ray from `origin` along `d()` meets the skin beyond `contact` (traced unless
    /// the skin's front clears it; `d` is called only then), else the map's transmittance from
    /// `contact` nearer the light.
    fn through_skin_and_map(&self, origin: Vec3, d: impl FnOnce() -> Vec3, contact: f32, (map, front): &(DeepShadowMap, SkinFront)) -> f32 {
        if !front.clear(origin) && self.skin.blocks_from(origin, d(), contact) { 0.0 } else { map.transmittance(origin, contact) }
    }
}

/// The seed's method on the residual map plus the shadowed lights.
pub struct Lit<'a> {
    /// The seed's shader, its environment the residual's prefilter.
    residual: Prefiltering<'a>,
    lights: &'a [Light],
    shadows: &'a Shadows,
    /// Each light's widened specular exponent.
    widened: Vec<f32>,
}

impl<'a> Lit<'a> {
    /// `residual` plus `lights` shadowed by `shadows`, the specular kernel's exponent `exponent`.
    pub fn new(residual: Prefiltering<'a>, lights: &'a [Light], shadows: &'a Shadows, exponent: f32) -> Self {
        let widened = lights.iter().map(|l| widened_exponent(exponent, l.angular_radius())).collect();
        Lit { residual, lights, shadows, widened }
    }
}

impl Shader for Lit<'_> {
    fn hair(&self, s: &HairSample) -> Vec3 {
        let mut c = self.residual.hair(s);
        let (t, v) = (s.tangent.normalize_or(Vec3::Z), s.view.normalize_or(Vec3::Z));
        let material = &self.residual.material;
        for (index, (light, &widened)) in self.lights.iter().zip(&self.widened).enumerate() {
            // `light_hair`, its glint's quadrature left for the points the light reaches.
            let diffuse = light_hair_diffuse(light, material, t);
            let glint = has_glint(light, material, widened, t, v);
            if diffuse.max_element() > 0.0 || glint {
                let through = self.shadows.hair_to(s, index, light);
                if through > 0.0 {
                    let specular = if glint { light_hair_glint(light, material, widened, t, v) } else { Vec3::ZERO };
                    let lit = HairRadiance { diffuse, specular }.total();
                    if lit.max_element() > 0.0 {
                        c += lit * through;
                    }
                }
            }
        }
        c
    }

    fn skin(&self, index: usize, position: Vec3, n: Vec3) -> Vec3 {
        let mut c = self.residual.skin(index, position, n);
        for (l, light) in self.lights.iter().enumerate() {
            let lit = light_skin(light, self.residual.skin_colour);
            if lit.max_element() > 0.0 && above_horizon(light, n) {
                let through = self.shadows.skin_lit(index, position, n, l, light);
                if through > 0.0 {
                    c += lit * through;
                }
            }
        }
        c
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    /// A cone light of half-angle `alpha_deg` about `l` with radiance `radiance`.
    fn cone(l: Vec3, alpha_deg: f32, radiance: Vec3) -> Light {
        let solid_angle = std::f32::consts::TAU * (1.0 - alpha_deg.to_radians().cos());
        Light { direction: l.normalize(), solid_angle, radiance, power: (radiance * solid_angle).as_dvec3(), share: 1.0, texels: 1 }
    }

    /// In f64, by quadrature over the cone (uniform in cos theta and phi): the integral of
    /// `L f(w)` over the light's cone.
    fn over_cone(light: &Light, f: impl Fn(Vec3) -> f64) -> DVec3 {
        let l = light.direction;
        let (a, b) = l.any_orthonormal_pair();
        let c = f64::from(light.angular_radius()).cos();
        let (nt, np) = (200, 400);
        let mut sum = 0.0f64;
        for i in 0..nt {
            let cos_t = 1.0 - (1.0 - c) * (i as f64 + 0.5) / nt as f64;
            let sin_t = (1.0 - cos_t * cos_t).sqrt();
            for j in 0..np {
                let phi = std::f64::consts::TAU * (j as f64 + 0.5) / np as f64;
                let w = (a.as_dvec3() * (sin_t * phi.cos()) + b.as_dvec3() * (sin_t * phi.sin()) + l.as_dvec3() * cos_t).as_vec3();
                sum += f(w);
            }
        }
        let omega = std::f64::consts::TAU * (1.0 - c);
        light.radiance.as_dvec3() * (sum / (nt * np) as f64 * omega)
    }

    #[test]
    fn the_diffuse_of_a_light_is_the_kajiya_kay_integral_over_its_cone() {
        let material = Material { diffuse: Vec3::new(0.6, 0.5, 0.4), specular: Vec3::ZERO, normals: 8 };
        for alpha in [0.25f32, 2.5, 7.0] {
            let light = cone(Vec3::new(0.3, -0.5, 0.8), alpha, Vec3::new(400.0, 300.0, 200.0));
            for t in [Vec3::X, Vec3::new(0.2, 0.9, -0.3).normalize(), light.direction, (light.direction + Vec3::splat(0.02)).normalize()] {
                let got = light_hair(&light, &material, 20.0, t, Vec3::Y).diffuse.as_dvec3();
                let sine = |w: Vec3| f64::from(1.0 - w.dot(t).powi(2)).max(0.0).sqrt();
                let expect = over_cone(&light, sine) * material.diffuse.as_dvec3() / std::f64::consts::PI.powi(2);
                // sqrt(E[sin^2]) for E[sin]: exact off the axis; along it (a tangent inside the
                // light's cone), within 1 % of the light's largest diffuse (T across l).
                let scale = (light.power * material.diffuse.as_dvec3() / std::f64::consts::PI.powi(2)).max_element();
                let tol = if t.dot(light.direction) > 0.99 { 0.01 * scale } else { 2e-3 * expect.max_element() };
                assert!((got - expect).abs().max_element() <= tol, "alpha {alpha}, t {t}: {got} vs {expect}");
            }
        }
    }

    #[test]
    fn the_specular_of_a_light_is_the_cone_phong_lobe_integrated_over_its_disc() {
        let material = Material { diffuse: Vec3::ZERO, specular: Vec3::splat(0.5), normals: 8 };
        let t = Vec3::new(0.1, 0.2, 1.0).normalize();
        let v = Vec3::new(1.0, 0.3, -0.2).normalize();
        // Lights narrower and wider than the lobe (p = 1000 is a 1.8-degree lobe).
        for (alpha, p) in [(0.5f32, 20.0f32), (2.5, 20.0), (2.5, 100.0), (7.0, 40.0), (2.5, 1000.0), (7.0, 1000.0)] {
            // A light on the cone of mirror directions (the glint) and one off it.
            let on = (-v.dot(t) * t - (v - v.dot(t) * t)).normalize();
            for l in [on, (on + 0.15 * t.cross(on)).normalize()] {
                let light = cone(l, alpha, Vec3::splat(100.0));
                let got = light_hair(&light, &material, widened_exponent(p, light.angular_radius()), t, v).specular.x as f64;
                let expect = over_cone(&light, |w| f64::from(super::super::reference::cone_phong(t, v, w, p))).x * 0.5;
                assert!((got / expect - 1.0).abs() < 0.05, "alpha {alpha}, p {p}, l {l}: {got} vs {expect}");
            }
        }
    }

    #[test]
    fn directions_in_the_cone_are_inside_it_and_uniform_in_solid_angle() {
        let l = Vec3::new(0.2, -0.4, 0.9).normalize();
        let c = 3.0f32.to_radians().cos();
        let n = 4000;
        let (mut inner, mut mean) = (0, Vec3::ZERO);
        for j in 0..n {
            let r = uniforms(99, j);
            let d = in_cone(l, c, r[0], r[1]);
            assert!(d.dot(l) >= c - 1e-6 && (d.length() - 1.0).abs() < 1e-5, "{d}");
            // Half the solid angle lies within cos theta >= (1 + c) / 2.
            inner += usize::from(d.dot(l) >= 0.5 * (1.0 + c));
            mean += d;
        }
        assert!((inner as f32 / n as f32 - 0.5).abs() < 0.02, "{inner} of {n}");
        assert!(mean.normalize().dot(l) > 0.99999, "centred on the axis");
    }

    #[test]
    fn the_widened_exponent_has_its_limits() {
        // A point light: the lobe itself; a narrow light: the variances add; a wide one: the
        // semicircle law's peak 2 / (pi alpha) for the ridge, p' = 8 / (pi alpha^2).
        assert_eq!(widened_exponent(60.0, 0.0), 60.0);
        let (p, a) = (60.0f32, 0.002f32);
        assert!((widened_exponent(p, a) / (1.0 / (1.0 / p + a * a / 4.0)) - 1.0).abs() < 1e-4);
        let (p, a) = (1e6f32, 0.1f32);
        let wide = 8.0 / (std::f32::consts::PI * a * a);
        assert!((widened_exponent(p, a) / wide - 1.0).abs() < 0.02, "{} vs {wide}", widened_exponent(p, a));
        assert!(widened_exponent(100.0, 0.05) < 100.0 && widened_exponent(100.0, 0.1) < widened_exponent(100.0, 0.05));
    }

    #[test]
    fn skin_gets_the_mean_clamped_cosine_of_its_cone_even_across_its_horizon() {
        // Nothing shadows a point 100 above a small torus, its strand far off: the mean of
        // `skin_lit` over many vertices (each its own stratified rays) is `E[max(0, n.w)]` over
        // the cone, against an f64 quadrature.
        let hair = Hair::from_strands(&[vec![Vec3::new(50.0, 0.0, 0.0), Vec3::new(51.0, 0.0, 0.0)]], 0.01);
        let skin = crate::skin::Mesh::torus(1.0, 0.3, 8, 6);
        let shadows = Shadows::new(&hair, &skin, 0.85);
        let (p, n) = (Vec3::new(0.0, 0.0, 100.0), Vec3::Z);
        let below = 5f32.to_radians();
        for (axis, alpha) in [(Vec3::new(below.cos(), 0.0, -below.sin()), 20.0), (Vec3::new(0.0, 0.6, 0.8), 10.0)] {
            let light = cone(axis, alpha, Vec3::ONE);
            assert!(above_horizon(&light, n));
            let expect = over_cone(&light, |w| f64::from(n.dot(w).max(0.0))).x / light.power.x;
            let vertices = 4000;
            let got = (0..vertices).map(|v| f64::from(shadows.skin_lit(v, p, n, 0, &light))).sum::<f64>() / vertices as f64;
            assert!((got / expect - 1.0).abs() < 0.03, "axis {axis:?}: {got} against {expect}");
            assert_eq!(light_skin(&light, Vec3::splat(0.5)), Vec3::splat(0.5) * light.power.as_vec3() / PI);
        }
        // The first cone's axis is under the horizon: its cosine alone gave that skin nothing.
        assert!(Vec3::new(below.cos(), 0.0, -below.sin()).dot(n) < 0.0);
        // A cone wholly under the horizon gives nothing and traces nothing.
        let under = cone(Vec3::new(0.0, 0.8, -0.6), 20.0, Vec3::ONE);
        assert!(!above_horizon(&under, n));
        assert_eq!(shadows.skin_lit(0, p, n, 0, &under), 0.0);
    }

    #[test]
    fn a_hair_point_is_not_shadowed_by_its_own_span_but_by_another_strand() {
        // Strand 0 along x through the origin, strand 1 along y at z = 1 above it.
        let hair = Hair::from_strands(
            &[
                vec![Vec3::new(-1.0, 0.0, 0.0), Vec3::new(0.0, 0.0, 0.0), Vec3::new(1.0, 0.0, 0.0)],
                vec![Vec3::new(0.0, -1.0, 1.0), Vec3::new(0.0, 1.0, 1.0)],
            ],
            0.05,
        );
        let skin = crate::skin::Mesh::torus(10.0, 0.5, 8, 6);
        let shadows = Shadows::new(&hair, &skin, 0.85);
        // A point on strand 0's first span, inside its capsule.
        let s = HairSample { position: Vec3::new(-0.01, 0.0, 0.0), tangent: Vec3::X, view: Vec3::Y, n_o: Vec3::Z, h_o: 0.5, strand: 0, span_start: 0, vertex: 0, width: 0.05 };
        // Down and sideways (out through its own capsules only): unshadowed.
        assert_eq!(shadows.from_hair(&s, 0, Vec3::new(0.0, -0.6, -0.8)), 1.0);
        // Straight up, through strand 1: one crossing.
        assert!((shadows.from_hair(&s, 0, Vec3::Z) - 0.15).abs() < 1e-6);
        // Along its own strand past the skipped spans: strand 0 has no third span, so nothing
        // (rising a little, so as to pass over the skin's far wall).
        assert_eq!(shadows.from_hair(&s, 0, Vec3::new(1.0, 0.0, 0.1).normalize()), 1.0);
        // Exactly along x the skin's inner wall, at x = 9.5, stops it: the skin is traced along
        // the axes too (obvhs's binary tree missed this hit).
        assert_eq!(shadows.from_hair(&s, 0, Vec3::X), 0.0);
    }

    #[test]
    fn a_strand_between_the_point_and_the_light_shadows_it_by_its_opacity() {
        // One strand along x at z = 1 above a skin point at the origin, a light straight up.
        let hair = Hair::from_strands(&[vec![Vec3::new(-1.0, 0.0, 1.0), Vec3::new(1.0, 0.0, 1.0)]], 0.05);
        let skin = crate::skin::Mesh::torus(10.0, 0.5, 8, 6);
        let shadows = Shadows::new(&hair, &skin, 0.85);
        // Away from the torus (whose tube lies at radius 10 in the z = 0 plane).
        assert!((shadows.from_skin(Vec3::ZERO, 0, Vec3::Z) - 0.15).abs() < 1e-6);
        assert_eq!(shadows.from_skin(Vec3::ZERO, 0, Vec3::new(0.0, 0.6, 0.8)), 1.0);
        // The torus's tube blocks a ray aimed into it.
        assert_eq!(shadows.from_skin(Vec3::new(5.0, 0.3, 0.1), 0, Vec3::X), 0.0);
    }
}
