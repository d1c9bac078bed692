//! What accuracy costs in time: the ladder of approximations between the reference renderer and
//! the seed's method, each rung timed and compared with the reference on the same image.
//!
//! Errors are over hair pixels (where visible hair covers at least a quarter of the pixel), per pixel
//! `e = sqrt(mean over RGB of (x - x_ref)^2)`, and relative to `M`, the mean reference luminance
//! over those pixels:
//! - relative RMSE `sqrt(mean e^2) / M`;
//! - relative mean error `(mean lum(x) - mean lum(x_ref)) / M` (signed: negative is too dark);
//! - PSNR `20 log10(peak / sqrt(mean e^2))`, `peak` the largest reference channel value there;
//! - worst 1 %: the 99th percentile of `e / M`.
//!
//! The reference is itself a Monte Carlo estimate; its noise is estimated from the convergence
//! rungs (error^2 of N samples = sigma_N^2 + sigma_ref^2 with sigma^2 proportional to 1/N).

use crate::bake::{Attributes, Source};
use crate::environment::luminance_f64 as luminance;
use crate::environment::prefilter::Params;
use crate::pipeline::{BakeOptions, Planning, Session};
use crate::render::{self, Background, Frame, Geometry, View};
use crate::scene::Scene;
use crate::shading::reference::{Options, Visibility};
use crate::shading::{HairSample, Shader};
use glam::Vec3;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

/// Errors of an image against the reference over the hair pixels.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ErrorStats {
    pub rmse: f64,
    pub mean: f64,
    pub psnr_db: f64,
    pub worst_1pct: f64,
    pub pixels: usize,
    /// The reference's mean luminance over the pixels compared (0 where there are none).
    pub reference_mean: f64,
}

/// Per-pixel RGB error `e` (see the module doc).
fn pixel_error(a: [f32; 4], b: [f32; 4]) -> f64 {
    ((0..3).map(|c| (f64::from(a[c]) - f64::from(b[c])).powi(2)).sum::<f64>() / 3.0).sqrt()
}

/// Compares `image` with `reference` over the pixels `mask` marks (see the module doc).
pub fn compare(image: &Frame, reference: &Frame, mask: &[bool]) -> ErrorStats {
    assert_eq!(image.pixels.len(), reference.pixels.len(), "same size");
    let idx: Vec<usize> = (0..mask.len()).filter(|&i| mask[i]).collect();
    if idx.is_empty() {
        return ErrorStats::default();
    }
    let n = idx.len() as f64;
    let reference_mean = idx.iter().map(|&i| luminance(reference.pixels[i])).sum::<f64>() / n;
    let m = reference_mean.max(1e-12);
    let mut errors: Vec<f64> = idx.iter().map(|&i| pixel_error(image.pixels[i], reference.pixels[i])).collect();
    let mse = errors.iter().map(|e| e * e).sum::<f64>() / n;
    let mean = (idx.iter().map(|&i| luminance(image.pixels[i])).sum::<f64>() / n - m) / m;
    let peak = idx.iter().map(|&i| reference.pixels[i][..3].iter().fold(0.0f32, |a, &b| a.max(b))).fold(0.0f32, f32::max);
    errors.sort_by(f64::total_cmp);
    let p99 = errors[((errors.len() - 1) as f64 * 0.99).round() as usize];
    ErrorStats {
        rmse: mse.sqrt() / m,
        mean,
        psnr_db: if mse > 0.0 { 20.0 * (f64::from(peak) / mse.sqrt()).log10() } else { f64::INFINITY },
        worst_1pct: p99 / m,
        pixels: idx.len(),
        reference_mean,
    }
}

/// Paints hair white and skin black, for the mask.
struct Coverage;

impl Shader for Coverage {
    fn hair(&self, _: &HairSample) -> Vec3 {
        Vec3::ONE
    }

    fn skin(&self, _: usize, _: Vec3, _: Vec3) -> Vec3 {
        Vec3::ZERO
    }
}

/// Pixels where visible hair (in front of the skin) covers at least a quarter of the pixel.
pub fn hair_mask(scene: &Scene) -> Vec<bool> {
    hair_pixels(&coverage(scene))
}

/// Hair white, skin black, over a black background: a pixel's red is the visible hair's
/// coverage, its alpha the hair's and the skin's together.
pub(crate) fn coverage(scene: &Scene) -> Frame {
    let geometry = Geometry { hair: &scene.hair, skin: &scene.skin, opacity: scene.hair_opacity, environment: &scene.environment };
    let attributes = Attributes::placeholder(scene.hair.n_points());
    let view = View { background: Background::Black, ..scene.view };
    render::draw(&geometry, &attributes, &view, &Coverage, &|_, _, _| {}).0
}

/// Hair pixels of a coverage frame: visible hair covers at least a quarter.
pub(crate) fn hair_pixels(frame: &Frame) -> Vec<bool> {
    frame.pixels.iter().map(|p| p[0] >= 0.25).collect()
}

/// Skin pixels of a coverage frame: visible skin covers at least three quarters.
pub(crate) fn skin_pixels(frame: &Frame) -> Vec<bool> {
    frame.pixels.iter().map(|p| p[3] - p[0] >= 0.75).collect()
}

/// The coverage frame of frame `frame` of a session.
fn session_coverage(session: &Session, frame: Option<u32>) -> Frame {
    let view = View { background: Background::Black, ..session.view() };
    session.draw(frame, &view, &Coverage)
}

/// A heat map of `e / M` (0 black, through red and yellow, to white at `full_scale`); pixels
/// outside the mask are dark grey. RGB8, row-major.
pub fn heat_map(image: &Frame, reference: &Frame, mask: &[bool], full_scale: f64) -> Vec<u8> {
    let idx = (0..mask.len()).filter(|&i| mask[i]);
    let n = mask.iter().filter(|&&m| m).count().max(1) as f64;
    let m = (idx.map(|i| luminance(reference.pixels[i])).sum::<f64>() / n).max(1e-12);
    let mut out = Vec::with_capacity(mask.len() * 3);
    for i in 0..mask.len() {
        if !mask[i] {
            out.extend_from_slice(&[40, 40, 40]);
            continue;
        }
        let x = (pixel_error(image.pixels[i], reference.pixels[i]) / m / full_scale).clamp(0.0, 1.0);
        // Black -> red -> yellow -> white in thirds.
        let (r, g, b) = ((3.0 * x).min(1.0), (3.0 * x - 1.0).clamp(0.0, 1.0), (3.0 * x - 2.0).clamp(0.0, 1.0));
        out.extend_from_slice(&[(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8]);
    }
    out
}

/// One rung of the ladder.
#[derive(Clone, Debug)]
pub struct Rung {
    /// Short name (also the file name of its images).
    pub name: String,
    pub method: String,
    pub parameters: String,
    /// Seconds to the image from the built scene: bake, prefilter and frame, as this rung needs.
    pub seconds: f64,
    /// Of which the frame itself (prefilter, shading and rasterising; the rotation for an
    /// animated frame): what every further frame of a shot costs.
    pub frame_seconds: f64,
    pub error: ErrorStats,
    pub image: Frame,
    /// Which reference it is compared with (0: the still, 1: the animated frame).
    pub against: usize,
}

/// Runs of each default-path rung and of each rotated animated frame: the one the targets judge
/// takes about a second, a rotated frame a fraction of one, where a shared machine's load moves
/// a single run by a fifth to a half, so its time is the median run's.
pub const DEFAULT_PATH_RUNS: usize = 3;

/// A value and the time it took (all of it, and its frame).
struct Timed<T> {
    value: T,
    seconds: f64,
    frame_seconds: f64,
}

/// `f` run `runs` times (at least once): the run of the median time, with its value (the runs
/// are deterministic, so every value is the same).
fn median_of<T>(runs: usize, mut f: impl FnMut() -> Timed<T>) -> Timed<T> {
    let mut all: Vec<Timed<T>> = (0..runs.max(1)).map(|_| f()).collect();
    all.sort_by(|a, b| a.seconds.total_cmp(&b.seconds));
    let middle = all.len() / 2;
    all.swap_remove(middle)
}

/// What one more frame of a warm shot costs: `run` once untimed (what a shot makes once, for
/// every frame after: its environment's prefilter, the bake's skin lobe), then the median of
/// `DEFAULT_PATH_RUNS` timed runs (each the same deterministic frame).
fn warm_median<T>(mut run: impl FnMut() -> T) -> Timed<T> {
    run();
    median_of(DEFAULT_PATH_RUNS, || {
        let t = Instant::now();
        let value = run();
        let seconds = t.elapsed().as_secs_f64();
        Timed { value, seconds, frame_seconds: seconds }
    })
}

/// The ladder's configuration.
#[derive(Clone, Debug)]
pub struct Config {
    /// Samples per point of the reference the rungs are compared with.
    pub truth_samples: u32,
    /// Sample counts of the reference's own convergence rungs.
    pub reference_samples: Vec<u32>,
    /// Samples of the exact-environment rung (virtual-sphere visibility).
    pub exact_samples: u32,
    /// Rays of the ray-traced bakes.
    pub bake_rays: Vec<u32>,
    /// K of the seed's method at the default prefilter, and prefilter sizes at the scene's K.
    pub normals: Vec<u32>,
    pub map_sizes: Vec<(usize, usize)>,
    /// The animated frame: twist of this amplitude, frame 23 of 24 (none: no animation rungs).
    pub twist: Option<f32>,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            truth_samples: 128,
            reference_samples: vec![4, 16, 32],
            exact_samples: 64,
            bake_rays: vec![64, 256],
            normals: vec![2, 4, 8, 16, 32],
            map_sizes: vec![(8, 16), (16, 32), (32, 64), (64, 128)],
            twist: Some(1.0),
        }
    }
}

impl Config {
    /// A short ladder (K 2 and 8, maps 8/16 and 16/32, one bake of 16 rays): a smoke test of
    /// the command, not a measurement.
    pub fn quick(self) -> Config {
        Config { bake_rays: vec![16], normals: vec![2, 8], map_sizes: vec![(8, 16), (16, 32)], exact_samples: 16, ..self }
    }
}

/// The ladder's result: the rungs and the reference images they are compared with.
pub struct Ladder {
    pub rungs: Vec<Rung>,
    /// The still's reference, and the animated frame's if any.
    pub references: Vec<(Frame, f64)>,
    pub masks: Vec<Vec<bool>>,
    /// The skin pixels of each reference (visible skin covering three quarters of the pixel),
    /// for the split of the error between hair and skin.
    pub skin_masks: Vec<Vec<bool>>,
    /// Estimated relative RMSE of the reference itself.
    pub reference_noise: f64,
}

/// Why a ladder cannot run.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum LadderError {
    #[error("the {width}x{height} image has no hair pixels (visible hair covering a quarter of a pixel): use more strands or a larger image")]
    NoHairPixels { width: usize, height: usize },
    #[error("cancelled")]
    Cancelled,
}

/// Runs the ladder on `scene` (see `Config`); `log` receives a line per step. Fails, before any
/// work, when the image has no hair pixels to compare.
pub fn ladder(scene: &Scene, config: &Config, log: &dyn Fn(&str)) -> Result<Ladder, LadderError> {
    ladder_with(scene, config, log, &AtomicBool::new(false))
}

/// The steps (`log` lines) of a ladder of `config`, at most: those of a scene with lights (two
/// more default-path variants and one more animated rung than without).
pub fn steps(config: &Config) -> u64 {
    let c = config;
    let still = 1 + c.reference_samples.len() + 2 * c.bake_rays.len() + 1 + c.normals.len() + c.map_sizes.len() + 2 + 2 + 1 + 2;
    let animated = if c.twist.is_some() { 1 + 2 + 2 + 1 } else { 0 };
    (still + animated) as u64
}

/// The payload a cancelled ladder unwinds with, out of a render or bake in progress, to
/// `ladder_with` (`resume_unwind`: no panic message).
struct Stop;

/// `ladder`, stopped once `cancel` is set (`LadderError::Cancelled`): before its next step, and
/// within a render or bake in progress at its next progress report.
pub fn ladder_with(scene: &Scene, config: &Config, log: &dyn Fn(&str), cancel: &AtomicBool) -> Result<Ladder, LadderError> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| ladder_steps(scene, config, log, cancel))) {
        Ok(result) => result,
        Err(payload) if payload.is::<Stop>() => Err(LadderError::Cancelled),
        Err(payload) => std::panic::resume_unwind(payload),
    }
}

/// Out of a cancelled bake, to `ladder_with`.
fn unwind<T, E>(_: E) -> T {
    std::panic::resume_unwind(Box::new(Stop))
}

fn ladder_steps(scene: &Scene, config: &Config, log: &dyn Fn(&str), cancel: &AtomicBool) -> Result<Ladder, LadderError> {
    let stopped = || cancel.load(std::sync::atomic::Ordering::SeqCst);
    let log = |line: &str| if cancel.load(std::sync::atomic::Ordering::SeqCst) { Err(LadderError::Cancelled) } else { log(line); Ok(()) };
    let cover = coverage(scene);
    let (mask, skin_mask) = (hair_pixels(&cover), skin_pixels(&cover));
    let pixels = mask.iter().filter(|&&m| m).count();
    if pixels == 0 {
        return Err(LadderError::NoHairPixels { width: scene.view.width, height: scene.view.height });
    }
    // Renders stop at their next progress report once cancelled; bakes at their next batch.
    let quiet = |_: render::Stage, _: u64, _: u64| {
        if stopped() {
            std::panic::resume_unwind(Box::new(Stop))
        }
    };
    let view = scene.view;
    let mut rungs = Vec::new();
    // The scene as written: the reference, the bakes and the exact-environment rungs.
    let mut written = Session::new(scene.clone(), &Planning::AsWritten);
    let traced = |session: &Session, frame: Option<u32>, samples: u32, seed: u64| {
        let t = Instant::now();
        let options = Options { samples, seed, visibility: Visibility::Traced };
        let (frame, _) = session.reference(frame, &view, &options, &quiet);
        (frame, t.elapsed().as_secs_f64())
    };
    log(&format!("reference, {} samples per point", config.truth_samples))?;
    let truth = traced(&written, None, config.truth_samples, 1);
    for &n in &config.reference_samples {
        log(&format!("reference, {n} samples"))?;
        let (image, seconds) = traced(&written, None, n, 2);
        rungs.push(Rung {
            name: format!("reference-{n}"),
            method: "reference (ray-traced visibility per sample)".into(),
            parameters: format!("{n} samples"),
            seconds,
            frame_seconds: seconds,
            error: compare(&image, &truth.0, &mask),
            image,
            against: 0,
        });
    }
    // Noise of the truth from the highest-N convergence rung: err^2 = s^2 (1/N + 1/N_truth).
    let reference_noise = config.reference_samples.last().zip(rungs.last()).map_or(0.0, |(&n, r)| {
        r.error.rmse / (1.0 + f64::from(config.truth_samples) / f64::from(n)).sqrt()
    });

    // Bakes: ray-traced at each K, and the skin source.
    let mut bakes: Vec<(String, u32, Attributes, f64)> = Vec::new();
    for &k in &config.bake_rays {
        log(&format!("ray-traced bake, K = {k}"))?;
        let t = Instant::now();
        let options = BakeOptions { source: Source::Raytrace, rays: k, ..Default::default() };
        let (bake, _) = written.bake(&options, None, &|_, _| {}, cancel).unwrap_or_else(unwind);
        bakes.push((format!("ray-traced bake K={k}"), k, bake.attributes, t.elapsed().as_secs_f64()));
    }
    log("skin-source bake")?;
    let t = Instant::now();
    let skin_options = BakeOptions { source: Source::Skin, ..Default::default() };
    let (skin_bake, _) = written.bake(&skin_options, None, &|_, _| {}, cancel).unwrap_or_else(unwind);
    let skin_time = t.elapsed().as_secs_f64();

    for (bake_name, k, attributes, bake_time) in &bakes {
        log(&format!("exact environment, {bake_name}"))?;
        written.use_bake(attributes.clone(), None);
        let t = Instant::now();
        let options = Options { samples: config.exact_samples, seed: 3, visibility: Visibility::Model };
        let (image, _) = written.reference(None, &view, &options, &quiet);
        rungs.push(Rung {
            name: format!("exact-env-bake{k}"),
            method: "baked N_O/h_O, virtual sphere, exact environment".into(),
            parameters: format!("{bake_name}, {} samples", config.exact_samples),
            seconds: bake_time + t.elapsed().as_secs_f64(),
            frame_seconds: t.elapsed().as_secs_f64(),
            error: compare(&image, &truth.0, &mask),
            image,
            against: 0,
        });
    }
    // The seed's method on the first ray-traced bake: each rung a session of the scene with its
    // K or maps, timed from the prefilter to the image.
    let (bake_name, _, attributes, bake_time) = &bakes[0];
    let default_params = scene.prefilter;
    let seed_rung = |rungs: &mut Vec<Rung>, name: String, scene_k: Scene, attributes: &Attributes, bake: (&str, f64), method: &str| {
        let params = scene_k.prefilter;
        let normals = scene_k.material.normals;
        let mut session = Session::new(scene_k, &Planning::AsWritten);
        session.use_bake(attributes.clone(), None);
        let t = Instant::now();
        let (image, _) = session.frame(None, &view, &quiet);
        rungs.push(Rung {
            name,
            method: method.into(),
            parameters: format!("{}, K={}, maps {}/{}", bake.0, normals, params.diffuse_size, params.specular_size),
            seconds: bake.1 + t.elapsed().as_secs_f64(),
            frame_seconds: t.elapsed().as_secs_f64(),
            error: compare(&image, &truth.0, &mask),
            image,
            against: 0,
        });
    };
    let bake = (bake_name.as_str(), *bake_time);
    for &k in &config.normals {
        log(&format!("seed's method, K = {k}"))?;
        let mut s = scene.clone();
        s.material.normals = k;
        seed_rung(&mut rungs, format!("seed-k{k}"), s, attributes, bake, "seed: prefiltered, K normals");
    }
    for &(d, sp) in &config.map_sizes {
        if (d, sp) == (default_params.diffuse_size, default_params.specular_size) {
            continue;
        }
        log(&format!("seed's method, maps {d}/{sp}"))?;
        let mut s = scene.clone();
        s.prefilter = Params { diffuse_size: d, specular_size: sp, ..default_params };
        seed_rung(&mut rungs, format!("seed-maps{d}-{sp}"), s, attributes, bake, "seed: prefiltered, K normals");
    }
    log("seed's method as planned")?;
    let planned = Session::new(scene.clone(), &Planning::Plan(crate::plan::Request::default()));
    seed_rung(&mut rungs, "seed-planned".into(), planned.scene().clone(), attributes, bake, "seed as the planner sets it");
    log("seed's method on the skin source")?;
    seed_rung(&mut rungs, "seed-skin-source".into(), scene.clone(), &skin_bake.attributes, ("skin source", skin_time), "seed on the skin source");
    // Calibrated against traced rays (`bake::calibrate`): each source, and the default path
    // (planned, calibrated, the planned source), timed from the built scene to the image.
    let mut calibrated = Vec::new();
    for (name, source, label) in [("seed-skin-calibrated", Source::Skin, "skin source, calibrated"), ("seed-raytrace-calibrated", Source::Raytrace, "ray-traced bake, calibrated")] {
        log(&format!("seed's method, {label}"))?;
        let t = Instant::now();
        let mut session = Session::new(scene.clone(), &Planning::AsWritten);
        let options = BakeOptions { source, rays: config.bake_rays[0], calibrate: true, ..Default::default() };
        let (bake, _) = session.bake(&options, None, &|_, _| {}, cancel).unwrap_or_else(unwind);
        calibrated.push(bake.clone());
        session.adopt(bake, None);
        let t_frame = Instant::now();
        let (image, _) = session.frame(None, &view, &quiet);
        let p = scene.prefilter;
        rungs.push(Rung {
            name: name.into(),
            method: format!("seed on the {label}"),
            parameters: format!("K={}, maps {}/{}, {} rays", scene.material.normals, p.diffuse_size, p.specular_size, config.bake_rays[0]),
            seconds: t.elapsed().as_secs_f64(),
            frame_seconds: t_frame.elapsed().as_secs_f64(),
            error: compare(&image, &truth.0, &mask),
            image,
            against: 0,
        });
    }
    log("the default path: planned, calibrated")?;
    let options = BakeOptions { rays: config.bake_rays[0], ..Default::default() };
    // The whole path from the built scene: plan, bake and calibration, frame.
    let default_path = |scene: Scene| {
        let t = Instant::now();
        let mut session = Session::new(scene, &Planning::Plan(crate::plan::Request::default()));
        let (bake, _) = session.bake(&options, None, &|_, _| {}, cancel).unwrap_or_else(unwind);
        session.adopt(bake, None);
        let t_frame = Instant::now();
        let (image, _) = session.frame(None, &view, &quiet);
        Timed { value: (session, image), seconds: t.elapsed().as_secs_f64(), frame_seconds: t_frame.elapsed().as_secs_f64() }
    };
    let Timed { value: (default, image), seconds, frame_seconds } = median_of(DEFAULT_PATH_RUNS, || default_path(scene.clone()));
    let (d, p) = (default.scene(), default.scene().prefilter);
    let lit = !default.lights().is_empty();
    rungs.push(Rung {
        name: "default-path".into(),
        method: if lit { "the default path: planned source, calibrated, lights + residual".into() } else { "the default path: planned source, calibrated".into() },
        parameters: format!(
            "{:?} source, K={}, maps {}/{}{}",
            default.bake_options(&options).source,
            d.material.normals,
            p.diffuse_size,
            p.specular_size,
            if lit { format!(", {} shadowed lights ({})", default.lights().len(), default.shadows().name()) } else { String::new() }
        ),
        seconds,
        frame_seconds,
        error: compare(&image, &truth.0, &mask),
        image,
        against: 0,
    });
    // The same path with the other shadowing technique, and with the lights left to the virtual
    // sphere (the seed's method alone).
    use crate::scene::desc::{LightsDesc, ShadowsDesc};
    let other = match default.shadows() {
        crate::shading::lights::Technique::Rays => ShadowsDesc::Maps,
        crate::shading::lights::Technique::Maps { .. } => ShadowsDesc::Rays,
    };
    let variants = [
        ("default-path-rays", "the default path, lights shadowed by traced rays", LightsDesc::Auto, ShadowsDesc::Rays),
        ("default-path-maps", "the default path, lights shadowed by deep shadow maps", LightsDesc::Auto, ShadowsDesc::Maps),
        ("default-path-no-lights", "the default path, lights off: the seed's method on the whole map", LightsDesc::Off, ShadowsDesc::Auto),
    ];
    for (name, method, lights, shadows) in variants.into_iter().filter(|v| lit && (v.2 == LightsDesc::Off || v.3 == other)) {
        log(method)?;
        let Timed { value: (session, image), seconds, frame_seconds } = median_of(DEFAULT_PATH_RUNS, || default_path(Scene { lights, shadows, ..scene.clone() }));
        let (d, p) = (session.scene(), session.scene().prefilter);
        rungs.push(Rung {
            name: name.into(),
            method: method.into(),
            parameters: format!(
                "{:?} source, K={}, maps {}/{}{}",
                session.bake_options(&options).source,
                d.material.normals,
                p.diffuse_size,
                p.specular_size,
                if session.lights().is_empty() { String::new() } else { format!(", {} shadowed lights ({})", session.lights().len(), session.shadows().name()) }
            ),
            seconds,
            frame_seconds,
            error: compare(&image, &truth.0, &mask),
            image,
            against: 0,
        });
    }

    let mut references = vec![truth];
    let mut masks = vec![mask];
    let mut skin_masks = vec![skin_mask];
    if let Some(amplitude) = config.twist {
        use crate::skin::deform::{Deformer, SkinMotion};
        let animated = Scene { motion: Some(SkinMotion::Deform { deformer: Deformer::Twist, amplitude, frames: 24 }), ..scene.clone() };
        let frame = Some(23);
        let mut shot = Session::new(animated, &Planning::AsWritten);
        log(&format!("reference of the animated frame (twist {amplitude}), {} samples", config.truth_samples))?;
        let truth = traced(&shot, frame, config.truth_samples, 1);
        let cover = session_coverage(&shot, frame);
        let mask = hair_pixels(&cover);
        skin_masks.push(skin_pixels(&cover));
        shot.environment();
        // The calibrated rest bakes (skin source, ray-traced), as the default path shoots them.
        for (rung_name, rest, rest_name) in [("rotated-raytrace", &calibrated[1], bake_name.as_str()), ("rotated-skin", &calibrated[0], "skin source")] {
            log(&format!("animated frame: rotated N_O ({rest_name})"))?;
            let Timed { value: image, seconds, .. } = warm_median(|| {
                shot.adopt(rest.clone(), None);
                shot.frame(frame, &view, &quiet).0
            });
            rungs.push(Rung {
                name: rung_name.into(),
                method: "animated frame: N_O rotated from the calibrated rest bake".into(),
                parameters: format!("{rest_name} at rest, twist {amplitude}, frame 23"),
                seconds,
                frame_seconds: seconds,
                error: compare(&image, &truth.0, &mask),
                image,
                against: 1,
            });
        }
        for (rung_name, source, label) in [("rebaked-raytrace", Source::Raytrace, bake_name.as_str()), ("rebaked-skin", Source::Skin, "skin source")] {
            log(&format!("animated frame: re-bake ({label})"))?;
            let t = Instant::now();
            let options = BakeOptions { source, rays: config.bake_rays[0], calibrate: true, ..Default::default() };
            let (bake, _) = shot.bake(&options, frame, &|_, _| {}, cancel).unwrap_or_else(unwind);
            shot.adopt(bake, frame);
            let t_frame = Instant::now();
            let (image, _) = shot.frame(frame, &view, &quiet);
            let frame_seconds = t_frame.elapsed().as_secs_f64();
            rungs.push(Rung {
                name: rung_name.into(),
                method: "animated frame: re-baked (calibrated) at the frame".into(),
                parameters: format!("{label} at frame 23, twist {amplitude}"),
                seconds: t.elapsed().as_secs_f64(),
                frame_seconds,
                error: compare(&image, &truth.0, &mask),
                image,
                against: 1,
            });
        }
        if lit {
            // The rest bake rotated, shaded with the lights shadowed through the frame's strands.
            log("animated frame: rotated N_O (ray-traced), lights + residual")?;
            let lit_scene = Scene { lights: crate::scene::desc::LightsDesc::On, ..shot.scene().clone() };
            let mut lit_shot = Session::new(lit_scene, &Planning::AsWritten);
            let Timed { value: image, seconds, .. } = warm_median(|| {
                lit_shot.adopt(calibrated[1].clone(), None);
                lit_shot.frame(frame, &view, &quiet).0
            });
            rungs.push(Rung {
                name: "rotated-raytrace-lights".into(),
                method: "animated frame: N_O rotated from the calibrated rest bake, lights + residual".into(),
                parameters: format!("{bake_name} at rest, twist {amplitude}, frame 23, {} shadowed lights", lit_shot.lights().len()),
                seconds,
                frame_seconds: seconds,
                error: compare(&image, &truth.0, &mask),
                image,
                against: 1,
            });
        }
        references.push(truth);
        masks.push(mask);
    }
    Ok(Ladder { rungs, references, masks, skin_masks, reference_noise })
}

/// Indices of the rungs on the Pareto front of (seconds, relative RMSE) among those compared
/// with reference `against`: no other rung is both faster and more accurate. Sorted by time.
pub fn pareto_front(rungs: &[Rung], against: usize) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..rungs.len()).filter(|&i| rungs[i].against == against).collect();
    idx.sort_by(|&a, &b| rungs[a].seconds.total_cmp(&rungs[b].seconds).then(rungs[a].error.rmse.total_cmp(&rungs[b].error.rmse)));
    let mut best = f64::INFINITY;
    idx.into_iter()
        .filter(|&i| {
            let keep = rungs[i].error.rmse < best;
            if keep {
                best = rungs[i].error.rmse;
            }
            keep
        })
        .collect()
}

/// A rung with only a name, a time and an RMSE (for tests of what is drawn from them).
#[cfg(test)]
pub(crate) fn test_rung(name: &str, seconds: f64, rmse: f64) -> Rung {
    Rung {
        name: name.into(),
        method: String::new(),
        parameters: String::new(),
        seconds,
        frame_seconds: seconds,
        error: ErrorStats { rmse, ..Default::default() },
        image: Frame { width: 1, height: 1, pixels: vec![[0.0; 4]] },
        against: 0,
    }
}

/// A rung as the tables show it against reference `against`: whether it is on the Pareto front,
/// its speed-up against that reference, and its relative mean over the skin pixels.
pub struct Row<'a> {
    pub rung: &'a Rung,
    pub front: bool,
    pub speed_up: f64,
    pub skin_mean: f64,
}

/// The rungs compared with reference `against`, in ladder order, as the tables show them.
pub fn rows(ladder: &Ladder, against: usize) -> Vec<Row<'_>> {
    let (reference, ref_seconds) = &ladder.references[against];
    let front = pareto_front(&ladder.rungs, against);
    ladder
        .rungs
        .iter()
        .enumerate()
        .filter(|(_, r)| r.against == against)
        .map(|(i, rung)| Row {
            rung,
            front: front.contains(&i),
            speed_up: ref_seconds / rung.seconds.max(1e-9),
            skin_mean: compare(&rung.image, reference, &ladder.skin_masks[against]).mean,
        })
        .collect()
}

/// The hair and skin pixels of reference `against`.
pub fn pixel_counts(ladder: &Ladder, against: usize) -> (usize, usize) {
    let count = |mask: &[bool]| mask.iter().filter(|&&m| m).count();
    (count(&ladder.masks[against]), count(&ladder.skin_masks[against]))
}

/// The ladder as a Markdown table.
pub fn table(ladder: &Ladder) -> String {
    use std::fmt::Write;
    let mut md = String::new();
    for (against, (_, ref_seconds)) in ladder.references.iter().enumerate() {
        let _ = writeln!(
            md,
            "{}\n\n| rung | method | parameters | time | of which frame | speed-up vs reference | rel. RMSE | rel. mean | PSNR | worst 1 % | skin pixels: rel. mean |\n|---|---|---|---|---|---|---|---|---|---|---|",
            if against == 0 { "Still frame:" } else { "Animated frame:" }
        );
        for Row { rung: r, front, speed_up, skin_mean } in rows(ladder, against) {
            let _ = writeln!(
                md,
                "| {}{} | {} | {} | {:.2} s | {:.2} s | {speed_up:.0}x | {:.2} % | {:+.2} % | {:.1} dB | {:.1} % | {:+.2} % |",
                r.name,
                if front { " *" } else { "" },
                r.method,
                r.parameters,
                r.seconds,
                r.frame_seconds,
                100.0 * r.error.rmse,
                100.0 * r.error.mean,
                r.error.psnr_db,
                100.0 * r.error.worst_1pct,
                100.0 * skin_mean
            );
        }
        let (pixels, skin) = pixel_counts(ladder, against);
        let _ = writeln!(md, "\nReference: {ref_seconds:.1} s; {pixels} hair pixels (the errors), {skin} skin pixels (the last column). `*`: on the Pareto front of time and RMSE.\n");
    }
    let _ = writeln!(md, "Estimated noise of the reference itself: {:.2} % relative RMSE.", 100.0 * ladder.reference_noise);
    md
}

/// Why a ladder's report could not be written.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("creating {path}: {source}")]
    Directory { path: std::path::PathBuf, source: std::io::Error },
    #[error("writing {path}: {source}")]
    Write { path: std::path::PathBuf, source: crate::fsutil::WriteError },
    #[error(transparent)]
    Plot(#[from] super::plot::PlotError),
    #[error(transparent)]
    Output(#[from] crate::render::output::OutputError),
}

/// Writes a ladder's report into `dir`: `accuracy.md` (returned too), the plots
/// (`accuracy-still.png|svg`, `accuracy-animated.png|svg`), every rung's image and a heat map
/// per rung (`heat/`, at a fixed scale: 50 % of the mean hair radiance is white, so rungs
/// compare). `name` names the scene and `scene` is the one the ladder ran on.
pub fn write_report(ladder: &Ladder, scene: &Scene, name: &str, truth_samples: u32, dir: &std::path::Path) -> Result<String, ReportError> {
    use crate::render::output::encode_png;
    let heat = dir.join("heat");
    std::fs::create_dir_all(&heat).map_err(|source| ReportError::Directory { path: heat.clone(), source })?;
    let write = |path: std::path::PathBuf, bytes: &[u8]| crate::fsutil::write_atomic(&path, bytes).map_err(|source| ReportError::Write { path, source });
    for r in &ladder.rungs {
        let (reference, _) = &ladder.references[r.against];
        let rgb = heat_map(&r.image, reference, &ladder.masks[r.against], 0.5);
        write(heat.join(format!("{}.png", r.name)), &super::plot::encode_rgb_png(&rgb, r.image.width as u32, r.image.height as u32)?)?;
        write(dir.join(format!("{}.png", r.name)), &encode_png(&r.image, scene.exposure)?)?;
    }
    for (i, (reference, _)) in ladder.references.iter().enumerate() {
        let file = if i == 0 { "reference.png" } else { "reference-animated.png" };
        write(dir.join(file), &encode_png(reference, scene.exposure)?)?;
    }
    let caption = format!("{} strands, {}x{}", scene.hair.n_strands(), scene.view.width, scene.view.height);
    for (i, title) in ["still frame", "animated frame (twist 1.0, frame 23)"].iter().enumerate().take(ladder.references.len()) {
        let series = super::plot::Series { title, rungs: &ladder.rungs, against: i };
        let (svg, png) = super::plot::error_vs_time(&caption, &series, 1000, 700)?;
        let stem = if i == 0 { "accuracy-still" } else { "accuracy-animated" };
        write(dir.join(format!("{stem}.svg")), svg.as_bytes())?;
        write(dir.join(format!("{stem}.png")), &png)?;
    }
    let md = format!(
        "Scene {name}: {} strands, {} CPs, tessellation {}, {}x{}; environment {}x{}. Reference {truth_samples} samples per point.\n\n{}",
        scene.hair.n_strands(),
        scene.hair.n_points(),
        scene.view.tessellation,
        scene.view.width,
        scene.view.height,
        scene.environment.width,
        scene.environment.height,
        table(ladder)
    );
    write(dir.join("accuracy.md"), md.as_bytes())?;
    Ok(md)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(values: &[f32]) -> Frame {
        Frame { width: values.len(), height: 1, pixels: values.iter().map(|&v| [v, v, v, 1.0]).collect() }
    }

    #[test]
    fn error_statistics_match_hand_computed_values() {
        let reference = frame(&[1.0, 2.0, 3.0, 100.0]);
        let image = frame(&[1.0, 2.5, 2.0, 0.0]);
        let mask = [true, true, true, false];
        let e = compare(&image, &reference, &mask);
        // M = 2; errors 0, 0.5, 1; mean lum of image 5.5/3 against 2.
        assert!((e.rmse - ((0.25f64 + 1.0) / 3.0).sqrt() / 2.0).abs() < 1e-9);
        assert!((e.mean - (5.5 / 3.0 - 2.0) / 2.0).abs() < 1e-9);
        assert!((e.psnr_db - 20.0 * (3.0 / ((1.25f64) / 3.0).sqrt()).log10()).abs() < 1e-9);
        assert!((e.worst_1pct - 0.5).abs() < 1e-9);
        assert_eq!(e.pixels, 3);
        assert_eq!(compare(&reference, &reference, &mask).rmse, 0.0);
    }

    #[test]
    fn the_pareto_front_keeps_only_undominated_rungs() {
        let rung = test_rung;
        let rungs = vec![rung("slow-good", 10.0, 0.01), rung("fast-bad", 0.1, 0.2), rung("dominated", 5.0, 0.3), rung("middle", 1.0, 0.05)];
        assert_eq!(pareto_front(&rungs, 0), vec![1, 3, 0]);
    }
}
