//! Drawing a frame: tessellate the strands, ask a `shading::Shader` for the colour of every
//! tessellated point and skin vertex, and rasterise both (`raster`).
//!
//! Each span between two CPs is split into `tessellation` pieces along the Catmull-Rom curve;
//! N_O and h_O are interpolated linearly between the span's CPs (N_O renormalised). Shading is per
//! tessellated point (Gouraud along the strand), the skin per vertex. A frame is a deterministic
//! function of its inputs. This module draws geometry, attributes and a `View`; it knows nothing
//! of scene files and plans.

pub mod camera;
pub mod output;
pub mod raster;

use crate::bake::Attributes;
use crate::environment::LatLong;
use crate::shading::{HairSample, Shader};
use crate::skin::Mesh;
use crate::strands::{self, Hair};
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

/// What the background of the frame shows (in scene files: `environment` or `black`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Background {
    Environment,
    Black,
}

/// How a frame looks at the geometry: camera, image size, tessellation and background.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct View {
    pub camera: camera::Camera,
    /// Image size, pixels (>= 1).
    pub width: usize,
    pub height: usize,
    /// Pieces each CP-to-CP span is split into (>= 1).
    pub tessellation: u32,
    pub background: Background,
}

/// What is drawn: the strands (with their opacity) and the skin, posed.
#[derive(Clone, Copy, Debug)]
pub struct Geometry<'a> {
    pub hair: &'a Hair,
    pub skin: &'a Mesh,
    /// Strand opacity in (0,1].
    pub opacity: f32,
    /// The environment the background shows (`Background::Environment`).
    pub environment: &'a LatLong,
}

/// Draws `geometry` with the per-CP `attributes` (one per CP of `geometry.hair`) as `view` sees
/// it, coloured by `shader`. `progress(stage, done, total)` is called from worker threads.
pub fn draw(
    geometry: &Geometry,
    attributes: &Attributes,
    view: &View,
    shader: &dyn Shader,
    progress: &(dyn Fn(Stage, u64, u64) + Sync),
) -> (Frame, RenderStats) {
    assert_eq!(attributes.len(), geometry.hair.n_points(), "one attribute per CP");
    let proj = view.camera.projection(view.width, view.height);
    let mut stats = RenderStats::default();

    let start = Instant::now();
    let n_strands = geometry.hair.n_strands();
    let done = AtomicU64::new(0);
    let per_strand: Vec<Vec<Option<raster::HairVertex>>> = (0..n_strands)
        .into_par_iter()
        .map(|s| {
            let v = strand_vertices(geometry, attributes, view.tessellation, shader, &proj, s);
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
    let skin: Vec<Option<raster::SkinVertex>> = geometry
        .skin
        .positions
        .par_iter()
        .zip(&geometry.skin.normals)
        .enumerate()
        .map(|(i, (&p, &n))| {
            let (x, y, depth) = proj.project(p)?;
            let colour = shader.skin(i, p, n);
            Some(raster::SkinVertex { xy: Vec2::new(x, y), depth, colour })
        })
        .collect();
    let triangles: Vec<[u32; 3]> =
        geometry.skin.triangles.iter().copied().filter(|t| t.iter().all(|&i| skin[i as usize].is_some())).collect();
    let skin: Vec<raster::SkinVertex> =
        skin.into_iter().map(|v| v.unwrap_or(raster::SkinVertex { xy: Vec2::ZERO, depth: 0.0, colour: Vec3::ZERO })).collect();
    stats.shade = start.elapsed();
    stats.hair_vertices = hair.len() as u64;
    stats.hair_segments = segments.len() as u64;

    let start = Instant::now();
    let input = raster::Input {
        width: view.width,
        height: view.height,
        hair: &hair,
        segments: &segments,
        skin: &skin,
        triangles: &triangles,
    };
    let environment: &LatLong = geometry.environment;
    let background = |x: usize, y: usize| match view.background {
        Background::Environment => environment.lookup(proj.ray(x as f32 + 0.5, y as f32 + 0.5)),
        Background::Black => Vec3::ZERO,
    };
    let (pixels, raster_stats) = raster::draw(&input, &background, &|d, t| progress(Stage::Raster, d, t));
    stats.raster = start.elapsed();
    stats.hair_fragments = raster_stats.hair_fragments;
    stats.skin_pixels = raster_stats.skin_pixels;
    (Frame { width: view.width, height: view.height, pixels }, stats)
}

/// Tessellated, projected and shaded vertices of strand `s`; `None` where a vertex is behind the
/// near plane (which breaks the strand there).
fn strand_vertices(
    geometry: &Geometry,
    attributes: &Attributes,
    tessellation: u32,
    shader: &dyn Shader,
    proj: &camera::Projection,
    s: usize,
) -> Vec<Option<raster::HairVertex>> {
    let range = geometry.hair.range(s);
    let first = range.start;
    let cps = &geometry.hair.points[range.clone()];
    if cps.len() < 2 {
        return Vec::new();
    }
    let widths = &geometry.hair.widths[range.clone()];
    let n_o = &attributes.n_o[range.clone()];
    let h_o = &attributes.h_o[range];
    let fallback = strands::fallback_directions(cps);
    let steps = tessellation.max(1);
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
            let sample = HairSample {
                position: p,
                tangent: strands::tangent(&span, t, fallback[i]),
                view: (proj.eye - p).normalize_or(Vec3::Z),
                n_o: strands::lerp_normal(n_o[i], n_o[i + 1], t),
                h_o: h_o[i] + (h_o[i + 1] - h_o[i]) * t,
                strand: s,
                span_start: first + i,
                vertex: out.len(),
                width: widths[i] + (widths[i + 1] - widths[i]) * t,
            };
            let width = sample.width;
            let colour = shader.hair(&sample);
            // A strand just past the near plane can be wider than the image; no wider is drawn.
            let max_width = (proj.width + proj.height) as f32;
            out.push(Some(raster::HairVertex {
                xy: Vec2::new(x, y),
                depth,
                width: (width * proj.focal / depth).min(max_width),
                colour,
                opacity: geometry.opacity,
            }));
        }
    }
    out
}
