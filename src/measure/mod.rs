//! Measurement: what accuracy costs in time, measured side by side in one run (the machines are
//! shared and noisy, so only ratios within a run mean much). Kept apart from the product's paths,
//! and built on the same recipe (`pipeline::Session`) the product uses.
//!
//! - `accuracy`: the ladder from the reference renderer to the seed's method (`bench accuracy`);
//! - `bake`: the ray-traced bake's K, stride, AO radius and traversal (`bench bake`);
//! - `animation`: rotated N_O against re-baking each frame (`bench animation`);
//! - `frame`: a re-shade's stages, the plan cache and the parallel output (`bench frame`);
//! - `split`: where the default path's error falls, hair / skin / frame, over grooms and
//!   lightings (`bench split`);
//! - `speed`: the whole commands side by side, and Blender Cycles on the same scene (`bench
//!   speed`);
//! - `plot`: the error-against-time plots;
//! - `docs`: the README's generated blocks (`bench docs` runs all of the above that the README
//!   and `docs/` show).
//!
//! The service's load benchmark (`bench service`) lives with the service (`service::bench`).

pub mod accuracy;
pub mod animation;
pub mod bake;
pub mod docs;
pub mod frame;
pub mod plot;
pub mod speed;
pub mod split;

use crate::bake::Attributes;

/// Mean N_O angle (degrees) and mean |dh_O| between two attribute sets of the same CPs.
pub fn attribute_errors(a: &Attributes, b: &Attributes) -> (f64, f64) {
    let n = a.len().max(1) as f64;
    let angle = (0..a.len()).map(|i| f64::from(a.n_o[i].angle_between(b.n_o[i]))).sum::<f64>() / n;
    let dh = (0..a.len()).map(|i| f64::from((a.h_o[i] - b.h_o[i]).abs())).sum::<f64>() / n;
    (angle.to_degrees(), dh)
}
