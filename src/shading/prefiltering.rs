//! The seed's shader: Kajiya-Kay over K shading normals against the prefiltered cube maps, each
//! lookup weighted by the virtual-sphere visibility (`shade_hair`, `shade_skin`).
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
        // Calibrated: Lambertian skin under a visibility that barely depends on direction, D(n)
        // times the vertex's cosine-weighted mean.
        let v = self.skin_visibility.and_then(|v| v.get(index).copied()).unwrap_or_else(|| skin_visibility(&self.occlusion, n));
        shade_skin(self.env, self.skin_colour, v, n)
    }
}
