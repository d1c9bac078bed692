//! The one recipe: scene + plan + bake -> frame. A `Session` is built once from a scene (planned,
//! or as written), given its N_O and h_O (baked here or loaded from a bake file) and then asked
//! for frames: `session.frame(n, &view)`, any frame of the shot at any view, each with the time
//! of its stages. The CLI's `render` and `bake`, the service's frames and jobs and the accuracy
//! ladder all go through it; none of them plans, chooses a source or poses on its own.
//!
//! Invariants: the numeric work happens below (`plan`, `bake`, `animation`, `render`,
//! `shading`); this module only strings it together and does no I/O. A frame borrows the scene:
//! changing its size or pose never copies the environment.

use crate::accel::SkinBvh;
use crate::animation::{self, Binding, Pose, PoseTimings, Shot};
use crate::bake::file::{Bake, BakeFileError, BakeInfo};
use crate::bake::raytrace::Cancelled;
use crate::bake::{Attributes, Source, calibrate, nearest_skin};
use crate::environment::prefilter::{self, Prefiltered};
use crate::plan::{self, OcclusionPlan, Plan};
use crate::render::{self, Frame, Geometry, RenderStats, Stage, View};
use crate::scene::Scene;
use crate::environment::lights::Light;
use crate::shading::Prefiltering;
use crate::shading::lights::{Lit, Shadows, Technique};
use crate::shading::reference::{self, EnvSampler, Lighting, Reference};
use crate::skin::Mesh;
use crate::strands::Hair;
use glam::Vec3;
use rayon::prelude::*;
use std::borrow::Cow;
use std::sync::{Arc, OnceLock};
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

/// N_O and h_O from the nearest skin point for every CP; returns the attributes, the layer
/// thickness used and the time of the BVH build and of the queries.
pub fn skin_source(scene: &Scene) -> (Attributes, f32, Duration, Duration) {
    skin_source_of(&BakeInput::of(scene))
}

fn skin_source_of(input: &BakeInput) -> (Attributes, f32, Duration, Duration) {
    let t = Instant::now();
    let mut built = None;
    let bvh = input.skin_bvh(&mut built);
    let build = t.elapsed();
    let t = Instant::now();
    let params = nearest_skin::Params { inner_radius: input.scene.occlusion.inner_radius, layer_thickness: input.scene.layer_thickness };
    let out = nearest_skin::compute(input.hair, input.skin, bvh, params);
    (out.attributes, out.layer_thickness, build, t.elapsed())
}

/// Prefilters the scene's environment with the scene's kernels.
pub fn prefilter(scene: &Scene) -> Prefiltered {
    prefilter::prefilter(&scene.environment, scene.prefilter)
}

/// How to bake.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BakeOptions {
    pub source: Source,
    /// K rays per CP for the ray-traced source.
    pub rays: u32,
    /// AO radius of the ray-traced source, world units (`f32::INFINITY` for none).
    pub ao_radius: f32,
    /// Trace every `stride`-th CP of a strand and interpolate the rest (1: trace all).
    pub stride: u32,
    /// Calibrate against traced rays (`bake::calibrate`): the skin visibility, and for the skin
    /// source its height table.
    pub calibrate: bool,
}

impl Default for BakeOptions {
    fn default() -> Self {
        BakeOptions { source: Source::Auto, rays: 64, ao_radius: f32::INFINITY, stride: 1, calibrate: false }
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
    /// Of `trace`, the calibration: for the skin source everything it adds (its hair BVH, at its
    /// whole build time though it is built beside the closest-point queries, then the exposure,
    /// rays and fits); for a ray-traced bake what it adds to the bake's own rays (the density
    /// fit, the refit of h_O and the skin's rays).
    pub calibration: Duration,
}

impl BakeReport {
    /// The bake's summary for people: source and why, counts, rays and their rate, the fit's
    /// residuals, times.
    pub fn summary(&self, bake: &Bake) -> String {
        let i = &bake.info;
        let n_points = bake.positions.len();
        let mut out = format!("  source      {:?}: {}\n  CPs         {n_points} in {} strands\n", i.source, self.choice.reason, bake.starts.len().saturating_sub(1));
        if self.rays > 0 {
            let rate = self.rays as f64 / self.trace.as_secs_f64().max(1e-9) / 1e6;
            out += &format!("  rays        {} ({} per CP), {rate:.2} M rays/s\n", self.rays, i.rays);
            out += &format!("  crossings   {} hair, {} rays blocked by skin\n", self.hair_crossings, self.skin_blocked);
            out += &format!(
                "  h_O fit     mean residual {:.4}, max {:.4} (table accuracy {:.1e}); {} CPs with a fallback N_O\n",
                i.mean_residual, i.max_residual, self.table_error, self.fallback_normals
            );
        } else {
            out += &format!("  layer       thickness {:.4}\n", i.layer_thickness);
        }
        out + &format!("  time        BVH build {}, {} {}", ms(self.build), if self.rays > 0 { "trace" } else { "queries" }, ms(self.trace))
    }
}

/// What a bake reads of a scene: its strands and skin (posed at the bake frame) and the rest.
struct BakeInput<'a> {
    scene: &'a Scene,
    hair: &'a Hair,
    skin: &'a Mesh,
    /// `skin`'s BVH when the caller has one (a session's rest pose); else built.
    skin_bvh: Option<&'a SkinBvh>,
}

impl<'a> BakeInput<'a> {
    fn of(scene: &'a Scene) -> Self {
        BakeInput { scene, hair: &scene.hair, skin: &scene.skin, skin_bvh: None }
    }

    /// The skin's BVH: the one given, or one built into `built`.
    fn skin_bvh<'b>(&'b self, built: &'b mut Option<SkinBvh>) -> &'b SkinBvh {
        match self.skin_bvh {
            Some(bvh) => bvh,
            None => built.insert(SkinBvh::new(self.skin)),
        }
    }
}

/// Computes the attributes with the chosen source (`Auto` by the strand-length rule of
/// `bake::choose`) and packs them as a bake of this scene.
pub fn bake(scene: &Scene, options: &BakeOptions, progress: &(dyn Fn(u64, u64) + Sync), cancel: &AtomicBool) -> Result<(Bake, BakeReport), Cancelled> {
    bake_input(&BakeInput::of(scene), options, progress, cancel)
}

fn bake_input(input: &BakeInput, options: &BakeOptions, progress: &(dyn Fn(u64, u64) + Sync), cancel: &AtomicBool) -> Result<(Bake, BakeReport), Cancelled> {
    let scene = input.scene;
    let choice = crate::bake::choose(options.source, input.hair, input.skin);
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
        calibration: Default::default(),
    };
    let n_points = input.hair.n_points() as u64;
    let (mut skin, mut skin_bent) = (Vec::new(), Vec::new());
    let report = |build, trace| BakeReport {
        choice: choice.clone(),
        build,
        trace,
        rays: 0,
        hair_crossings: 0,
        skin_blocked: 0,
        fallback_normals: 0,
        table_error: 0.0,
        calibration: Duration::ZERO,
    };
    let t = Instant::now();
    let (attributes, report) = if choice.source == Source::Skin && options.calibrate {
        // The nearest skin point's normal, and the height through the traced fraction.
        let mut built = None;
        let skin_bvh = input.skin_bvh(&mut built);
        let build = t.elapsed();
        // The calibration's hair BVH builds on one core (obvhs builds trees of its size
        // serially), so it is built beside the closest-point queries and the exposure (which
        // needs their normals, not the BVH), which take what the other core leaves. The
        // calibration is reported as the build's and the exposure's own times plus everything
        // after the join: more than it adds, as they overlap the queries.
        let t = Instant::now();
        let ((hair_bvh, bvh_time), (n_o, x, t_exposure)) = rayon::join(
            || {
                let t = Instant::now();
                (crate::accel::HairBvh::for_few_rays(input.hair), t.elapsed())
            },
            || {
                let n_o: Vec<Vec3> = nearest_skin::nearest(input.hair, input.skin, skin_bvh).into_iter().map(|(n, _)| n).collect();
                let t = Instant::now();
                let x = crate::bake::exposure::exposure(input.hair, &n_o, scene.hair_opacity);
                (n_o, x, t.elapsed())
            },
        );
        let joined = t.elapsed();
        let params = crate::bake::raytrace::Params {
            rays: calibrate::HEIGHT_RAYS,
            ao_radius: f32::INFINITY,
            opacity: scene.hair_opacity,
            occlusion: scene.occlusion,
            direction_frame: glam::Quat::IDENTITY,
        };
        let (table, density) = calibrate::skin_source(input.hair, input.skin, skin_bvh, &hair_bvh, &params, &x, &n_o, cancel)?;
        let fit = adopt_density(&mut info, &density);
        let h_o = calibrate::calibrated_heights(&table, &fit, &x);
        info.calibration.height_cps = table.traced;
        (skin, skin_bent) = calibrate_skin(&mut info, input, skin_bvh, &hair_bvh);
        let trace = t.elapsed();
        let calibration = (bvh_time + t_exposure + trace.saturating_sub(joined)).min(trace);
        progress(n_points, n_points);
        let attributes = Attributes { n_o, h_o };
        (attributes, BakeReport { calibration, ..report(build, trace) })
    } else if choice.source == Source::Skin {
        let (attributes, thickness, build, query) = skin_source_of(input);
        info.layer_thickness = thickness;
        progress(n_points, n_points);
        (attributes, report(build, query))
    } else {
        let mut built = None;
        let skin_bvh = input.skin_bvh(&mut built);
        let hair_bvh = crate::accel::HairBvh::new(input.hair);
        let build = t.elapsed();
        let t = Instant::now();
        let params = crate::bake::raytrace::Params {
            rays: options.rays.max(1),
            ao_radius: options.ao_radius,
            opacity: scene.hair_opacity,
            occlusion: scene.occlusion,
            direction_frame: glam::Quat::IDENTITY,
        };
        let stride = options.stride.max(1) as usize;
        let mut out = crate::bake::raytrace::bake_strided(input.hair, input.skin, skin_bvh, &hair_bvh, &params, stride, progress, cancel)?;
        if stride == 1 {
            // Neighbours on a strand share their rays (the noise of twice the rays; strided
            // bakes interpolate instead). The density fit below then pairs each CP's filtered
            // fraction (less noisy, so the model's moment at it is less biased) with its own
            // traced moment; `fallback_normals` still counts the CPs whose own rays gave no
            // direction.
            let fit = crate::bake::fit::HeightFit::shared(params.occlusion.rho, params.occlusion.inner_radius);
            crate::bake::raytrace::filter_along_strands(&input.hair.starts, &mut out, 1, &fit);
        }
        let t_calibration = Instant::now();
        if options.calibrate {
            // The density from the bake's own moments; every h_O refitted to its fraction with it.
            let points = calibrate::sample_points(out.fraction.len(), calibrate::DENSITY_CPS);
            let moments: Vec<(f32, f32)> = points.iter().map(|&i| (out.fraction[i as usize], out.moment[i as usize])).collect();
            let density = calibrate::fit_density(&moments, scene.occlusion.inner_radius, scene.occlusion.rho);
            let fit = adopt_density(&mut info, &density);
            let refit: Vec<crate::bake::fit::Fit> = out.fraction.par_iter().map(|&f| fit.solve(f)).collect();
            out.attributes.h_o = refit.iter().map(|f| f.h_o).collect();
            out.residual = refit.iter().map(|f| f.residual).collect();
            out.table_error = fit.table_error();
            (skin, skin_bent) = calibrate_skin(&mut info, input, skin_bvh, &hair_bvh);
        }
        let calibration = t_calibration.elapsed();
        info.rays = params.rays;
        info.ao_radius = params.ao_radius;
        let n = out.residual.len().max(1) as f64;
        // `+ 0.0`: an empty sum is -0.0, which would print as "-0.0000".
        info.mean_residual = (out.residual.iter().map(|&r| f64::from(r)).sum::<f64>() / n + 0.0) as f32;
        info.max_residual = out.residual.iter().cloned().fold(0.0, f32::max);
        let report = BakeReport {
            rays: out.rays,
            hair_crossings: out.hair_crossings,
            skin_blocked: out.skin_blocked,
            fallback_normals: out.fallback_normals,
            table_error: out.table_error,
            calibration,
            ..report(build, t.elapsed())
        };
        (out.attributes, report)
    };
    let bake = Bake { info, starts: input.hair.starts.clone(), positions: input.hair.points.clone(), attributes, skin, skin_bent };
    Ok((bake, report))
}

/// Records a fitted density in `info` (its rho becomes the bake's) and returns the h_O fit for it.
fn adopt_density(info: &mut BakeInfo, density: &calibrate::DensityFit) -> std::sync::Arc<crate::bake::fit::HeightFit> {
    info.rho = density.rho;
    let c = &mut info.calibration;
    (c.density_cps, c.traced_moment, c.model_moment) = (density.cps, density.traced, density.model);
    crate::bake::fit::HeightFit::shared(info.rho, info.inner_radius)
}

/// Traces the skin visibility of every vertex of `input`'s skin
/// (`bake::calibrate::skin_vertex_visibility`), recording their area-weighted mean and the
/// skin's slab depth in `info`; returns the visibilities and bent normals per vertex.
fn calibrate_skin(info: &mut BakeInfo, input: &BakeInput, skin_bvh: &SkinBvh, hair_bvh: &crate::accel::HairBvh) -> (Vec<f32>, Vec<Vec3>) {
    let calibrate::SkinCalibration { visibility: v, depth, bent } = calibrate::skin_vertex_visibility(input.skin, skin_bvh, hair_bvh, input.scene.hair_opacity, calibrate::SKIN_VERTEX_RAYS);
    info.calibration.skin_points = v.len() as u32;
    info.calibration.skin_depth = depth;
    info.calibration.skin_visibility = calibrate::area_weighted_mean(input.skin, &v).clamp(0.0, 1.0);
    (v, bent)
}

/// Why a bake cannot be used with a scene.
#[derive(Debug, thiserror::Error)]
pub enum BakeMismatch {
    #[error(transparent)]
    File(#[from] BakeFileError),
    #[error("the bake has {bake} strands / {bake_points} control points but the scene has {scene} / {scene_points}: re-bake")]
    Layout { bake: usize, bake_points: usize, scene: usize, scene_points: usize },
    #[error("strand {strand} has {bake} control points in the bake and {scene} in the scene: re-bake")]
    StrandLength { strand: usize, bake: usize, scene: usize },
    #[error("the bake's control point {0} is not where the scene's is (the groom changed): re-bake")]
    Moved(usize),
    #[error("the bake traced strands of opacity {bake}, the scene's are {scene}: re-bake")]
    Opacity { bake: f32, scene: f32 },
    #[error("the bake was made for rho {}, r {}, the render uses rho {}, r {}: re-bake", .bake.0, .bake.1, .scene.0, .scene.1)]
    Occlusion { bake: (f32, f32), scene: (f32, f32) },
    #[error("the bake's skin visibility has {bake} vertices but the scene's skin has {scene}: re-bake")]
    SkinVertices { bake: usize, scene: usize },
    #[error("the bake is not calibrated against traced rays, and the plan calibrates: re-bake")]
    Uncalibrated,
    #[error("the bake is calibrated (rho fitted to {rho}) and this render does not calibrate: re-bake, or render with the calibration")]
    Calibrated { rho: f32 },
}

/// Decodes a bake file's bytes for `scene`: checks the file, the scene hash, the strand layout,
/// the CP positions and (for a ray-traced bake) the strand opacity it traced.
pub fn bake_for_scene(bytes: &[u8], scene: &Scene) -> Result<Bake, BakeMismatch> {
    let bake = crate::bake::file::decode(bytes, Some(&scene.bake_hash))?;
    if bake.starts != scene.hair.starts && bake.starts.len() == scene.hair.starts.len() && bake.positions.len() == scene.hair.n_points() {
        // The same totals, strands of other lengths: name the first that differs.
        let length = |starts: &[u32], s: usize| (starts[s + 1] - starts[s]) as usize;
        if let Some(s) = (0..scene.hair.n_strands()).find(|&s| length(&bake.starts, s) != length(&scene.hair.starts, s)) {
            return Err(BakeMismatch::StrandLength { strand: s, bake: length(&bake.starts, s), scene: length(&scene.hair.starts, s) });
        }
    }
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
    if !bake.skin.is_empty() && bake.skin.len() != scene.skin.positions.len() {
        return Err(BakeMismatch::SkinVertices { bake: bake.skin.len(), scene: scene.skin.positions.len() });
    }
    if bake.info.source == Source::Raytrace && bake.info.opacity != scene.hair_opacity {
        return Err(BakeMismatch::Opacity { bake: bake.info.opacity, scene: scene.hair_opacity });
    }
    Ok(bake)
}

/// How a session settles the effects: by the planner, by its occlusion half only (all a bake
/// needs: the source and the inner sphere, no prefilter), or as the scene is written.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Planning {
    Plan(plan::Request),
    Occlusion,
    AsWritten,
}

/// Where the time of one frame went.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FrameTimings {
    /// Posing the skin and computing each strand's rotation.
    pub deform: Duration,
    /// Moving the strands and rotating N_O.
    pub rotate: Duration,
    /// Building the lights' shadowing BVHs of the frame (zero without lights, and for a still
    /// whose session built them for an earlier frame).
    pub shadows: Duration,
    pub render: RenderStats,
}

fn ms(d: Duration) -> String {
    format!("{:.1} ms", d.as_secs_f64() * 1e3)
}

impl FrameTimings {
    /// The stages of a still for people: shading (with the vertices), rasterising (with the
    /// fragments) and the frame's total, one per line; `write` is the time its files took.
    pub fn report(&self, write: Duration) -> String {
        let r = &self.render;
        let shadows = if self.shadows.is_zero() { String::new() } else { format!("  lights' shadows (BVHs or maps)         {}\n", ms(self.shadows)) };
        format!(
            "{shadows}  tessellate + shade ({} vertices, {} shown and shaded; {} skin vertices shaded)   {}\n  rasterise ({} fragments)          {}\n  write EXR + PNG                        {}\n  frame (shade + rasterise)              {}",
            r.hair_vertices,
            r.shaded_vertices,
            r.shaded_skin_vertices,
            ms(r.shade),
            r.hair_fragments,
            ms(r.raster),
            ms(write),
            ms(self.shadows + r.shade + r.raster)
        )
    }

    /// A frame of a sequence on one line.
    pub fn line(&self, write: Duration) -> String {
        let r = &self.render;
        let shadows = if self.shadows.is_zero() { String::new() } else { format!(", shadow BVHs {}", ms(self.shadows)) };
        format!("deform {}, rotate {}{shadows}, shade {}, rasterise {}, write {}", ms(self.deform), ms(self.rotate), ms(r.shade), ms(r.raster), ms(write))
    }
}

/// The attributes a session shades with.
enum Baked {
    /// A still, or the rest pose of a scene without motion.
    Still(Attributes),
    /// Baked at one frame of an animated scene, posed for every other.
    Shot(Attributes, Shot),
}

/// A scene ready for frames: planned, its environment prefiltered, and (once given) its N_O and
/// h_O. Built once; `frame` takes `&self`, so one session serves many threads.
pub struct Session {
    scene: Scene,
    plan: Option<Plan>,
    /// The occlusion half of the plan, for a session planned with `Planning::Occlusion` (a full
    /// plan carries its own).
    occlusion: Option<OcclusionPlan>,
    env: OnceLock<Prefiltered>,
    planning: Duration,
    binding: OnceLock<Binding>,
    baked: Option<Baked>,
    /// The calibrated skin visibility per vertex of the bake in use (empty for none).
    skin_visibility: Vec<f32>,
    /// Its bent normal per vertex, in the pose it was baked in (empty for none), and that pose's
    /// frame.
    skin_bent: Vec<Vec3>,
    skin_bent_frame: Option<u32>,
    /// The shadowed lights taken out of the environment (`env` is then the residual's
    /// prefilter); empty: the seed's method on the whole environment.
    lights: Vec<Light>,
    /// How their shadows through the strands are found.
    shadows: Technique,
    /// The lights' shadowing geometry of the rest pose, built on the first frame that needs it
    /// (a still's every frame; a posed frame builds its own).
    rest_shadows: OnceLock<Shadows>,
    /// The optical depth of the skin's slab of the bake in use (0: the diffuse map), and its
    /// lobe's map, made on first use (`skin_lobe_map`).
    skin_lobe: (f32, OnceLock<Option<crate::environment::cube::CubeMap>>),
    /// The BVH of the rest pose's skin, built once for the plan, the bake, the binding and the
    /// shadows.
    rest_skin: OnceLock<Arc<SkinBvh>>,
}

impl Session {
    /// The bytes of the session's large arrays (environment and prefiltered maps, strands, skin
    /// and its sequence, attributes, a shot's copies): what keeping it costs a cache, less the
    /// small fixed parts.
    pub fn approximate_bytes(&self) -> u64 {
        let v3 = std::mem::size_of::<Vec3>() as u64;
        let attributes = |a: &crate::bake::Attributes| a.n_o.len() as u64 * v3 + a.h_o.len() as u64 * 4;
        let s = &self.scene;
        let mut total = s.environment.texels.len() as u64 * v3 + s.hair.approximate_bytes() + s.skin.approximate_bytes() + self.skin_visibility.len() as u64 * 4 + self.skin_bent.len() as u64 * v3;
        if let Some(crate::skin::deform::SkinMotion::Sequence(frames)) = &s.motion {
            total += frames.iter().map(Mesh::approximate_bytes).sum::<u64>();
        }
        if let Some(env) = self.env.get() {
            total += (env.diffuse.texels.len() + env.specular.texels.len()) as u64 * v3;
        }
        if !self.lights.is_empty() {
            // The rest pose's shadow BVHs, once a frame has built them (counted before, so that
            // a warm session is not undercounted after its first frame).
            total += self.rest_shadows.get().map_or_else(|| Shadows::estimate_bytes(&s.hair, &s.skin, &self.lights, self.shadows), Shadows::approximate_bytes);
        } else if self.rest_skin.get().is_some() {
            // The rest skin's BVH (the shadows' counts it where there are lights: they share it).
            total += s.skin.triangles.len() as u64 * 96;
        }
        if let Some(b) = self.binding.get() {
            total += b.roots.len() as u64 * (4 + v3);
        }
        total += match &self.baked {
            None => 0,
            Some(Baked::Still(a)) => attributes(a),
            Some(Baked::Shot(a, shot)) => attributes(a) + shot.approximate_bytes(),
        };
        total
    }

    /// Plans `scene` (or takes it as written) and applies the plan. A planned session has its
    /// environment prefiltered already (the planner chose it); one as written prefilters on
    /// first use.
    pub fn new(scene: Scene, planning: &Planning) -> Session {
        Session::new_with(scene, planning, &plan::cache::None)
    }

    /// `new`, with the environment half of a plan taken from `cache` when it holds one for the
    /// same environment and shading inputs (the plan is the same either way).
    pub fn new_with(mut scene: Scene, planning: &Planning, cache: &dyn plan::cache::Cache) -> Session {
        let t = Instant::now();
        let env = OnceLock::new();
        let mut lights = Vec::new();
        let mut shadows = Technique::Rays;
        let rest_skin = OnceLock::new();
        let (plan, occlusion) = match planning {
            Planning::Plan(request) => {
                let bvh = rest_skin.get_or_init(|| Arc::new(SkinBvh::new(&scene.skin)));
                let (plan, prefiltered) = plan::plan_with_skin(&scene, bvh, request, cache);
                plan.apply(&mut scene);
                let _ = env.set(prefiltered);
                lights = plan.lights.clone();
                shadows = plan.shadows;
                (Some(plan), None)
            }
            Planning::Occlusion => {
                let bvh = rest_skin.get_or_init(|| Arc::new(SkinBvh::new(&scene.skin)));
                let occlusion = plan::occlusion_with_skin(&scene, bvh);
                scene.occlusion.inner_radius = occlusion.inner_radius;
                (None, Some(occlusion))
            }
            Planning::AsWritten => {
                // As written, lights only where the scene asks for them (a planned scene says).
                let (found, residual, technique) = Self::lights_as_written(&scene);
                if let Some(residual) = residual {
                    let _ = env.set(crate::environment::prefilter::prefilter(&residual, scene.prefilter));
                }
                (lights, shadows) = (found, technique);
                (None, None)
            }
        };
        Session { scene, plan, occlusion, env, planning: t.elapsed(), binding: OnceLock::new(), baked: None, skin_visibility: Vec::new(), skin_bent: Vec::new(), skin_bent_frame: None, lights, shadows, rest_shadows: OnceLock::new(), skin_lobe: (0.0, OnceLock::new()), rest_skin }
    }

    /// The lights of `scene` as written (only where it says `on`: a planned scene says), the
    /// residual map, and how their shadows are found (as it says, or as the planner would
    /// choose for one frame).
    fn lights_as_written(scene: &Scene) -> (Vec<Light>, Option<crate::environment::LatLong>, Technique) {
        if scene.lights != crate::scene::desc::LightsDesc::On {
            return (Vec::new(), None, Technique::Rays);
        }
        let (found, residual, _, technique) = plan::lights_as_written(scene, 1.0, plan::shading_points(scene));
        (found, residual, technique)
    }

    /// A session of `scene` as written whose environment is already prefiltered (`env` must be
    /// `prefilter(&scene)`, or the residual's for a scene with lights on, as a plan returns it;
    /// measurements reuse one across variants of a scene).
    pub fn with_environment(scene: Scene, env: Prefiltered) -> Session {
        let (lights, _, shadows) = Self::lights_as_written(&scene);
        Session { scene, plan: None, occlusion: None, env: OnceLock::from(env), planning: Duration::ZERO, binding: OnceLock::new(), baked: None, skin_visibility: Vec::new(), skin_bent: Vec::new(), skin_bent_frame: None, lights, shadows, rest_shadows: OnceLock::new(), skin_lobe: (0.0, OnceLock::new()), rest_skin: OnceLock::new() }
    }

    /// The scene as planned.
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    pub fn plan(&self) -> Option<&Plan> {
        self.plan.as_ref()
    }

    /// The occlusion half of the plan: the source and the inner sphere, with their reasons
    /// (`None` for a session as written).
    pub fn occlusion_plan(&self) -> Option<&OcclusionPlan> {
        self.plan.as_ref().map(|p| &p.occlusion).or(self.occlusion.as_ref())
    }

    /// The time planning took (the planner prefilters as it goes).
    pub fn planning_time(&self) -> Duration {
        self.planning
    }

    /// How the lights' shadows through the strands are found.
    pub fn shadows(&self) -> Technique {
        self.shadows
    }

    /// The shadowed lights the frames are shaded with (empty: none).
    pub fn lights(&self) -> &[Light] {
        &self.lights
    }

    /// The prefiltered environment the seed's method shades with: the whole map's, or the
    /// residual's when there are lights (computed on first use for a session as written).
    pub fn environment(&self) -> &Prefiltered {
        self.env.get_or_init(|| prefilter(&self.scene))
    }

    /// The scene's own view: its camera, image size, tessellation and background.
    pub fn view(&self) -> View {
        self.scene.view
    }

    /// Frames in the shot (1 for a still).
    pub fn n_frames(&self) -> u32 {
        self.scene.motion.as_ref().map_or(1, |m| m.n_frames())
    }

    /// `options` as this session bakes them: planned, an `Auto` source becomes the planned one
    /// and the calibration is the plan's (as written, `bake::choose` resolves `Auto` by strand
    /// length and the options' own calibration stands).
    pub fn bake_options(&self, options: &BakeOptions) -> BakeOptions {
        match (self.occlusion_plan(), options.source) {
            (Some(occlusion), Source::Auto) => BakeOptions { source: occlusion.source, calibrate: occlusion.calibrate, ..*options },
            (Some(occlusion), _) => BakeOptions { calibrate: occlusion.calibrate, ..*options },
            (None, _) => *options,
        }
    }

    fn binding(&self) -> &Binding {
        self.binding.get_or_init(|| animation::bind(&self.scene.hair, self.rest_skin()))
    }

    /// The BVH of the rest pose's skin (built on first use).
    fn rest_skin(&self) -> &Arc<SkinBvh> {
        self.rest_skin.get_or_init(|| Arc::new(SkinBvh::new(&self.scene.skin)))
    }

    /// Bakes N_O and h_O at `frame` (`None`: the rest pose), the source resolved by
    /// `bake_options` (the report's reason then says "as planned"). Does not keep the result:
    /// hand it to `use_bake`, or encode it (`bake::file`).
    pub fn bake(&self, options: &BakeOptions, frame: Option<u32>, progress: &(dyn Fn(u64, u64) + Sync), cancel: &AtomicBool) -> Result<(Bake, BakeReport), Cancelled> {
        let resolved = self.bake_options(options);
        let motion = self.scene.motion.as_ref();
        let (bake, mut report) = if motion.is_none() || frame.is_none() {
            bake_input(&BakeInput { skin_bvh: Some(self.rest_skin()), ..BakeInput::of(&self.scene) }, &resolved, progress, cancel)?
        } else {
            let (skin, hair) = animation::posed(motion, &self.scene.skin, &self.scene.hair, self.binding(), frame);
            bake_input(&BakeInput { scene: &self.scene, hair: &hair, skin: &skin, skin_bvh: None }, &resolved, progress, cancel)?
        };
        if resolved.source != options.source {
            report.choice.reason = "as planned".into();
        }
        Ok((bake, report))
    }

    /// Shades with `attributes`, baked at `bake_frame` (`None`: the rest pose).
    pub fn use_bake(&mut self, attributes: Attributes, bake_frame: Option<u32>) {
        assert_eq!(attributes.len(), self.scene.hair.n_points(), "one attribute per CP");
        // Bent normals were traced about the skin of the frame their bake was made at.
        if self.skin_bent_frame != bake_frame {
            self.skin_bent.clear();
        }
        self.baked = Some(match &self.scene.motion {
            None => Baked::Still(attributes),
            Some(motion) => {
                let shot = Shot::new(Some(motion), &self.scene.skin, &self.scene.hair, self.binding().clone(), bake_frame);
                Baked::Shot(attributes, shot)
            }
        });
    }

    /// Checks a bake file's bytes against the scene and shades with it (a bake file holds the
    /// rest pose). Returns its header.
    pub fn load_bake(&mut self, bytes: &[u8]) -> Result<BakeInfo, BakeMismatch> {
        let bake = bake_for_scene(bytes, &self.scene)?;
        self.check(&bake)?;
        let info = bake.info.clone();
        self.adopt(bake, None);
        Ok(info)
    }

    /// Whether a bake fits what this session would bake: the same inner sphere; if the plan
    /// calibrates, a calibrated bake (skin visibility and fitted density, whose rho is then the
    /// bake's own), otherwise the scene's rho and no fitted density.
    pub fn check(&self, bake: &Bake) -> Result<(), BakeMismatch> {
        let (info, o) = (&bake.info, &self.scene.occlusion);
        let calibrates = self.occlusion_plan().is_some_and(|p| p.calibrate);
        let c = &info.calibration;
        if calibrates && (c.skin().is_none() || !c.fitted_density() || bake.skin.len() != self.scene.skin.positions.len()) {
            return Err(BakeMismatch::Uncalibrated);
        }
        if !calibrates && c.fitted_density() {
            return Err(BakeMismatch::Calibrated { rho: info.rho });
        }
        if info.inner_radius != o.inner_radius || (!calibrates && info.rho != o.rho) {
            return Err(BakeMismatch::Occlusion { bake: (info.rho, info.inner_radius), scene: (o.rho, o.inner_radius) });
        }
        Ok(())
    }

    /// Shades with a bake made at `bake_frame`: its attributes and its calibration (a fitted
    /// density replaces the scene's rho).
    pub fn adopt(&mut self, bake: Bake, bake_frame: Option<u32>) {
        self.skin_visibility = bake.skin;
        (self.skin_bent, self.skin_bent_frame) = (bake.skin_bent, bake_frame);
        let depth = if self.skin_visibility.is_empty() { 0.0 } else { bake.info.calibration.depth() };
        if depth != self.skin_lobe.0 {
            self.skin_lobe = (depth, OnceLock::new());
        }
        if bake.info.calibration.fitted_density() {
            self.scene.occlusion.rho = bake.info.rho;
        }
        self.use_bake(bake.attributes, bake_frame);
    }

    /// The skin's shading lobe's map (`environment::prefilter::slab_lobe`) for the bake in use,
    /// at the diffuse map's size, of the map the seed's method shades (the residual of the lights,
    /// where there are lights); `None` for a depth of 0, the diffuse map itself.
    fn skin_lobe_map(&self) -> Option<&crate::environment::cube::CubeMap> {
        let (depth, map) = &self.skin_lobe;
        map.get_or_init(|| {
            if !(*depth > 0.0) {
                return None;
            }
            let size = self.environment().params.diffuse_size;
            let env = &self.scene.environment;
            let residual = if self.lights.is_empty() { None } else { crate::environment::lights::regions(env, self.scene.light_regions).1 };
            Some(crate::environment::prefilter::slab_lobe(residual.as_ref().unwrap_or(env), size, *depth))
        })
        .as_ref()
    }

    /// Skin, strands and attributes at `frame` (`None`: the rest pose, or the only pose of a
    /// still). Without a bake the attributes are placeholders (N_O = +z, h_O = 0).
    pub fn pose(&self, frame: Option<u32>) -> (Pose<'_>, PoseTimings) {
        let motion = self.scene.motion.as_ref();
        match &self.baked {
            Some(Baked::Shot(attributes, shot)) => shot.pose(motion, &self.scene.skin, attributes, frame),
            baked => {
                let attributes = match baked {
                    Some(Baked::Still(a)) => Cow::Borrowed(a),
                    _ => Cow::Owned(Attributes::placeholder(self.scene.hair.n_points())),
                };
                if motion.is_some() && frame.is_some() {
                    let t = Instant::now();
                    let (skin, hair) = animation::posed(motion, &self.scene.skin, &self.scene.hair, self.binding(), frame);
                    let timings = PoseTimings { deform: t.elapsed(), ..Default::default() };
                    (Pose { skin: Cow::Owned(skin), hair: Cow::Owned(hair), attributes }, timings)
                } else {
                    (Pose { skin: Cow::Borrowed(&self.scene.skin), hair: Cow::Borrowed(&self.scene.hair), attributes }, PoseTimings::default())
                }
            }
        }
    }

    fn geometry<'a>(&'a self, pose: &'a Pose) -> Geometry<'a> {
        Geometry { hair: &pose.hair, skin: &pose.skin, opacity: self.scene.hair_opacity, environment: &self.scene.environment }
    }

    /// Frame `frame` (`None`: the rest pose) through `view`, shaded by the seed's method with
    /// the bake in use (give one first: without, every CP has N_O = +z and h_O = 0).
    pub fn frame(&self, frame: Option<u32>, view: &View, progress: &(dyn Fn(Stage, u64, u64) + Sync)) -> (Frame, FrameTimings) {
        let (pose, timings) = self.pose(frame);
        let s = &self.scene;
        // Without strands nothing occludes the skin: unless a bake traced its visibility (its
        // shadow on itself), it sees the whole sky, not the model's visibility of a point inside
        // a sphere of hair that is not there.
        let unoccluded;
        let skin_visibility = if s.hair.n_strands() == 0 && self.skin_visibility.is_empty() {
            unoccluded = vec![1.0f32; pose.skin.positions.len()];
            Some(unoccluded.as_slice())
        } else {
            (!self.skin_visibility.is_empty()).then_some(self.skin_visibility.as_slice())
        };
        // The bent normals were traced about the normals of the skin the bake was made on.
        let traced_normals = match &self.baked {
            Some(Baked::Shot(_, shot)) => &shot.bake_skin().normals,
            _ => &s.skin.normals,
        };
        let skin_bent = (!self.skin_bent.is_empty() && self.skin_bent.len() == self.skin_visibility.len()).then_some((self.skin_bent.as_slice(), traced_normals.as_slice()));
        let shader = Prefiltering { env: self.environment(), material: s.material, occlusion: s.occlusion, skin_colour: s.skin_colour, skin_visibility, skin_lobe: self.skin_lobe_map(), skin_bent };
        if self.lights.is_empty() {
            let (image, render) = render::draw(&self.geometry(&pose), &pose.attributes, view, &shader, progress);
            return (image, FrameTimings { deform: timings.deform, rotate: timings.rotate, shadows: Duration::ZERO, render });
        }
        // The lights' shadows through this frame's strands and skin (the rest pose's kept).
        let t = Instant::now();
        let posed;
        let mut built = true;
        // The scene's own geometry, not a shot's borrowed pose of its bake frame.
        let rest = std::ptr::eq(&*pose.hair, &s.hair) && std::ptr::eq(&*pose.skin, &s.skin);
        let shadows = if rest {
            built = self.rest_shadows.get().is_none();
            self.rest_shadows.get_or_init(|| Shadows::build(&s.hair, &s.skin, Some(self.rest_skin().clone()), s.hair_opacity, &self.lights, self.shadows))
        } else {
            posed = Shadows::build(&pose.hair, &pose.skin, None, s.hair_opacity, &self.lights, self.shadows);
            &posed
        };
        let shadows_time = if built { t.elapsed() } else { Duration::ZERO };
        let lit = Lit::new(shader, &self.lights, shadows, s.prefilter.exponent);
        let (image, render) = render::draw(&self.geometry(&pose), &pose.attributes, view, &lit, progress);
        (image, FrameTimings { deform: timings.deform, rotate: timings.rotate, shadows: shadows_time, render })
    }

    /// Frame `frame` through `view` by the reference integrals (`shading::reference`): traced
    /// through the posed strands and skin, or through the virtual sphere of the bake in use.
    pub fn reference(&self, frame: Option<u32>, view: &View, options: &reference::Options, progress: &(dyn Fn(Stage, u64, u64) + Sync)) -> (Frame, RenderStats) {
        let (pose, _) = self.pose(frame);
        let s = &self.scene;
        let sampler = EnvSampler::new(&s.environment);
        let bvhs = match options.visibility {
            reference::Visibility::Traced => Some((crate::accel::HairBvh::new(&pose.hair), SkinBvh::new(&pose.skin))),
            reference::Visibility::Model => None,
        };
        let shader = Reference {
            light: Lighting { env: &s.environment, sampler: &sampler, exponent: s.prefilter.exponent },
            material: s.material,
            occlusion: s.occlusion,
            skin_colour: s.skin_colour,
            opacity: s.hair_opacity,
            options: *options,
            bvhs: bvhs.as_ref().map(|(h, k)| (h, k)),
            contact: crate::bake::transmittance::skin_contact_of(&pose.skin),
        };
        render::draw(&self.geometry(&pose), &pose.attributes, view, &shader, progress)
    }

    /// Frame `frame` through `view` by any shader (masks and other measurements).
    pub fn draw(&self, frame: Option<u32>, view: &View, shader: &dyn crate::shading::Shader) -> Frame {
        let (pose, _) = self.pose(frame);
        render::draw(&self.geometry(&pose), &pose.attributes, view, shader, &|_, _, _| {}).0
    }
}
