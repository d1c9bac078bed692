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
    let (frame, timings) = frame_with(scene, &attributes, progress);
    (frame, Timings { skin_bvh, skin_source, ..timings })
}

/// How to bake.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BakeOptions {
    pub source: crate::bake::Source,
    /// K rays per CP for the ray-traced source.
    pub rays: u32,
    /// AO radius of the ray-traced source, world units (`f32::INFINITY` for none).
    pub ao_radius: f32,
    /// Trace every `stride`-th CP of a strand and interpolate the rest (1: trace all).
    pub stride: u32,
}

impl Default for BakeOptions {
    fn default() -> Self {
        BakeOptions { source: crate::bake::Source::Auto, rays: 64, ao_radius: f32::INFINITY, stride: 1 }
    }
}

/// What a bake did, for its summary.
#[derive(Clone, Debug)]
pub struct BakeReport {
    pub choice: crate::bake::Choice,
    pub build: Duration,
    pub trace: Duration,
    /// Rays cast (0 for the skin source).
    pub rays: u64,
    pub hair_crossings: u64,
    pub skin_blocked: u64,
    pub fallback_normals: u64,
    pub table_error: f32,
}

/// Computes the attributes with the chosen source and packs them as a bake of this scene.
pub fn bake(
    scene: &Scene,
    options: &BakeOptions,
    progress: &(dyn Fn(u64, u64) + Sync),
    cancel: &std::sync::atomic::AtomicBool,
) -> Result<(crate::bake::file::Bake, BakeReport), crate::bake::raytrace::Cancelled> {
    use crate::bake::file::{Bake, BakeInfo, SourceKind};
    let choice = crate::bake::choose(options.source, &scene.hair, &scene.skin);
    let mut info = BakeInfo {
        source: choice.source,
        scene_hash: scene.bake_hash,
        rays: 0,
        rho: scene.occlusion.rho,
        inner_radius: scene.occlusion.inner_radius,
        ao_radius: 0.0,
        opacity: scene.hair_opacity,
        layer_thickness: 0.0,
        mean_residual: 0.0,
        max_residual: 0.0,
    };
    let t = Instant::now();
    let (attributes, report) = match choice.source {
        SourceKind::Skin => {
            let (attributes, thickness, build, query) = skin_source(scene);
            info.layer_thickness = thickness;
            progress(scene.hair.n_points() as u64, scene.hair.n_points() as u64);
            let report = BakeReport {
                choice: choice.clone(),
                build,
                trace: query,
                rays: 0,
                hair_crossings: 0,
                skin_blocked: 0,
                fallback_normals: 0,
                table_error: 0.0,
            };
            (attributes, report)
        }
        SourceKind::Raytrace => {
            let skin_bvh = SkinBvh::new(&scene.skin);
            let hair_bvh = crate::accel::HairBvh::new(&scene.hair);
            let build = t.elapsed();
            let t = Instant::now();
            let params = crate::bake::raytrace::Params {
                rays: options.rays.max(1),
                ao_radius: options.ao_radius,
                opacity: scene.hair_opacity,
                min_transmittance: 1e-3,
                rho: scene.occlusion.rho,
                inner_radius: scene.occlusion.inner_radius,
                direction_frame: glam::Quat::IDENTITY,
            };
            let out = crate::bake::raytrace::bake_strided(
                &scene.hair,
                &scene.skin,
                &skin_bvh,
                &hair_bvh,
                &params,
                options.stride.max(1) as usize,
                progress,
                cancel,
            )?;
            info.rays = params.rays;
            info.ao_radius = params.ao_radius;
            let n = out.residual.len().max(1) as f64;
            info.mean_residual = (out.residual.iter().map(|&r| f64::from(r)).sum::<f64>() / n) as f32;
            info.max_residual = out.residual.iter().cloned().fold(0.0, f32::max);
            let report = BakeReport {
                choice: choice.clone(),
                build,
                trace: t.elapsed(),
                rays: out.rays,
                hair_crossings: out.hair_crossings,
                skin_blocked: out.skin_blocked,
                fallback_normals: out.fallback_normals,
                table_error: out.table_error,
            };
            (out.attributes, report)
        }
    };
    let bake = Bake { info, starts: scene.hair.starts.clone(), positions: scene.hair.points.clone(), attributes };
    Ok((bake, report))
}

/// Why a bake cannot be used with a scene.
#[derive(Debug, thiserror::Error)]
pub enum BakeMismatch {
    #[error(transparent)]
    File(#[from] crate::bake::file::BakeFileError),
    #[error("the bake has {bake} strands / {bake_points} control points but the scene has {scene} / {scene_points}: re-bake")]
    Layout { bake: usize, bake_points: usize, scene: usize, scene_points: usize },
    #[error("the bake's control point {0} is not where the scene's is (the groom changed): re-bake")]
    Moved(usize),
    #[error("the bake traced strands of opacity {bake}, the scene's are {scene}: re-bake")]
    Opacity { bake: f32, scene: f32 },
}

/// Decodes a bake file's bytes for `scene`: checks the file, the scene hash, the strand layout,
/// the CP positions and (for a ray-traced bake) the strand opacity it traced.
pub fn bake_for_scene(bytes: &[u8], scene: &Scene) -> Result<crate::bake::file::Bake, BakeMismatch> {
    let bake = crate::bake::file::decode(bytes, Some(&scene.bake_hash))?;
    if bake.starts != scene.hair.starts {
        return Err(BakeMismatch::Layout {
            bake: bake.starts.len().saturating_sub(1),
            bake_points: bake.positions.len(),
            scene: scene.hair.n_strands(),
            scene_points: scene.hair.n_points(),
        });
    }
    if let Some(i) = (0..bake.positions.len()).find(|&i| bake.positions[i] != scene.hair.points[i]) {
        return Err(BakeMismatch::Moved(i));
    }
    if bake.info.source == crate::bake::file::SourceKind::Raytrace && bake.info.opacity != scene.hair_opacity {
        return Err(BakeMismatch::Opacity { bake: bake.info.opacity, scene: scene.hair_opacity });
    }
    Ok(bake)
}

/// Prefilter and render of one frame with attributes already computed (a loaded bake).
pub fn frame_with(scene: &Scene, attributes: &Attributes, progress: &(dyn Fn(Stage, u64, u64) + Sync)) -> (Frame, Timings) {
    let t = Instant::now();
    let env = prefilter(scene);
    let prefilter = t.elapsed();
    let (frame, render) = render::render(scene, attributes, &env, progress);
    (frame, Timings { prefilter, render, ..Default::default() })
}

/// A shot: attributes baked at one frame, re-posed for every other frame by the seed's rule
/// (h_O kept, N_O rotated with the skin). Never modifies the bake.
pub struct Shot<'a> {
    scene: &'a Scene,
    binding: crate::animation::Binding,
    bake_mesh: crate::skin::Mesh,
    bake_hair: crate::strands::Hair,
    attributes: &'a Attributes,
}

/// Where a frame's time went.
#[derive(Clone, Debug, Default)]
pub struct FrameTimings {
    /// Posing the skin and computing each strand's rotation.
    pub deform: Duration,
    /// Moving the strands and rotating N_O.
    pub rotate: Duration,
    pub render: RenderStats,
}

impl<'a> Shot<'a> {
    /// `attributes` were baked at `bake_frame` (`None`: the rest pose) of the scene's motion.
    pub fn new(scene: &'a Scene, attributes: &'a Attributes, bake_frame: Option<u32>) -> Self {
        Self::with_binding(scene, attributes, bake_frame, Self::bind(scene))
    }

    /// Each strand's root on the rest skin (what `new` computes; keep it to make many shots of
    /// one scene).
    pub fn bind(scene: &Scene) -> crate::animation::Binding {
        crate::animation::bind(&scene.hair, &SkinBvh::new(&scene.skin))
    }

    /// As `new`, with the binding of `Shot::bind(scene)`.
    pub fn with_binding(scene: &'a Scene, attributes: &'a Attributes, bake_frame: Option<u32>, binding: crate::animation::Binding) -> Self {
        let bake_mesh = Self::pose(scene, bake_frame);
        let bake_hair = crate::animation::StrandMotion::between(&binding, &scene.skin, &bake_mesh).move_hair(&scene.hair);
        Shot { scene, binding, bake_mesh, bake_hair, attributes }
    }

    /// The scene with its skin and hair posed at `frame` (to bake at that frame), for the
    /// binding of `Shot::bind(scene)`.
    pub fn posed_scene(scene: &Scene, binding: &crate::animation::Binding, frame: Option<u32>) -> Scene {
        let mesh = Self::pose(scene, frame);
        let hair = crate::animation::StrandMotion::between(binding, &scene.skin, &mesh).move_hair(&scene.hair);
        Scene { skin: mesh, hair, ..scene.clone() }
    }

    /// The skin at `frame` (`None`: the rest pose).
    pub fn pose(scene: &Scene, frame: Option<u32>) -> crate::skin::Mesh {
        match (&scene.motion, frame) {
            (Some(m), Some(f)) => m.mesh_at(&scene.skin, f),
            _ => scene.skin.clone(),
        }
    }

    /// The scene posed at `frame`, with the hair's attributes rotated to it.
    pub fn frame(&self, frame: Option<u32>) -> (Scene, Attributes, FrameTimings) {
        let t = Instant::now();
        let mesh = Self::pose(self.scene, frame);
        let motion = crate::animation::StrandMotion::between(&self.binding, &self.bake_mesh, &mesh);
        let deform = t.elapsed();
        let t = Instant::now();
        let hair = motion.move_hair(&self.bake_hair);
        let attributes = motion.rotate(&self.bake_hair, self.attributes);
        let rotate = t.elapsed();
        let scene = Scene { skin: mesh, hair, ..self.scene.clone() };
        (scene, attributes, FrameTimings { deform, rotate, ..Default::default() })
    }

    /// Renders `frame` with a prefiltered environment (shared by every frame).
    pub fn render(&self, frame: Option<u32>, env: &Prefiltered, progress: &(dyn Fn(Stage, u64, u64) + Sync)) -> (Frame, FrameTimings) {
        let (scene, attributes, mut timings) = self.frame(frame);
        let (image, stats) = render::render(&scene, &attributes, env, progress);
        timings.render = stats;
        (image, timings)
    }
}
