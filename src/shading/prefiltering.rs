//! The seed's shader: Kajiya-Kay over K shading normals against the prefiltered cube maps, each
//! lookup weighted by the virtual-sphere visibility (`shade_hair`, `shade_skin`); calibrated skin
//! through the slab lobe's map about each vertex's bent normal (`Prefiltering::skin_bent`).
//!
//! Each strand's set of normals is turned by its own phase, `weyl(strand + 1) 2 pi / K` (a
//! golden-ratio sequence over the strands), so that a sharp highlight falling between two of the K
//! directions shows on some strands instead of vanishing from all of them.

use super::{HairSample, Material, Shader, shade_hair, shade_skin, skin_visibility};
use crate::environment::prefilter::Prefiltered;
use crate::occlusion;
use glam::Vec3;

/// The seed's method as a `Shader`.
pub struct Prefiltering<'a> {
    pub env: &'a Prefiltered,
    pub material: Material,
    pub occlusion: occlusion::Params,
    pub skin_colour: Vec3,
    /// The skin's calibrated cosine-weighted visibility per vertex (`bake::calibrate`); `None`
    /// (or a vertex beyond it): the model's visibility on the inner sphere along the normal.
    pub skin_visibility: Option<&'a [f32]>,
    /// The environment through the skin's shading lobe (`environment::prefilter::slab_lobe`),
    /// where the calibration traced one steeper than the cosine; `None`: the diffuse map.
    pub skin_lobe: Option<&'a crate::environment::cube::CubeMap>,
    /// The skin's calibrated bent normals per vertex and the normals of the pose they were traced
    /// in (`bake::calibrate::SkinCalibration::bent`): the lobe is looked up along the bent
    /// normal, turned by the rotation that takes the traced normal to the vertex's normal now
    /// (the skin's own turn, on animated frames). `None` (or a vertex beyond them): the normal.
    pub skin_bent: Option<(&'a [Vec3], &'a [Vec3])>,
}

impl Prefiltering<'_> {
    /// The axis of skin vertex `index`'s lobe when its normal is `n`.
    fn skin_axis(&self, index: usize, n: Vec3) -> Vec3 {
        // A degenerate normal (a collapsed triangle's) has no turn to follow.
        let Some((bent, traced)) = self.skin_bent.filter(|_| n.length_squared() > 0.25) else { return n };
        match (bent.get(index), traced.get(index)) {
            (Some(&b), Some(&t)) if t == n => b,
            (Some(&b), Some(&t)) => (glam::Quat::from_rotation_arc(t.normalize_or(n), n) * b).normalize_or(n),
            _ => n,
        }
    }
}

/// A deterministic value in [0,1) per strand: the rotation of the strand's shading normals, as a
/// fraction of their spacing.
pub fn strand_phase(strand: usize) -> f32 {
    crate::sampling::weyl(strand as f64 + 1.0) as f32
}

impl Shader for Prefiltering<'_> {
    fn hair(&self, s: &HairSample) -> Vec3 {
        let phase = strand_phase(s.strand) * std::f32::consts::TAU / self.material.normals.max(1) as f32;
        shade_hair(self.env, &self.material, &self.occlusion, &s.point(phase)).total()
    }

    fn skin(&self, index: usize, _: Vec3, n: Vec3) -> Vec3 {
        // Calibrated: the vertex's cosine-weighted mean visibility times the environment through
        // the skin's lobe (the fur passes light along the normal and stops it at the horizon;
        // `bake::calibrate::skin_depth`), or through the diffuse map D, about the vertex's bent
        // normal (the direction its light comes from) where the bake traced one.
        let v = self.skin_visibility.and_then(|v| v.get(index).copied()).unwrap_or_else(|| skin_visibility(&self.occlusion, n));
        let axis = self.skin_axis(index, n);
        match self.skin_lobe {
            Some(lobe) => self.skin_colour * lobe.lookup(axis) * v,
            None => shade_skin(self.env, self.skin_colour, v, axis),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::environment::{LatLong, prefilter};
    use glam::Quat;

    #[test]
    fn the_skin_is_looked_up_about_its_bent_normal_turned_with_the_skin() {
        // An environment lit only towards +x: what a vertex sees tells where it looked.
        let env = prefilter::prefilter(&LatLong::from_fn(64, 32, |d| Vec3::splat(d.x.max(0.0))), prefilter::Params { diffuse_size: 8, specular_size: 4, exponent: 20.0 });
        let bent = [Vec3::new(0.6, 0.0, 0.8), Vec3::Z];
        let traced = [Vec3::Z, Vec3::Z];
        let shader = |skin_bent| Prefiltering {
            env: &env,
            material: Material { diffuse: Vec3::ONE, specular: Vec3::ZERO, normals: 4 },
            occlusion: occlusion::Params { rho: 2.0, inner_radius: 0.4 },
            skin_colour: Vec3::ONE,
            skin_visibility: Some(&[0.5, 0.5]),
            skin_lobe: None,
            skin_bent,
        };
        let with = shader(Some((&bent[..], &traced[..])));
        // At the pose it was traced in, the bent normal itself; without, or beyond, the normal.
        assert_eq!(with.skin_axis(0, Vec3::Z), bent[0]);
        assert_eq!(with.skin_axis(1, Vec3::Z), Vec3::Z);
        assert_eq!(with.skin_axis(5, Vec3::Y), Vec3::Y);
        assert_eq!(shader(None).skin_axis(0, Vec3::Y), Vec3::Y);
        // A zero normal (a collapsed triangle's) stays what it is, and shades finite.
        assert_eq!(with.skin_axis(0, Vec3::ZERO), Vec3::ZERO);
        assert!(with.skin(0, Vec3::ZERO, Vec3::ZERO).is_finite());
        assert_eq!(with.skin(0, Vec3::ZERO, Vec3::Z), 0.5 * env.diffuse(bent[0]));
        assert!(with.skin(0, Vec3::ZERO, Vec3::Z).x > 1.2 * shader(None).skin(0, Vec3::ZERO, Vec3::Z).x, "it sees more of the light at +x");
        // The skin turned (normal +z to -y, about x): the bent normal turns with it, keeping its
        // angle to the normal and its side.
        let turn = Quat::from_rotation_x(std::f32::consts::FRAC_PI_2);
        let n = turn * Vec3::Z;
        let axis = with.skin_axis(0, n);
        assert!(axis.distance(turn * bent[0]) < 1e-6, "{axis}");
        assert!((axis.dot(n) - 0.8).abs() < 1e-6);
    }
}
