//! The whole frame from a built scene, stage by stage, with the time of each: the skin source of
//! N_O and h_O, the prefilter, and the render. The CLI and (later) the service call this; it does
//! no I/O.

use crate::accel::SkinBvh;
use crate::bake::{Attributes, nearest_skin};
use crate::environment::prefilter::{self, Prefiltered};
use crate::render::{self, Frame, RenderStats, Stage};
use crate::scene::Scene;
use std::time::{Duration, Instant};

/// Times of the stages of one frame.
#[derive(Clone, Debug, Default)]
pub struct Timings {
    pub skin_bvh: Duration,
    pub skin_source: Duration,
    pub prefilter: Duration,
    pub render: RenderStats,
}

/// N_O and h_O from the nearest skin point for every CP; returns the attributes, the layer
/// thickness used and the time of the BVH build and of the queries.
pub fn skin_source(scene: &Scene) -> (Attributes, f32, Duration, Duration) {
    let t = Instant::now();
    let bvh = SkinBvh::new(&scene.skin);
    let build = t.elapsed();
    let t = Instant::now();
    let out = nearest_skin::compute(
        &scene.hair,
        &scene.skin,
        &bvh,
        nearest_skin::Params { inner_radius: scene.occlusion.inner_radius, layer_thickness: scene.layer_thickness },
    );
    (out.attributes, out.layer_thickness, build, t.elapsed())
}

/// Prefilters the scene's environment with the scene's kernels.
pub fn prefilter(scene: &Scene) -> Prefiltered {
    prefilter::prefilter(&scene.environment, scene.prefilter)
}

/// Skin source, prefilter and render of one frame.
pub fn frame(scene: &Scene, progress: &(dyn Fn(Stage, u64, u64) + Sync)) -> (Frame, Timings) {
    let (attributes, _, skin_bvh, skin_source) = skin_source(scene);
    let t = Instant::now();
    let env = prefilter(scene);
    let prefilter = t.elapsed();
    let (frame, render) = render::render(scene, &attributes, &env, progress);
    (frame, Timings { skin_bvh, skin_source, prefilter, render })
}
