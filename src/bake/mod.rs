//! Sources of the per-CP occlusion attributes N_O (unit occlusion normal) and h_O (occlusion
//! height in [0,1]).
//!
//! - `nearest_skin`: the seed's short-hair source, from the nearest skin point;
//! - `raytrace`: the long-hair source, ray-traced volumetric ambient occlusion with bent normals,
//!   with h_O fitted to the measured unoccluded fraction (`fit`).
//!
//! Invariant: every source returns one finite unit N_O and one h_O in [0,1] per CP, whatever the
//! geometry (CPs inside the skin, coincident CPs, empty grooms).

pub mod fit;
pub mod nearest_skin;
pub mod raytrace;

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
}
