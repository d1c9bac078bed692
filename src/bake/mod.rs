//! Sources of the per-CP occlusion attributes N_O (unit occlusion normal) and h_O (occlusion
//! height in [0,1]).
//!
//! - `nearest_skin`: the seed's short-hair source, from the nearest skin point;
//! - `raytrace`: the long-hair source, ray-traced volumetric ambient occlusion with bent normals,
//!   with h_O fitted to the measured unoccluded fraction (`fit`).
//!
//! Invariant: every source returns one finite unit N_O and one h_O in [0,1] per CP, whatever the
//! geometry (CPs inside the skin, coincident CPs, empty grooms).

pub mod calibrate;
pub mod exposure;
pub mod file;
pub mod fit;
pub mod nearest_skin;
pub mod raytrace;
pub mod transmittance;

use glam::Vec3;

/// Per-CP occlusion attributes, indexed like `Hair::points`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Attributes {
    pub n_o: Vec<Vec3>,
    pub h_o: Vec<f32>,
}

impl Attributes {
    pub fn len(&self) -> usize {
        self.h_o.len()
    }

    pub fn is_empty(&self) -> bool {
        self.h_o.is_empty()
    }

    /// N_O = +z and h_O = 0 for `n` CPs: for shaders that ignore the attributes.
    pub fn placeholder(n: usize) -> Self {
        Attributes { n_o: vec![glam::Vec3::Z; n], h_o: vec![0.0; n] }
    }
}

use crate::skin::Mesh;
use crate::strands::Hair;

/// Where N_O and h_O come from: asked for (`Auto` included), or as a bake resolved it (never
/// `Auto`: `choose` resolves it, and a bake file holds only the other two). On the wire and on
/// the command line: `skin`, `raytrace`, `auto`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    /// The nearest skin point (short hair).
    Skin,
    /// Ray-traced bent-normal volumetric occlusion (long hair).
    Raytrace,
    /// Skin for short hair, ray tracing for long hair, by [`AUTO_SHORT_HAIR`].
    Auto,
}

impl Source {
    pub const ALL: [Source; 3] = [Source::Skin, Source::Raytrace, Source::Auto];

    pub fn name(self) -> &'static str {
        match self {
            Source::Skin => "skin",
            Source::Raytrace => "raytrace",
            Source::Auto => "auto",
        }
    }

    pub fn parse(name: &str) -> Option<Source> {
        Source::ALL.into_iter().find(|s| s.name() == name)
    }
}

/// `auto` takes the skin source when the mean strand length is at most this fraction of the
/// skin's equivalent radius `sqrt(area / 4 pi)` (the radius of a sphere of the same area): then
/// the fur is a thin layer that follows the skin, and the nearest skin point describes its
/// occlusion. Longer hair leaves the skin's neighbourhood and needs ray tracing.
pub const AUTO_SHORT_HAIR: f32 = 0.25;

/// The source a request resolves to, and why.
#[derive(Clone, Debug, PartialEq)]
pub struct Choice {
    /// `Skin` or `Raytrace`.
    pub source: Source,
    pub reason: String,
}

/// Mean chord length of the strands (0 for no strands).
pub fn mean_strand_length(hair: &Hair) -> f32 {
    if hair.n_strands() == 0 {
        return 0.0;
    }
    let total: f64 = (0..hair.n_strands())
        .map(|s| hair.strand(s).windows(2).map(|w| f64::from(w[0].distance(w[1]))).sum::<f64>())
        .sum();
    (total / hair.n_strands() as f64) as f32
}

/// Resolves `source` for this groom and skin.
pub fn choose(source: Source, hair: &Hair, skin: &Mesh) -> Choice {
    match source {
        Source::Skin => Choice { source: Source::Skin, reason: "requested".into() },
        Source::Raytrace => Choice { source: Source::Raytrace, reason: "requested".into() },
        Source::Auto => {
            let area: f64 = (0..skin.triangles.len()).map(|t| f64::from(skin.area(t))).sum();
            let radius = (area / (4.0 * std::f64::consts::PI)).sqrt() as f32;
            let length = mean_strand_length(hair);
            let ratio = if radius > 0.0 { length / radius } else { f32::INFINITY };
            let short = ratio <= AUTO_SHORT_HAIR;
            Choice {
                source: if short { Source::Skin } else { Source::Raytrace },
                reason: format!(
                    "mean strand length {length:.3} is {:.0} % of the skin's equivalent radius {radius:.3}; \
                     up to {:.0} % is short hair: {}",
                    100.0 * ratio,
                    100.0 * AUTO_SHORT_HAIR,
                    if short { "nearest skin point" } else { "ray tracing" }
                ),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    #[test]
    fn auto_picks_skin_for_short_fur_and_ray_tracing_for_long_hair() {
        let skin = Mesh::sphere(1.0, 32, 16);
        let short = Hair::from_strands(&[vec![Vec3::Z, Vec3::Z * 1.1]], 0.01);
        let long = Hair::from_strands(&[vec![Vec3::Z, Vec3::Z * 1.5, Vec3::Z * 2.0]], 0.01);
        assert_eq!(choose(Source::Auto, &short, &skin).source, Source::Skin);
        let c = choose(Source::Auto, &long, &skin);
        assert_eq!(c.source, Source::Raytrace);
        assert!(c.reason.contains("ray tracing"), "{}", c.reason);
        assert_eq!(choose(Source::Skin, &long, &skin).source, Source::Skin);
    }

    #[test]
    fn the_auto_threshold_is_a_quarter_of_the_equivalent_radius() {
        // Strands of length 0.24 and 0.26 against the equivalent radius of the mesh (computed
        // here from its area), either side of AUTO_SHORT_HAIR = 0.25.
        let skin = Mesh::sphere(1.0, 32, 16);
        let area: f64 = (0..skin.triangles.len()).map(|t| f64::from(skin.area(t))).sum();
        let radius = (area / (4.0 * std::f64::consts::PI)).sqrt() as f32;
        let of = |ratio: f32| Hair::from_strands(&[vec![Vec3::Z, Vec3::Z * (1.0 + ratio * radius)]], 0.01);
        assert_eq!(choose(Source::Auto, &of(0.24), &skin).source, Source::Skin);
        let c = choose(Source::Auto, &of(0.26), &skin);
        assert_eq!(c.source, Source::Raytrace);
        assert!(c.reason.contains("26 %") && c.reason.contains("up to 25 %"), "{}", c.reason);
        // No skin area: nothing is short.
        let flat = Mesh { positions: vec![Vec3::ZERO; 3], normals: vec![Vec3::Z; 3], triangles: vec![[0, 1, 2]] };
        assert_eq!(choose(Source::Auto, &of(0.01), &flat).source, Source::Raytrace);
    }
}
