//! Drawing a frame: tessellate the strands, rasterise them with the skin (`raster::cover`: the
//! fragments that show in front of each pixel's opaque point), ask a `shading::Shader` for the
//! colour of the skin vertices and of the tessellated points those fragments read (about half
//! the hair points on the default frame, and under half of the skin vertices: the rest are
//! behind the skin, under denser fur or facing away), and composite (`raster::resolve`). Which
//! fragments show never depends on colour, so the frame is the one shading every point would
//! give, bit for bit.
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
use std::any::Any;
use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Mutex, PoisonError};
use std::time::{Duration, Instant};

/// A rendered frame: linear RGBA, row-major from the top; A is hair and skin coverage.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<[f32; 4]>,
}

/// The stages that report progress, in the order a draw runs them: `Raster` (the cover pass),
/// `Skin` (the skin vertices a fragment that shows reads, `Shader::skin`), `Shade` (the hair
/// points, likewise); the composite after them does not report.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    Skin,
    Shade,
    Raster,
}

/// Progress reports from worker threads, and the way out of a draw its caller stops: once a
/// report unwinds (a cancelled job's callback panics), every worker skips its remaining shading
/// and `finish` re-raises that panic when the stage's workers are done. A stop is seen at the
/// next report (`SKIN_REPORT` vertices, `SHADE_REPORT` strands apart; covering reports every
/// tile) and waits for the items in flight (one per thread). Reports are taken one at a time and
/// a report that finds another under way is dropped (progress is advisory; a callback that
/// re-enters the pool cannot deadlock on it), so none follows the one that unwound.
struct Reporter<'a> {
    progress: &'a (dyn Fn(Stage, u64, u64) + Sync),
    stopped: AtomicBool,
    payload: Mutex<Option<Box<dyn Any + Send>>>,
}

impl<'a> Reporter<'a> {
    fn new(progress: &'a (dyn Fn(Stage, u64, u64) + Sync)) -> Self {
        Reporter { progress, stopped: AtomicBool::new(false), payload: Mutex::new(None) }
    }

    fn report(&self, stage: Stage, done: u64, total: u64) {
        let mut unwound = match self.payload.try_lock() {
            Ok(guard) => guard,
            Err(std::sync::TryLockError::Poisoned(e)) => e.into_inner(),
            Err(std::sync::TryLockError::WouldBlock) => return,
        };
        if unwound.is_some() {
            return;
        }
        if let Err(payload) = catch_unwind(AssertUnwindSafe(|| (self.progress)(stage, done, total))) {
            *unwound = Some(payload);
            self.stopped.store(true, Ordering::Relaxed);
        }
    }

    fn stopped(&self) -> bool {
        self.stopped.load(Ordering::Relaxed)
    }

    /// Re-raises the unwind of a report, if one unwound.
    fn finish(&self) {
        if let Some(payload) = self.payload.lock().unwrap_or_else(PoisonError::into_inner).take() {
            resume_unwind(payload);
        }
    }
}

/// Skin vertices and strands between progress reports (each also reports its first and last).
const SKIN_REPORT: u64 = 16;
const SHADE_REPORT: u64 = 64;

/// Where the time of a frame went, and how much was drawn.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RenderStats {
    pub shade: Duration,
    pub raster: Duration,
    pub hair_vertices: u64,
    /// Hair vertices shaded: those a visible fragment reads (the rest are hidden).
    pub shaded_vertices: u64,
    /// Skin vertices shaded: those a visible fragment reads.
    pub shaded_skin_vertices: u64,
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
/// it, coloured by `shader`. `progress(stage, done, total)` is called from worker threads, at
/// the first item of each stage and then every few dozen (`Reporter`); a callback that panics
/// stops the draw (its remaining covering and shading skipped) and the panic comes out of `draw`.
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
    let reporter = Reporter::new(progress);

    let start = Instant::now();
    let n_strands = geometry.hair.n_strands();
    // Strands are drawn in the Z order of their roots (`accel::morton_order`), so that the
    // segments a screen tile meets sit near each other in `hair`, and in cache (groom order
    // spreads neighbours over the whole array). Position j of `hair`'s strands is strand
    // `order[j]`. Fragments at exactly equal depth composite in this order.
    let order = crate::accel::morton_order(&geometry.hair.roots());
    let per_strand: Vec<Vec<Option<raster::HairVertex>>> =
        order.par_iter().map(|&s| strand_vertices(geometry, view.tessellation, &proj, s as usize)).collect();
    let mut hair = Vec::new();
    let mut segments = Vec::new();
    // Per position in `order`, the range of its strand's vertices in `hair`; per vertex, its index along the strand
    // (counting vertices behind the near plane, as `HairSample::vertex` does).
    let mut strand_starts = Vec::with_capacity(n_strands + 1);
    let mut along = Vec::new();
    for strand in per_strand {
        strand_starts.push(hair.len());
        let mut prev: Option<u32> = None;
        for (k, v) in strand.into_iter().enumerate() {
            match v {
                Some(v) => {
                    let i = hair.len() as u32;
                    hair.push(v);
                    along.push(k as u32);
                    if let Some(p) = prev {
                        segments.push([p, i]);
                    }
                    prev = Some(i);
                }
                None => prev = None,
            }
        }
    }
    strand_starts.push(hair.len());
    let skin: Vec<Option<raster::SkinVertex>> = geometry
        .skin
        .positions
        .par_iter()
        .map(|&p| proj.project(p).map(|(x, y, depth)| raster::SkinVertex { xy: Vec2::new(x, y), depth }))
        .collect();
    let triangles: Vec<[u32; 3]> =
        geometry.skin.triangles.iter().copied().filter(|t| t.iter().all(|&i| skin[i as usize].is_some())).collect();
    let skin: Vec<raster::SkinVertex> = skin.into_iter().map(|v| v.unwrap_or(raster::SkinVertex { xy: Vec2::ZERO, depth: 0.0 })).collect();
    let tessellate = start.elapsed();
    stats.hair_vertices = hair.len() as u64;
    stats.hair_segments = segments.len() as u64;

    // Cover first, then shade only the skin and hair vertices whose colour a visible fragment
    // reads: which fragments show depends on coverage and depth alone, so the frame is the one
    // that shading every vertex would give.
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
    let coverage = raster::cover(&input, &|d, t| reporter.report(Stage::Raster, d, t), &|| reporter.stopped());
    reporter.finish();
    let covering = start.elapsed();

    let start = Instant::now();
    // The skin vertices first (a stop skips the rest).
    let needed_skin = &coverage.needed_skin;
    debug_assert_eq!(geometry.skin.normals.len(), geometry.skin.positions.len(), "a normal per skin vertex");
    let (n_skin, skin_done) = (needed_skin.iter().filter(|&&n| n).count() as u64, AtomicU64::new(0));
    let skin_colours: Vec<Vec3> = (0..skin.len())
        .into_par_iter()
        .map(|i| {
            if !needed_skin[i] {
                return Vec3::ZERO;
            }
            let d = skin_done.fetch_add(1, Ordering::Relaxed) + 1;
            if d == 1 || d % SKIN_REPORT == 0 || d == n_skin {
                reporter.report(Stage::Skin, d, n_skin);
            }
            if reporter.stopped() {
                return Vec3::ZERO;
            }
            let (p, n) = (geometry.skin.positions[i], geometry.skin.normals.get(i).copied().unwrap_or(Vec3::Z));
            shader.skin(i, p, n)
        })
        .collect();
    reporter.finish();
    stats.shaded_skin_vertices = n_skin;
    let needed = &coverage.needed;
    let done = AtomicU64::new(0);
    let colours: Vec<Vec<Vec3>> = (0..n_strands)
        .into_par_iter()
        .map(|j| {
            let s = order[j] as usize;
            let (first, last) = (strand_starts[j], strand_starts[j + 1]);
            let mut out = vec![Vec3::ZERO; last - first];
            if needed[first..last].iter().any(|&n| n) {
                let fallback = strands::fallback_directions(&geometry.hair.points[geometry.hair.range(s)]);
                for (k, colour) in out.iter_mut().enumerate() {
                    if needed[first + k] && !reporter.stopped() {
                        *colour = shader.hair(&sample(geometry, attributes, view.tessellation, &proj, s, &fallback, along[first + k] as usize));
                    }
                }
            }
            let d = done.fetch_add(1, Ordering::Relaxed) + 1;
            if d == 1 || d % SHADE_REPORT == 0 || d == n_strands as u64 {
                reporter.report(Stage::Shade, d, n_strands as u64);
            }
            out
        })
        .collect();
    reporter.finish();
    let colours: Vec<Vec3> = colours.concat();
    stats.shaded_vertices = needed.iter().filter(|&&n| n).count() as u64;
    stats.shade = tessellate + start.elapsed();

    let start = Instant::now();
    let pixels = raster::resolve(&input, &coverage, &colours, &skin_colours, &background);
    stats.raster = covering + start.elapsed();
    stats.hair_fragments = coverage.stats.hair_fragments;
    stats.skin_pixels = coverage.stats.skin_pixels;
    (Frame { width: view.width, height: view.height, pixels }, stats)
}

/// The span and parameter of vertex `k` along a strand of `n_cps` CPs tessellated `steps` times
/// (the last span also holds the tip).
fn span_of(k: usize, n_cps: usize, steps: usize) -> (usize, f32) {
    let i = (k / steps).min(n_cps - 2);
    (i, (k - i * steps) as f32 / steps as f32)
}

/// Tessellated and projected vertices of strand `s`, in order along it; `None` where a vertex
/// is behind the near plane (which breaks the strand there).
fn strand_vertices(geometry: &Geometry, tessellation: u32, proj: &camera::Projection, s: usize) -> Vec<Option<raster::HairVertex>> {
    let range = geometry.hair.range(s);
    let cps = &geometry.hair.points[range.clone()];
    if cps.len() < 2 {
        return Vec::new();
    }
    let widths = &geometry.hair.widths[range];
    let steps = tessellation.max(1) as usize;
    let n = (cps.len() - 1) * steps + 1;
    // A strand just past the near plane can be wider than the image; no wider is drawn.
    let max_width = (proj.width + proj.height) as f32;
    (0..n)
        .map(|k| {
            let (i, t) = span_of(k, cps.len(), steps);
            let p = strands::catmull_rom(&strands::span(cps, i), t);
            let (x, y, depth) = proj.project(p)?;
            let width = widths[i] + (widths[i + 1] - widths[i]) * t;
            Some(raster::HairVertex { xy: Vec2::new(x, y), depth, width: (width * proj.focal / depth).min(max_width), opacity: geometry.opacity })
        })
        .collect()
}

/// The shading sample of vertex `k` along strand `s` (as `strand_vertices` placed it);
/// `fallback` is `strands::fallback_directions` of the strand's CPs.
fn sample(geometry: &Geometry, attributes: &Attributes, tessellation: u32, proj: &camera::Projection, s: usize, fallback: &[Vec3], k: usize) -> HairSample {
    let range = geometry.hair.range(s);
    let first = range.start;
    let cps = &geometry.hair.points[range.clone()];
    let widths = &geometry.hair.widths[range.clone()];
    let (n_o, h_o) = (&attributes.n_o[range.clone()], &attributes.h_o[range]);
    let (i, t) = span_of(k, cps.len(), tessellation.max(1) as usize);
    let span = strands::span(cps, i);
    let p = strands::catmull_rom(&span, t);
    HairSample {
        position: p,
        tangent: strands::tangent(&span, t, fallback[i]),
        view: (proj.eye - p).normalize_or(Vec3::Z),
        n_o: strands::lerp_normal(n_o[i], n_o[i + 1], t),
        h_o: h_o[i] + (h_o[i + 1] - h_o[i]) * t,
        strand: s,
        span_start: first + i,
        vertex: k,
        width: widths[i] + (widths[i + 1] - widths[i]) * t,
    }
}
