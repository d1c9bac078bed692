//! What a ray sees through the hair and skin: 0 if it meets the skin, otherwise the product
//! `prod (1 - alpha)` over the strand capsules it crosses, `alpha` the strand opacity (the
//! fraction of light one crossing stops; the width enters through the capsule the ray must pass
//! through). One function for the ray-traced bake and the reference renderer, so that the two
//! agree on what a strand blocks.
//!
//! The traversal stops once the product falls below `MIN_TRANSMITTANCE`, and the ray then counts
//! as blocked (0). The cut-off is 1e-3: it bounds the bias of a cut ray to a thousandth of the
//! light it could carry, far below the reference's own noise (a few per cent at 128 samples) and
//! the bake's (10 degrees of N_O at 64 rays), while stopping dense fur after four crossings at the
//! default opacity 0.85 instead of five.

use crate::accel::{HairBvh, SkinBvh};
use crate::skin::Mesh;
use glam::Vec3;

/// Transmittance below which a ray counts as blocked.
pub const MIN_TRANSMITTANCE: f32 = 1e-3;

/// How far from a skin point its rays ignore the skin (its own contact with the surface), for a
/// skin whose largest coordinate magnitude is `extent`.
pub fn skin_contact(extent: f32) -> f32 {
    1e-4 * extent.max(1e-3)
}

/// `skin_contact` of `mesh`'s own extent.
pub fn skin_contact_of(mesh: &Mesh) -> f32 {
    skin_contact(mesh.positions.iter().fold(0.0f32, |m, p| m.max(p.abs().max_element())))
}

/// The capsules a ray from a hair point skips (`skip(strand, index)`): the point's own span,
/// starting at CP `span_start`, and its two neighbours on strand `strand`, the strand it sits on.
pub fn own_spans(strand: usize, span_start: usize) -> impl Fn(u32, u32) -> bool + Copy {
    let (own, start) = (strand as u32, span_start as u32);
    move |strand: u32, index: u32| strand == own && index + 1 >= start && index <= start + 1
}

/// A ray segment: from `origin` along unit `dir`, between distances `tmin` and `tmax`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ray {
    pub origin: Vec3,
    pub dir: Vec3,
    pub tmin: f32,
    pub tmax: f32,
}

/// Transmittance along `ray` through the hair, each crossed capsule multiplying it by
/// `1 - alpha` (`alpha` clamped to [0,1]), skipping the capsules `skip(strand, index)` names (a
/// point's own strand). Returns the transmittance (0 once it fell below `MIN_TRANSMITTANCE`) and
/// the number of capsules crossed.
pub fn through_hair(hair: &HairBvh, ray: Ray, alpha: f32, skip: impl Fn(u32, u32) -> bool) -> (f32, u64) {
    let alpha = alpha.clamp(0.0, 1.0);
    let mut transmit = 1.0f32;
    let mut crossings = 0u64;
    hair.for_each_crossing(ray.origin, ray.dir, ray.tmin, ray.tmax, |c, _| {
        if skip(c.strand, c.index) {
            return true;
        }
        crossings += 1;
        transmit *= 1.0 - alpha;
        transmit >= MIN_TRANSMITTANCE
    });
    (if transmit >= MIN_TRANSMITTANCE { transmit } else { 0.0 }, crossings)
}

/// As `through_hair`, after the skin: 0 if the ray meets the skin at any distance beyond
/// `contact` (a point's own contact with the surface is not a hit).
pub fn through_skin_and_hair(skin: &SkinBvh, hair: &HairBvh, ray: Ray, contact: f32, alpha: f32, skip: impl Fn(u32, u32) -> bool) -> f32 {
    if skin.blocks_from(ray.origin, ray.dir, contact) {
        return 0.0;
    }
    through_hair(hair, ray, alpha, skip).0
}
