//! Drawing a frame: tessellate the strands, shade every tessellated point with Kajiya-Kay
//! against the prefiltered environment, shade the skin, and rasterise both (`raster`).
//!
//! Each span between two CPs is split into `tessellation` pieces along the Catmull-Rom curve;
//! N_O and h_O are interpolated linearly between the span's CPs (N_O renormalised). Shading is per
//! tessellated point (Gouraud along the strand), the skin per vertex. A frame is a deterministic
//! function of its inputs.

pub mod camera;
pub mod output;
pub mod raster;

use crate::bake::Attributes;
use crate::environment::LatLong;
use crate::environment::prefilter::Prefiltered;
use crate::scene::Scene;
use crate::shading::{self, HairPoint};
use crate::strands;
use glam::{Vec2, Vec3};
use rayon::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// A rendered frame: linear RGBA, row-major from the top; A is hair and skin coverage.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<[f32; 4]>,
}

/// The stages that report progress.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    Shade,
    Raster,
}

/// Where the time of a frame went, and how much was drawn.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RenderStats {
    pub shade: Duration,
    pub raster: Duration,
    pub hair_vertices: u64,
    pub hair_segments: u64,
    pub hair_fragments: u64,
    pub skin_pixels: u64,
}

/// What the background of the frame shows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Background {
    Environment,
    Black,
}

/// A tessellated hair point to shade, with where it sits on its strand.
#[derive(Clone, Copy, Debug)]
pub struct HairSample {
    pub position: Vec3,
    pub point: HairPoint,
    /// The strand, and the global index of the CP that starts the point's span.
    pub strand: usize,
    pub span_start: usize,
    /// Index of the tessellated point along its strand (a seed for stochastic shaders).
    pub vertex: usize,
    /// Strand width at the point, world units.
    pub width: f32,
}

/// What colours hair points and skin vertices: the seed's prefiltered method (`Prefiltered`), or
/// a reference integrator (`reference`). Called from worker threads.
pub trait Shader: Sync {
    fn hair(&self, sample: &HairSample) -> Vec3;
    /// Skin vertex `index` at `position` with unit normal `normal`.
    fn skin(&self, index: usize, position: Vec3, normal: Vec3) -> Vec3;
}

/// The seed's method: Kajiya-Kay over K normals against the prefiltered maps, each lookup
/// weighted by the virtual-sphere visibility (`shading`).
pub struct Prefiltering<'a> {
    pub env: &'a Prefiltered,
    pub material: crate::shading::Material,
    pub occlusion: crate::shading::Occlusion,
    pub skin_colour: Vec3,
}

impl Shader for Prefiltering<'_> {
    fn hair(&self, s: &HairSample) -> Vec3 {
        shading::shade_hair(self.env, &self.material, &self.occlusion, &s.point).total()
    }

    fn skin(&self, _: usize, _: Vec3, n: Vec3) -> Vec3 {
        shading::shade_skin(self.env, self.skin_colour, &self.occlusion, n)
    }
}

/// Renders `scene` with the per-CP `attributes` (one per CP of `scene.hair`) and the prefiltered
/// environment. `progress(stage, done, total)` is called from worker threads.
pub fn render(
    scene: &Scene,
    attributes: &Attributes,
    env: &Prefiltered,
    progress: &(dyn Fn(Stage, u64, u64) + Sync),
) -> (Frame, RenderStats) {
    let shader = Prefiltering { env, material: scene.material, occlusion: scene.occlusion, skin_colour: scene.skin_colour };
    render_with(scene, attributes, &shader, progress)
}

/// Renders `scene` with any shader (same tessellation, camera and rasteriser as `render`).
pub fn render_with(
    scene: &Scene,
    attributes: &Attributes,
    shader: &dyn Shader,
    progress: &(dyn Fn(Stage, u64, u64) + Sync),
) -> (Frame, RenderStats) {
    assert_eq!(attributes.len(), scene.hair.n_points(), "one attribute per CP");
    let proj = scene.camera.projection(scene.width, scene.height);
    let mut stats = RenderStats::default();

    let start = Instant::now();
    let n_strands = scene.hair.n_strands();
    let done = AtomicU64::new(0);
    let per_strand: Vec<Vec<Option<raster::HairVertex>>> = (0..n_strands)
        .into_par_iter()
        .map(|s| {
            let v = strand_vertices(scene, attributes, shader, &proj, s);
            let d = done.fetch_add(1, Ordering::Relaxed) + 1;
            if d % 1024 == 0 || d == n_strands as u64 {
                progress(Stage::Shade, d, n_strands as u64);
            }
            v
        })
        .collect();
    let mut hair = Vec::new();
    let mut segments = Vec::new();
    for strand in per_strand {
        let mut prev: Option<u32> = None;
        for v in strand {
            match v {
                Some(v) => {
                    let i = hair.len() as u32;
                    hair.push(v);
                    if let Some(p) = prev {
                        segments.push([p, i]);
                    }
                    prev = Some(i);
                }
                None => prev = None,
            }
        }
    }
    let skin: Vec<Option<raster::SkinVertex>> = scene
        .skin
        .positions
        .par_iter()
        .zip(&scene.skin.normals)
        .enumerate()
        .map(|(i, (&p, &n))| {
            let (x, y, depth) = proj.project(p)?;
            let colour = shader.skin(i, p, n);
            Some(raster::SkinVertex { xy: Vec2::new(x, y), depth, colour })
        })
        .collect();
    let triangles: Vec<[u32; 3]> =
        scene.skin.triangles.iter().copied().filter(|t| t.iter().all(|&i| skin[i as usize].is_some())).collect();
    let skin: Vec<raster::SkinVertex> =
        skin.into_iter().map(|v| v.unwrap_or(raster::SkinVertex { xy: Vec2::ZERO, depth: 0.0, colour: Vec3::ZERO })).collect();
    stats.shade = start.elapsed();
    stats.hair_vertices = hair.len() as u64;
    stats.hair_segments = segments.len() as u64;

    let start = Instant::now();
    let input = raster::Input {
        width: scene.width,
        height: scene.height,
        hair: &hair,
        segments: &segments,
        skin: &skin,
        triangles: &triangles,
    };
    let environment: &LatLong = &scene.environment;
    let background = |x: usize, y: usize| match scene.background {
        Background::Environment => environment.lookup(proj.ray(x as f32 + 0.5, y as f32 + 0.5)),
        Background::Black => Vec3::ZERO,
    };
    let (pixels, raster_stats) = raster::draw(&input, &background, &|d, t| progress(Stage::Raster, d, t));
    stats.raster = start.elapsed();
    stats.hair_fragments = raster_stats.hair_fragments;
    stats.skin_pixels = raster_stats.skin_pixels;
    (Frame { width: scene.width, height: scene.height, pixels }, stats)
}

/// A deterministic value in [0,1) per strand (a Weyl sequence of the golden ratio): the rotation
/// of the strand's shading normals, as a fraction of their spacing.
fn strand_phase(s: usize) -> f32 {
    ((s as f64 + 1.0) * 0.618_033_988_749_894_9).fract() as f32
}

/// Tessellated, projected and shaded vertices of strand `s`; `None` where a vertex is behind the
/// near plane (which breaks the strand there).
fn strand_vertices(
    scene: &Scene,
    attributes: &Attributes,
    shader: &dyn Shader,
    proj: &camera::Projection,
    s: usize,
) -> Vec<Option<raster::HairVertex>> {
    let range = scene.hair.range(s);
    let first = range.start;
    let cps = &scene.hair.points[range.clone()];
    if cps.len() < 2 {
        return Vec::new();
    }
    let widths = &scene.hair.widths[range.clone()];
    let n_o = &attributes.n_o[range.clone()];
    let h_o = &attributes.h_o[range];
    let fallback = strands::fallback_directions(cps);
    let steps = scene.tessellation.max(1);
    let phase = strand_phase(s) * std::f32::consts::TAU / scene.material.normals.max(1) as f32;
    let mut out = Vec::with_capacity((cps.len() - 1) * steps as usize + 1);
    for i in 0..cps.len() - 1 {
        let span = strands::span(cps, i);
        let last = i + 2 == cps.len();
        let n_steps = if last { steps + 1 } else { steps };
        for j in 0..n_steps {
            let t = j as f32 / steps as f32;
            let p = strands::catmull_rom(&span, t);
            let Some((x, y, depth)) = proj.project(p) else {
                out.push(None);
                continue;
            };
            let point = HairPoint {
                tangent: strands::tangent(&span, t, fallback[i]),
                view: (proj.eye - p).normalize_or(Vec3::Z),
                n_o: strands::lerp_normal(n_o[i], n_o[i + 1], t),
                h_o: h_o[i] + (h_o[i + 1] - h_o[i]) * t,
                phase,
            };
            let width = widths[i] + (widths[i + 1] - widths[i]) * t;
            let sample = HairSample { position: p, point, strand: s, span_start: first + i, vertex: out.len(), width };
            let colour = shader.hair(&sample);
            // A strand just past the near plane can be wider than the image; no wider is drawn.
            let max_width = (proj.width + proj.height) as f32;
            out.push(Some(raster::HairVertex {
                xy: Vec2::new(x, y),
                depth,
                width: (width * proj.focal / depth).min(max_width),
                colour,
                opacity: scene.hair_opacity,
            }));
        }
    }
    out
}
