//! Where the error falls: the default path and its alternatives against the reference, split
//! into hair pixels, skin pixels and the whole frame, over grooms (strand counts) and lightings
//! (the scene's own, its sky without the sun, probes). `bench split`.
//!
//! Per case (strands x lighting) the reference is rendered twice with different seeds at
//! `samples` per point each, and their average is the truth; half their difference is its noise,
//! stated per case for the relative mean and the relative RMSE (so a reader can see whether a
//! difference is resolved). The bakes do not depend on the lighting: each groom is baked once
//! per method and re-shaded under every lighting. Errors as in `accuracy` (`compare`), over
//! - hair: pixels where visible hair covers at least a quarter;
//! - skin: pixels where visible skin covers at least three quarters;
//! - frame: pixels the hair and skin together cover at least three quarters.

use super::accuracy::{ErrorStats, compare, coverage, hair_pixels, skin_pixels};
use crate::bake::Source;
use crate::bake::file::Bake;
use crate::pipeline::{BakeOptions, Planning, Session};
use crate::render::Frame;
use crate::scene::desc::{EnvironmentDesc, EnvironmentFileDesc, HairDesc, SceneDesc};
use crate::scene::{self, Scene, SceneError};
use crate::shading::reference::{Options, Visibility};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::Instant;

/// A lighting of the split.
#[derive(Clone, Debug, PartialEq)]
pub enum Lighting {
    /// The scene's own environment.
    Scene,
    /// The scene's procedural sky without its sun (only for a scene lit by the sky).
    NoSun,
    /// A lat-long probe file (.exr or .hdr).
    Probe(PathBuf),
    /// White light (radiance 1) from the elevations `[low, high)` degrees above the horizon
    /// (world z up), black elsewhere: where a method's error comes from, band by band.
    Band { low_deg: f32, high_deg: f32 },
    /// The residual map the planner leaves the seed's method under the inner lighting once it
    /// takes the environment's lights out, lit alone with lights off (the map itself where it
    /// takes none): that share's error by itself.
    Residual(Box<Lighting>),
}

/// Elevations of a `Lighting::Band` given as `LOW:HIGH` degrees (`-90 <= LOW < HIGH <= 90`).
pub fn parse_band(text: &str) -> Result<(f32, f32), String> {
    let (low, high) = text.split_once(':').ok_or_else(|| format!("band {text:?}: expected LOW:HIGH in degrees of elevation, as -10:20"))?;
    let number = |t: &str| t.trim().parse::<f32>().ok().filter(|v| v.is_finite()).ok_or_else(|| format!("band {text:?}: {t:?} is not a number of degrees"));
    let (low, high) = (number(low)?, number(high)?);
    if !(-90.0..=90.0).contains(&low) || !(-90.0..=90.0).contains(&high) || low >= high {
        return Err(format!("band {text:?}: needs -90 <= LOW < HIGH <= 90"));
    }
    Ok((low, high))
}

/// The environment of a `Lighting::Band`: 512 x 256, radiance 1 where a texel's centre lies at
/// an elevation in `[low, high)` degrees (the top band includes 90), 0 elsewhere.
pub fn band_environment(low_deg: f32, high_deg: f32) -> crate::environment::LatLong {
    crate::environment::LatLong::from_fn(512, 256, |d| {
        let elevation = d.z.clamp(-1.0, 1.0).asin().to_degrees();
        let inside = elevation >= low_deg && (elevation < high_deg || high_deg >= 90.0);
        glam::Vec3::splat(if inside { 1.0 } else { 0.0 })
    })
}

impl Lighting {
    pub fn name(&self) -> String {
        match self {
            Lighting::Scene => "scene's".into(),
            Lighting::NoSun => "sky, no sun".into(),
            Lighting::Probe(p) => p.file_stem().map_or_else(|| p.display().to_string(), |s| s.to_string_lossy().into_owned()),
            Lighting::Band { low_deg, high_deg } => format!("band {low_deg}..{high_deg} deg"),
            Lighting::Residual(inner) => format!("{}, residual", inner.name()),
        }
    }
}

/// What to measure.
#[derive(Clone, Debug)]
pub struct Config {
    /// Strand counts of the built-in groom (empty: the scene's own hair).
    pub strands: Vec<u32>,
    pub lightings: Vec<Lighting>,
    /// Reference samples per point of each of the two truth renders.
    pub samples: u32,
    /// Rays per CP of the ray-traced bake.
    pub rays: u32,
}

/// The methods compared, in table order.
pub const METHODS: [&str; 4] = ["default path (planned, calibrated)", "default path, uncalibrated", "ray-traced bake, calibrated", "default path, lights off"];

/// One method's errors in one case.
#[derive(Clone, Debug)]
pub struct Cell {
    pub hair: ErrorStats,
    pub skin: ErrorStats,
    pub frame: ErrorStats,
    /// The bake's time (shared by every lighting of the groom) and the frame's.
    pub bake_seconds: f64,
    pub frame_seconds: f64,
}

/// One case: a groom under a lighting.
#[derive(Clone, Debug)]
pub struct Case {
    pub strands: Option<u32>,
    pub lighting: String,
    /// Noise of the truth: relative mean over the hair pixels, and relative RMSE there; its
    /// relative mean over the skin pixels (0 where there are none).
    pub noise_mean: f64,
    pub noise_rmse: f64,
    pub noise_skin: f64,
    /// The truth's mean luminance over the hair, skin and covered pixels (0 where none).
    pub truth_mean: [f64; 3],
    pub reference_seconds: f64,
    /// Per `METHODS`.
    pub cells: Vec<Cell>,
}

/// Why a split cannot run.
#[derive(Debug, thiserror::Error)]
pub enum SplitError {
    #[error(transparent)]
    Scene(#[from] SceneError),
    #[error("--strands applies to a built-in groom, but the scene reads its hair from a file")]
    StrandsOfAFile,
    #[error("the sky without its sun needs a scene lit by the built-in sky; this one reads {0}")]
    NoSky(String),
    #[error("probe {0}: no such file")]
    MissingProbe(PathBuf),
    #[error("the {width}x{height} image of {strands:?} strands has no hair pixels: use more strands or a larger image")]
    NoHairPixels { width: usize, height: usize, strands: Option<u32> },
}

/// `desc` with `strands` and `lighting` applied.
fn variant(desc: &SceneDesc, strands: Option<u32>, lighting: &Lighting) -> Result<SceneDesc, SplitError> {
    let mut d = desc.clone();
    if let Some(n) = strands {
        match &mut d.hair {
            HairDesc::Groom(g) => g.strands = n,
            HairDesc::File(_) | HairDesc::Xgen(_) | HairDesc::Usd(_) => return Err(SplitError::StrandsOfAFile),
        }
    }
    match lighting {
        Lighting::Scene | Lighting::Band { .. } => {}
        Lighting::NoSun => match &mut d.environment {
            EnvironmentDesc::Sky(sky) => sky.sun_radius_deg = 0.0,
            EnvironmentDesc::File(f) => return Err(SplitError::NoSky(f.path.clone())),
        },
        Lighting::Residual(inner) => return variant(desc, strands, inner),
        Lighting::Probe(path) => {
            if !path.is_file() {
                return Err(SplitError::MissingProbe(path.clone()));
            }
            let path = std::path::absolute(path).unwrap_or_else(|_| path.clone());
            d.environment = EnvironmentDesc::File(EnvironmentFileDesc { path: path.to_string_lossy().into_owned(), intensity: 1.0, rotation_deg: 0.0, layer: None });
        }
    }
    Ok(d)
}

/// `scene` under `lighting`'s environment where it is not the scene's file or sky: a band's, or
/// the residual the planner leaves under the inner lighting, lights off.
fn lit(mut scene: Scene, lighting: &Lighting) -> Scene {
    match lighting {
        Lighting::Band { low_deg, high_deg } => scene.environment = band_environment(*low_deg, *high_deg),
        Lighting::Residual(inner) => {
            scene = lit(scene, inner);
            let planned = Session::new(scene.clone(), &Planning::Plan(Default::default()));
            // The regions the plan took, out of the map (`None`: it took none, the map stays).
            let p = planned.scene();
            if !planned.lights().is_empty() {
                if let Some(residual) = crate::environment::lights::regions(&p.environment, p.light_regions).1 {
                    scene.environment = residual;
                }
            }
            scene.lights = crate::scene::desc::LightsDesc::Off;
        }
        _ => {}
    }
    scene
}

/// The average of two frames of one size.
fn average(a: &Frame, b: &Frame) -> Frame {
    let pixels = a.pixels.iter().zip(&b.pixels).map(|(p, q)| std::array::from_fn(|c| 0.5 * (p[c] + q[c]))).collect();
    Frame { width: a.width, height: a.height, pixels }
}

/// Runs the split (see the module doc). `base` and `name` locate the scene's files and name it
/// in errors; `log` receives a line per step. Every variant is built (and every probe checked)
/// before any work.
pub fn split(desc: &SceneDesc, base: &Path, name: &str, config: &Config, log: &dyn Fn(&str)) -> Result<Vec<Case>, SplitError> {
    let grooms: Vec<Option<u32>> = if config.strands.is_empty() { vec![None] } else { config.strands.iter().map(|&n| Some(n)).collect() };
    let mut scenes: Vec<Vec<Scene>> = Vec::new();
    for &strands in &grooms {
        let mut row = Vec::new();
        for lighting in &config.lightings {
            let d = variant(desc, strands, lighting)?;
            let scene = scene::build(&d, base, name)?;
            row.push(lit(scene, lighting));
        }
        let s = &row[0];
        if hair_pixels(&coverage(s)).iter().all(|&m| !m) {
            return Err(SplitError::NoHairPixels { width: s.view.width, height: s.view.height, strands });
        }
        scenes.push(row);
    }
    let never = AtomicBool::new(false);
    let quiet = |_: crate::render::Stage, _: u64, _: u64| {};
    let mut cases = Vec::new();
    for (g, &strands) in grooms.iter().enumerate() {
        let label = strands.map_or_else(|| "the scene's hair".to_string(), |n| format!("{n} strands"));
        // The bakes, once per groom: the planned source calibrated and not, the calibrated
        // ray-traced bake. (The plan's occlusion half does not depend on the lighting.)
        let first = &scenes[g][0];
        let bake = |request: crate::plan::Request, source: Source| -> (Bake, f64) {
            let t = Instant::now();
            let session = Session::new(first.clone(), &Planning::Plan(request));
            let options = BakeOptions { source, rays: config.rays, ..Default::default() };
            let (bake, _) = session.bake(&options, None, &|_, _| {}, &never).expect("not cancelled");
            (bake, t.elapsed().as_secs_f64())
        };
        let uncalibrated = crate::plan::Request { calibrate: false, ..Default::default() };
        log(&format!("{label}: the bakes"));
        let default = bake(Default::default(), Source::Auto);
        // (bake, plan request, lights forced off): the last is the default path with the
        // environment's lights left to the virtual sphere, the seed's method alone.
        let bakes = [
            (default.clone(), Default::default(), false),
            (bake(uncalibrated, Source::Auto), uncalibrated, false),
            (bake(Default::default(), Source::Raytrace), Default::default(), false),
            (default, Default::default(), true),
        ];
        for (l, scene) in scenes[g].iter().enumerate() {
            let lighting = config.lightings[l].name();
            log(&format!("{label}, {lighting}: reference, 2 x {} samples", config.samples));
            let t = Instant::now();
            let written = Session::new(scene.clone(), &Planning::AsWritten);
            let truth_at = |seed| written.reference(None, &scene.view, &Options { samples: config.samples, seed, visibility: Visibility::Traced }, &quiet).0;
            let (a, b) = (truth_at(1), truth_at(2));
            let reference_seconds = t.elapsed().as_secs_f64();
            let truth = average(&a, &b);
            let cover = coverage(scene);
            let (hair, skin) = (hair_pixels(&cover), skin_pixels(&cover));
            let covered: Vec<bool> = cover.pixels.iter().map(|p| p[3] >= 0.75).collect();
            // Each half's error against the other is twice the average's noise (per pixel,
            // independent seeds): half the difference is the truth's own noise.
            let halves = compare(&a, &b, &hair);
            let skin_halves = compare(&a, &b, &skin);
            let cells: Vec<Cell> = bakes
                .iter()
                .map(|((bake, bake_seconds), request, lights_off)| {
                    let mut scene = scene.clone();
                    if *lights_off {
                        scene.lights = crate::scene::desc::LightsDesc::Off;
                    }
                    let mut session = Session::new(scene.clone(), &Planning::Plan(*request));
                    session.adopt(bake.clone(), None);
                    let t = Instant::now();
                    let (image, _) = session.frame(None, &scene.view, &quiet);
                    let frame_seconds = t.elapsed().as_secs_f64();
                    Cell { hair: compare(&image, &truth, &hair), skin: compare(&image, &truth, &skin), frame: compare(&image, &truth, &covered), bake_seconds: *bake_seconds, frame_seconds }
                })
                .collect();
            // Every cell is compared with the same truth (no skin pixels: a mean of 0).
            let Cell { hair: h, skin: k, frame: f, .. } = &cells[0];
            let truth_mean = [h.reference_mean, k.reference_mean, f.reference_mean];
            let (noise_mean, noise_rmse, noise_skin) = (0.5 * halves.mean.abs(), 0.5 * halves.rmse, 0.5 * skin_halves.mean.abs());
            cases.push(Case { strands, lighting, noise_mean, noise_rmse, noise_skin, truth_mean, reference_seconds, cells });
        }
    }
    Ok(cases)
}

fn pct(x: f64) -> String {
    format!("{:+.1} %", 100.0 * x)
}

/// The split as Markdown: one table of relative mean errors (hair / skin / frame) per method,
/// then the hair pixels' relative RMSE and the truth's noise.
/// The whole `docs/accuracy-split.md`: a heading and what the numbers are, then `block` (the
/// table, the details and the command that made them).
pub fn report(block: &str) -> String {
    format!("# Where the error falls\n\nRelative mean error against the reference (negative: too dark) over hair, skin and all covered pixels.\n\n{block}")
}

pub fn table(cases: &[Case]) -> String {
    let mut out = String::from("| groom | lighting |");
    for m in METHODS {
        out += &format!(" {m}: hair / skin / frame |");
    }
    out += " hair RMSE (calibrated / uncalibrated / ray-traced / lights off) | truth's noise (hair mean / hair RMSE / skin mean) |\n|---|---|";
    out += &"---|".repeat(METHODS.len() + 2);
    out += "\n";
    for c in cases {
        let groom = c.strands.map_or_else(|| "scene's".to_string(), |n| n.to_string());
        out += &format!("| {groom} | {} |", c.lighting);
        for cell in &c.cells {
            let skin = if cell.skin.pixels > 0 { pct(cell.skin.mean) } else { "n/a".into() };
            out += &format!(" {} / {} / {} |", pct(cell.hair.mean), skin, pct(cell.frame.mean));
        }
        let rmse: Vec<String> = c.cells.iter().map(|cell| format!("{:.1}", 100.0 * cell.hair.rmse)).collect();
        out += &format!(" {} % | {:.2} / {:.1} / {:.2} % |\n", rmse.join(" / "), 100.0 * c.noise_mean, 100.0 * c.noise_rmse, 100.0 * c.noise_skin);
    }
    out
}

/// The pixel counts and times behind the table, one line per case.
pub fn details(cases: &[Case]) -> String {
    let mut out = String::new();
    for c in cases {
        let cell = &c.cells[0];
        let groom = c.strands.map_or_else(|| "scene's hair".to_string(), |n| format!("{n} strands"));
        let bakes: Vec<String> = c.cells.iter().map(|x| format!("{:.2}", x.bake_seconds)).collect();
        out += &format!(
            "- {groom}, {}: {} hair / {} skin / {} frame pixels; the truth's mean luminance {:.4} / {:.4} / {:.4}; reference {:.1} s; bakes {} s; frames {:.2} s\n",
            c.lighting, cell.hair.pixels, cell.skin.pixels, cell.frame.pixels, c.truth_mean[0], c.truth_mean[1], c.truth_mean[2], c.reference_seconds, bakes.join(" / "), cell.frame_seconds
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variants_apply_strands_and_lighting_and_refuse_what_cannot_apply() {
        let (desc, _) = scene::load(scene::DEFAULT_SCENE).unwrap();
        let v = variant(&desc, Some(1234), &Lighting::NoSun).unwrap();
        assert!(matches!(&v.hair, HairDesc::Groom(g) if g.strands == 1234));
        assert!(matches!(&v.environment, EnvironmentDesc::Sky(s) if s.sun_radius_deg == 0.0));
        let e = variant(&desc, None, &Lighting::Probe("no/such/probe.hdr".into())).unwrap_err();
        assert_eq!(e.to_string(), "probe no/such/probe.hdr: no such file");
        let mut file_lit = desc.clone();
        file_lit.environment = EnvironmentDesc::File(EnvironmentFileDesc { path: "x.hdr".into(), intensity: 1.0, rotation_deg: 0.0, layer: None });
        assert!(variant(&file_lit, None, &Lighting::NoSun).unwrap_err().to_string().contains("reads x.hdr"));
        assert_eq!(Lighting::Probe("a/grace.hdr".into()).name(), "grace");
        assert_eq!(Lighting::Band { low_deg: -10.0, high_deg: 20.0 }.name(), "band -10..20 deg");
    }

    #[test]
    fn a_band_lights_exactly_its_elevations_and_bad_bands_are_refused() {
        let env = band_environment(-10.0, 20.0);
        for y in 0..env.height {
            // Row centres at theta = pi (y + 1/2) / H from the zenith.
            let elevation = 90.0 - 180.0 * (y as f64 + 0.5) / env.height as f64;
            let expect = if (-10.0..20.0).contains(&elevation) { 1.0 } else { 0.0 };
            assert!(env.texels[y * env.width..(y + 1) * env.width].iter().all(|t| *t == glam::Vec3::splat(expect)), "row {y} at {elevation} degrees");
        }
        // The top band reaches the zenith; the whole sky is a constant.
        assert!(band_environment(60.0, 90.0).texels[..512].iter().all(|t| t.x == 1.0));
        assert!(band_environment(-90.0, 90.0).texels.iter().all(|t| t.x == 1.0));
        assert_eq!(parse_band("-10:20"), Ok((-10.0, 20.0)));
        assert_eq!(parse_band(" 60 : 90 "), Ok((60.0, 90.0)));
        for (bad, says) in [("10", "expected LOW:HIGH"), ("a:20", "\"a\" is not a number"), ("20:10", "LOW < HIGH"), ("-95:0", "-90 <="), ("0:nan", "not a number"), ("5:5", "LOW < HIGH")] {
            let e = parse_band(bad).unwrap_err();
            assert!(e.contains(says), "{bad}: {e}");
        }
    }

    #[test]
    fn a_tiny_split_runs_and_tabulates_every_case() {
        let (mut desc, base) = scene::load(scene::DEFAULT_SCENE).unwrap();
        desc.image.width = 64;
        desc.image.height = 48;
        let residual = Lighting::Residual(Box::new(Lighting::Scene));
        let config = Config { strands: vec![3000], lightings: vec![Lighting::Scene, Lighting::NoSun, residual], samples: 2, rays: 8 };
        let cases = split(&desc, &base, "test", &config, &|_| {}).unwrap();
        assert_eq!(cases.len(), 3);
        assert!(cases.iter().all(|c| c.cells.len() == METHODS.len() && c.cells[0].hair.pixels > 0));
        // The uncalibrated default path is the darker one (the calibration's whole point).
        assert!(cases[0].cells[1].hair.mean < cases[0].cells[0].hair.mean, "{:?}", cases[0].cells);
        let t = table(&cases);
        assert_eq!(t.lines().count(), 5, "{t}");
        assert!(t.contains("| 3000 | sky, no sun |") && t.contains("| 3000 | scene's |"), "{t}");
        // The truth's noise over the skin, and its means, are measured and shown.
        for c in &cases {
            assert!(c.noise_skin.is_finite() && c.noise_skin >= 0.0, "{c:?}");
            assert!(c.truth_mean.iter().all(|m| m.is_finite() && *m > 0.0), "{:?}", c.truth_mean);
            assert!(t.contains(&format!("{:.1} / {:.2} % |", 100.0 * c.noise_rmse, 100.0 * c.noise_skin)), "{t}");
        }
        // The sun lights the scene's sky: its hair is brighter than without.
        assert!(cases[0].truth_mean[0] > cases[1].truth_mean[0], "{:?} / {:?}", cases[0].truth_mean, cases[1].truth_mean);
        // The scene's residual is its sky with the sun taken out: darker than the scene's, and
        // lit alone (lights off), so the default path is the same with lights off.
        assert!(t.contains("| 3000 | scene's, residual |"), "{t}");
        assert!(cases[2].truth_mean[0] < 0.9 * cases[0].truth_mean[0], "{:?} / {:?}", cases[2].truth_mean, cases[0].truth_mean);
        assert_eq!(cases[2].cells[0].hair, cases[2].cells[3].hair);
        let d = details(&cases);
        assert!(d.contains(&format!("the truth's mean luminance {:.4} / ", cases[1].truth_mean[0])), "{d}");
    }
}
