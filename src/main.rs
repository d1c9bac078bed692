//! The `hairbake` command line: arguments (`cli`) become library requests, the library does the
//! work (`pipeline::Session` for every frame), and this file prints, draws progress bars and
//! writes the files.

mod cli;

use anyhow::{Context, Result, bail};
use clap::Parser;
use cli::*;
use hairbake::bake::{Source, file as bake_file};
use hairbake::pipeline::{BakeOptions, Planning, Session};
use hairbake::render::{Stage, output};
use hairbake::scene::{self, DEFAULT_SCENE};
use hairbake::service::client;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};

/// The most bytes the binary reads from a bake or plan file (a bake of the largest groom a scene
/// allows is under a gigabyte): a longer or endless file is an error, not an unbounded read.
const MAX_READ_BYTES: u64 = 2 * 1024 * 1024 * 1024;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

/// `println!` that ignores a closed stdout (`hairbake render | head` must not panic).
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write;
        let _ = writeln!(std::io::stdout(), $($arg)*);
    }};
}

fn main() {
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    let log = |line: &str| eprintln!("{line}");
    match cli.command {
        Command::Render(a) => render(a),
        Command::Bake(a) => bake(a),
        Command::Inspect(a) => inspect(a),
        Command::Export(a) => export(a),
        Command::Plan(a) => plan(a),
        Command::Schema => {
            use std::io::Write;
            let _ = std::io::stdout().write_all(scene::schema_json().as_bytes());
            Ok(())
        }
        Command::Serve(a) => serve(a),
        Command::Worker(a) => worker(a),
        Command::Submit(a) => submit(a),
        Command::Status(a) => {
            let authority = client::authority(&a.server.server)?;
            say!("{}", client::request(&authority, "GET", &format!("/v1/bakes/{}", a.id), &[], b"")?.json()?);
            Ok(())
        }
        Command::Fetch(a) => fetch(a),
        Command::Bench(BenchCommand::Bake(a)) => {
            let scene = build(&a.scene, None, None)?;
            say!("{}", hairbake::measure::bake::bake_ladder(&scene, a.sample, a.reference_rays, &log));
            Ok(())
        }
        Command::Bench(BenchCommand::Animation(a)) => {
            let scene = build(&a.scene, Some(a.width), Some(a.height))?;
            let options = BakeOptions { source: a.source, rays: a.rays, ..Default::default() };
            say!("{}", hairbake::measure::animation::animation_ladder(&scene, &options, &log));
            Ok(())
        }
        Command::Bench(BenchCommand::Frame(a)) => {
            let scene = build(&a.scene, a.width, a.height)?;
            say!("{}", hairbake::measure::frame::frame_ladder(&scene, a.runs, &log));
            Ok(())
        }
        Command::Bench(BenchCommand::Service(a)) => {
            say!("{}", hairbake::service::bench::service_ladder(a.strands, &log)?);
            Ok(())
        }
        Command::Bench(BenchCommand::Soak(a)) => {
            say!("{}", hairbake::service::bench::soak(std::time::Duration::from_secs_f64(a.minutes.max(0.0) * 60.0), a.clients.max(1), &log)?);
            Ok(())
        }
        Command::Bench(BenchCommand::Speed(a)) => bench_speed(a),
        Command::Bench(BenchCommand::Farm(a)) => {
            say!("{}", hairbake::service::farm_bench::farm_ladder(a.database.as_deref(), a.s3.as_ref(), a.strands, a.frames, &log)?);
            Ok(())
        }
        Command::Bench(BenchCommand::Accuracy(a)) => bench_accuracy(a),
        Command::Bench(BenchCommand::Split(a)) => bench_split(a),
        Command::Bench(BenchCommand::Docs(a)) => bench_docs(a),
    }
}

/// The scene of the flags, built.
fn build(a: &SceneArgs, width: Option<u32>, height: Option<u32>) -> Result<scene::Scene> {
    let (desc, base) = scene_desc(a, width, height)?;
    Ok(scene::build(&desc, &base, &a.scene)?)
}

fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(ProgressStyle::with_template("{prefix:>8} [{bar:40}] {pos}/{len} {elapsed}").unwrap().progress_chars("=> "));
    pb.set_prefix(what.to_string());
    pb
}

/// Runs `work` with a progress bar of `len` steps fed by its `(done, total)` callback.
fn with_bar<T>(len: u64, label: &str, work: impl FnOnce(&(dyn Fn(u64, u64) + Sync)) -> T) -> T {
    let pb = bar(len, label);
    let out = work(&|d, t| {
        pb.set_length(t);
        pb.set_position(d);
    });
    pb.finish_and_clear();
    out
}

fn ms(d: Duration) -> String {
    format!("{:.1} ms", d.as_secs_f64() * 1e3)
}

/// The plan cache of `render --bake F`: one environment plan in `F.plan`. A file of other
/// inputs is replaced; one that is corrupt or unreadable is said so on stderr and replaced; one
/// that cannot be written is said so, and the render goes on.
struct PlanFile {
    path: PathBuf,
}

impl PlanFile {
    fn beside(bake: &Path) -> Self {
        let mut name = bake.as_os_str().to_owned();
        name.push(".plan");
        PlanFile { path: name.into() }
    }
}

impl hairbake::plan::cache::Cache for PlanFile {
    fn get(&self, key: &hairbake::plan::cache::Key) -> Option<(hairbake::plan::EnvironmentPlan, hairbake::environment::prefilter::Prefiltered)> {
        use hairbake::plan::cache::{DecodeError, decode};
        let bytes = match hairbake::fsutil::read_limited(&self.path, MAX_READ_BYTES) {
            Ok(bytes) => bytes,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return None,
            Err(e) => {
                eprintln!("warning: plan cache {} unreadable ({e}): planning afresh", self.path.display());
                return None;
            }
        };
        match decode(&bytes, key) {
            Ok(found) => Some(found),
            Err(DecodeError::OtherKey) => None,
            Err(e) => {
                eprintln!("warning: plan cache {} ignored ({e}): planning afresh", self.path.display());
                None
            }
        }
    }

    fn put(&self, key: &hairbake::plan::cache::Key, plan: &hairbake::plan::EnvironmentPlan, env: &hairbake::environment::prefilter::Prefiltered) {
        if let Err(e) = hairbake::fsutil::write_atomic(&self.path, &hairbake::plan::cache::encode(key, plan, env)) {
            eprintln!("warning: could not write the plan cache {}: {e}", self.path.display());
        }
    }
}

/// Reads a bake file into the session (checked against its scene); returns its header.
fn load_bake(session: &mut Session, path: &Path) -> Result<bake_file::BakeInfo> {
    let bytes = hairbake::fsutil::read_limited(path, MAX_READ_BYTES).with_context(|| format!("reading bake {}", path.display()))?;
    session.load_bake(&bytes).with_context(|| format!("bake {}", path.display()))
}

/// Refuses an output path that names a directory: `out/` (a frame prefix would make hidden
/// files, `out/.exr`), or for a file written under that very name (`prefix: false`) one that
/// exists as a directory (the write would fail late, in the operating system's words).
fn not_a_directory(flag: &str, path: &Path, example: &str, prefix: bool) -> Result<()> {
    let text = path.to_string_lossy();
    if (!prefix && path.is_dir()) || text.ends_with('/') || text.ends_with(std::path::MAIN_SEPARATOR) || path.file_name().is_none() {
        bail!("{flag} {}: names a directory; give a file name in it, e.g. {}", path.display(), Path::new(text.trim_end_matches('/')).join(example).display());
    }
    Ok(())
}

fn render(a: RenderArgs) -> Result<()> {
    not_a_directory("--out", &a.out, "frame", true)?;
    let total = Instant::now();
    let (mut desc, base) = scene_desc(&a.scene, a.width, a.height)?;
    if let Some(arg) = &a.animation {
        apply_animation(&mut desc, arg)?;
        scene::validate(&desc).map_err(|errors| scene::SceneError { source_name: a.scene.scene.clone(), errors })?;
    }
    let t = Instant::now();
    let mut scene = scene::build(&desc, &base, &a.scene.scene)?;
    let build = t.elapsed();
    let t = Instant::now();
    a.plan.overrides(&mut scene)?;
    // With a bake, the environment half of the plan is kept beside it for the next re-shade (a
    // bake that is not there is said so first, leaving no plan file behind).
    if let Some(bake) = &a.bake {
        std::fs::metadata(bake).with_context(|| format!("reading bake {}", bake.display()))?;
    }
    let mut session = match &a.bake {
        Some(bake) => Session::new_with(scene, &a.plan.planning(a.reference), &PlanFile::beside(bake)),
        None => Session::new(scene, &a.plan.planning(a.reference)),
    };
    session.environment();
    let planning = t.elapsed();
    if a.frames.is_some() || a.bake_frame.is_some() {
        return render_sequence(a, session, total);
    }
    if let Some(plan) = session.plan() {
        let cached = if plan.cached { ", environment half from the plan cache" } else { "" };
        say!("plan ({}{cached}, target {:.1} %): {}", ms(planning), 100.0 * plan.target_error, plan.line());
    }
    let (s, view) = (session.scene(), session.view());
    say!("scene {}: {}", a.scene.scene, s.describe());
    let (exposure, n_points, n_strands) = (s.exposure, s.hair.n_points() as u64, s.hair.n_strands() as u64);
    let (skin_bar, shade_bar, raster_bar) = (bar(0, "skin"), bar(n_strands, "shade"), bar(0, "raster"));
    let progress = |stage: Stage, done: u64, len: u64| {
        let pb = match stage {
            Stage::Skin => &skin_bar,
            Stage::Shade => &shade_bar,
            Stage::Raster => &raster_bar,
        };
        pb.set_length(len);
        pb.set_position(done);
    };
    if a.reference {
        let options = hairbake::shading::reference::Options { samples: a.samples, seed: a.seed, visibility: hairbake::shading::reference::Visibility::Traced };
        let (frame, stats) = session.reference(None, &view, &options, &progress);
        skin_bar.finish_and_clear();
        shade_bar.finish_and_clear();
        raster_bar.finish_and_clear();
        let (exr, png) = output::write_pair(&frame, &a.out, exposure, Some(&session.scene().bake_hash))?;
        say!("wrote {} and {}", exr.display(), png.display());
        say!(
            "  reference: {} samples per point, seed {}, {} vertices, shade {}, rasterise {}, total {}",
            a.samples,
            a.seed,
            stats.hair_vertices,
            ms(stats.shade),
            ms(stats.raster),
            ms(total.elapsed())
        );
        return Ok(());
    }
    let source_line = match &a.bake {
        Some(path) => {
            let info = load_bake(&mut session, path)?;
            format!("  N_O, h_O from bake {} ({:?} source)", path.display(), info.source)
        }
        None => {
            let options = BakeOptions { source: a.source.unwrap_or(Source::Auto), rays: a.rays, ..Default::default() };
            let cancel = AtomicBool::new(false);
            let (bake, report) = with_bar(n_points, "N_O, h_O", |p| session.bake(&options, None, p, &cancel))?;
            let info = bake.info.clone();
            session.adopt(bake, None);
            let (build, trace) = (ms(report.build), ms(report.trace));
            let traced = if report.rays > 0 { "trace" } else { "closest-point queries" };
            let rho = if info.calibration.fitted_density() { format!(", rho {:.3} fitted", info.rho) } else { String::new() };
            let calibrated = info.calibration.skin().map_or(String::new(), |v| format!(", calibrated (skin visibility {v:.3}, slab depth {:.3}{rho})", info.calibration.depth()));
            let of_which = if report.calibration > Duration::ZERO { format!(" (of which calibration {})", ms(report.calibration)) } else { String::new() };
            format!("  N_O, h_O: {:?} source ({}){calibrated}\n    BVH build {build}, {traced} {trace}{of_which}", info.source, report.choice.reason)
        }
    };
    let (frame, timings) = session.frame(None, &view, &progress);
    skin_bar.finish_and_clear();
    shade_bar.finish_and_clear();
    raster_bar.finish_and_clear();
    let t = Instant::now();
    let (exr, png) = output::write_pair(&frame, &a.out, exposure, Some(&session.scene().bake_hash))?;
    let write = t.elapsed();
    say!("wrote {} and {}", exr.display(), png.display());
    say!("  scene build (groom, skin, environment) {}", ms(build));
    say!("{source_line}");
    say!("  plan + environment prefilter           {}", ms(planning));
    say!("{}   total {}", timings.report(write), ms(total.elapsed()));
    Ok(())
}

/// `render --frames A..B`: N_O and h_O once, at the bake frame, then every frame re-posed.
fn render_sequence(a: RenderArgs, mut session: Session, total: Instant) -> Result<()> {
    if let Some(plan) = session.plan() {
        say!("plan (target {:.1} %): {}", 100.0 * plan.target_error, plan.line());
    }
    if session.scene().motion.is_none() {
        bail!("--frames and --bake-frame need an animation: give --animation NAME[:AMPLITUDE] or an \"animation\" in the scene");
    }
    let n = session.n_frames();
    let (first, last) = match &a.frames {
        Some(f) => parse_frames(f)?,
        None => (a.bake_frame.unwrap_or(0), a.bake_frame.unwrap_or(0)),
    };
    for f in [Some(last), a.bake_frame].into_iter().flatten() {
        if f >= n {
            bail!("frame {f} is beyond the animation's {n} frames (0..{})", n - 1);
        }
    }
    let t = Instant::now();
    match &a.bake {
        Some(path) => {
            load_bake(&mut session, path)?;
        }
        None => {
            let options = BakeOptions { source: a.source.unwrap_or(Source::Auto), rays: a.rays, ..Default::default() };
            let (bake, report) = session.bake(&options, a.bake_frame, &|_, _| {}, &AtomicBool::new(false))?;
            let at = a.bake_frame.map_or("the rest pose".to_string(), |f| format!("frame {f}"));
            say!("N_O, h_O at {at}: {:?} source ({})", bake.info.source, report.choice.reason);
            session.adopt(bake, a.bake_frame);
        }
    }
    output::ensure_parent(&a.out)?;
    say!("bake {} ; then per frame: deform, rotate, shade, rasterise, write", ms(t.elapsed()));
    let (view, exposure) = (session.view(), session.scene().exposure);
    let pb = bar(u64::from(last - first + 1), "frames");
    for f in first..=last {
        let (frame, timings) = session.frame(Some(f), &view, &|_, _, _| {});
        let t = Instant::now();
        output::write_pair(&frame, &PathBuf::from(format!("{}.{f:04}", a.out.display())), exposure, Some(&session.scene().bake_hash))?;
        pb.inc(1);
        pb.suspend(|| say!("  frame {f:04}: {}", timings.line(t.elapsed())));
    }
    pb.finish_and_clear();
    say!("wrote {}.{first:04}..{last:04}.exr/png in {}", a.out.display(), ms(total.elapsed()));
    Ok(())
}

fn bake(a: BakeArgs) -> Result<()> {
    not_a_directory("--out", &a.out, "groom.hbake", false)?;
    let total = Instant::now();
    if let Some(r) = a.ao_radius.filter(|r| r.is_nan() || *r <= 0.0) {
        bail!("--ao-radius must be a positive distance, got {r}");
    }
    if let Some(usd) = &a.usd_out {
        not_a_directory("--usd-out", usd, "groom.usda", false)?;
        if usd.extension().and_then(|e| e.to_str()) != Some("usda") {
            bail!("--usd-out {}: writes a .usda text layer; name it F.usda", usd.display());
        }
    }
    // The occlusion half of the plan: the inner sphere, and the source for auto.
    let (desc, base) = scene_desc(&a.scene, None, None)?;
    let session = Session::new(scene::build(&desc, &base, &a.scene.scene)?, &Planning::Occlusion);
    let options = BakeOptions { source: a.source, rays: a.rays, ao_radius: a.ao_radius.unwrap_or(f32::INFINITY), stride: a.stride, ..Default::default() };
    let cancel = AtomicBool::new(false);
    let (bake, report) = with_bar(session.scene().hair.n_points() as u64, "bake", |p| session.bake(&options, None, p, &cancel))?;
    let bytes = bake_file::encode(&bake);
    output::ensure_parent(&a.out)?;
    hairbake::fsutil::write_atomic(&a.out, &bytes).with_context(|| format!("writing {}", a.out.display()))?;
    say!("wrote {} ({} bytes)", a.out.display(), bytes.len());
    if let Some(usd) = &a.usd_out {
        use hairbake::usd::layer::{Target, bake_layer};
        let map;
        let target = match &desc.hair {
            hairbake::scene::desc::HairDesc::Usd(u) => {
                let path = if Path::new(&u.path).is_absolute() { PathBuf::from(&u.path) } else { base.join(&u.path) };
                map = hairbake::usd::vertex_map(&path, &u.path, &u.prim)?;
                Target::Override { prim: &u.prim, vertex_map: &map }
            }
            _ => Target::Define { hair: &session.scene().hair },
        };
        let text = bake_layer(&bake, &target, &a.scene.scene);
        output::ensure_parent(usd)?;
        hairbake::fsutil::write_atomic(usd, text.as_bytes()).with_context(|| format!("writing {}", usd.display()))?;
        say!("wrote {} ({} bytes): N_O and h_O as primvars of {}", usd.display(), text.len(), match &target {
            Target::Override { prim, .. } => prim.to_string(),
            Target::Define { .. } => "/Hair".into(),
        });
    }
    say!("{}, total {}", report.summary(&bake), ms(total.elapsed()));
    Ok(())
}

fn inspect(a: InspectArgs) -> Result<()> {
    let bytes = hairbake::fsutil::read_limited(&a.file, MAX_READ_BYTES).with_context(|| format!("reading {}", a.file.display()))?;
    let bake = bake_file::decode(&bytes, None).with_context(|| format!("bake {}", a.file.display()))?;
    if a.json {
        use std::io::Write;
        let mut out = std::io::BufWriter::new(std::io::stdout().lock());
        // A closed stdout ends the dump quietly.
        let _ = bake_file::write_json(&bake, &mut out).map(|()| writeln!(out)).map(|_| out.flush());
        return Ok(());
    }
    // Decoded, so at least a header long.
    let version = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
    say!("{}: hairbake bake, format version {version}", a.file.display());
    say!("{}", bake.summary());
    Ok(())
}

fn export(a: ExportArgs) -> Result<()> {
    not_a_directory("--hair", &a.hair, "groom.hair", false)?;
    if let Some(skin) = &a.skin {
        not_a_directory("--skin", skin, "skin.obj", false)?;
        if skin == &a.hair {
            bail!("--hair and --skin are both {}: the skin would overwrite the groom", skin.display());
        }
    }
    let scene = build(&a.scene, None, None)?;
    let file = hairbake::strands::cyhair::HairFile { hair: scene.hair.clone(), transparency: None, colors: None, info: format!("hairbake export of {}", a.scene.scene) };
    let bytes = hairbake::strands::cyhair::encode(&file)?;
    hairbake::fsutil::write_atomic(&a.hair, &bytes).with_context(|| format!("writing {}", a.hair.display()))?;
    say!("wrote {}: {} strands, {} points", a.hair.display(), scene.hair.n_strands(), scene.hair.n_points());
    if let Some(path) = &a.skin {
        let mut text = Vec::new();
        hairbake::skin::obj::write(&scene.skin, &mut text).with_context(|| format!("writing {}", path.display()))?;
        hairbake::fsutil::write_atomic(path, &text).with_context(|| format!("writing {}", path.display()))?;
        say!("wrote {}: {} triangles", path.display(), scene.skin.triangles.len());
    }
    Ok(())
}

fn plan(a: PlanCmdArgs) -> Result<()> {
    let mut scene = build(&a.scene, None, None)?;
    a.plan.overrides(&mut scene)?;
    let session = Session::new(scene, &a.plan.planning(a.reference));
    let Some(plan) = session.plan() else { bail!("--no-plan: nothing to show") };
    if a.json {
        say!("{}", serde_json::to_string_pretty(plan)?);
    } else {
        say!("Plan for {} (target error {:.1} %):\n\n{}", a.scene.scene, 100.0 * plan.target_error, plan.table());
    }
    Ok(())
}

/// `bench accuracy`: runs the ladder, prints the table, writes plots, images and heat maps.
fn bench_accuracy(a: BenchAccuracyArgs) -> Result<()> {
    let out = a.out.clone();
    let (_, report) = accuracy_ladder(a)?;
    say!("{report}");
    say!("wrote {}/accuracy.md, accuracy-*.png|svg, the rung images and heat/*.png", out.display());
    Ok(())
}

/// Runs the ladder `a` asks for and writes its report into `a.out`; returns the ladder and the
/// report's Markdown.
fn accuracy_ladder(mut a: BenchAccuracyArgs) -> Result<(hairbake::measure::accuracy::Ladder, String)> {
    use hairbake::measure::accuracy;
    if a.scene.strands.is_none() && a.scene.scene == DEFAULT_SCENE {
        a.scene.strands = Some(20_000);
    }
    let (mut desc, base) = scene_desc(&a.scene, Some(a.width), Some(a.height))?;
    desc.image.tessellation = a.tessellation;
    let scene = scene::build(&desc, &base, &a.scene.scene)?;
    let config = accuracy::Config {
        truth_samples: a.truth_samples,
        reference_samples: [4, 16, 32].into_iter().filter(|&n| n < a.truth_samples).collect(),
        twist: if a.no_animation { None } else { Some(1.0) },
        ..Default::default()
    };
    let config = if a.quick { config.quick() } else { config };
    let started = Instant::now();
    let ladder = accuracy::ladder(&scene, &config, &|line| eprintln!("[{:>6.1} s] {line}", started.elapsed().as_secs_f64()))?;
    let report = accuracy::write_report(&ladder, &scene, &a.scene.scene, a.truth_samples, &a.out)?;
    Ok((ladder, report))
}

fn bench_speed(a: BenchSpeedArgs) -> Result<()> {
    use hairbake::measure::{docs, speed};
    if let Some(p) = &a.readme {
        let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        docs::splice(&text, "speed", "").with_context(|| format!("--readme {}", p.display()))?;
    }
    let settings = speed::Settings {
        exe: std::env::current_exe().context("finding this binary")?,
        runs: a.runs,
        strands: a.strands,
        size: a.width.zip(a.height),
        probe: a.probe,
        blender: (!a.no_cycles).then_some(a.blender),
        cycles_samples: a.cycles_samples,
        work: a.work,
    };
    let report = speed::measure(&settings, &|what| eprintln!("[bench speed] {what}"))?;
    say!("{report}");
    if let Some(p) = &a.readme {
        splice_file(p, &[("speed".into(), report)])?;
        say!("updated {}", p.display());
    }
    Ok(())
}

fn bench_split(a: BenchSplitArgs) -> Result<()> {
    use hairbake::measure::docs;
    // The README's block is checked before the hours of work, not after.
    if let Some(p) = &a.readme {
        let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        docs::splice(&text, "split", "").with_context(|| format!("--readme {}", p.display()))?;
    }
    let block = split_report(&a)?;
    say!("{block}");
    say!("wrote {}", a.out.join("accuracy-split.md").display());
    if let Some(p) = &a.readme {
        splice_file(p, &[("split".into(), block)])?;
        say!("updated {}", p.display());
    }
    Ok(())
}

/// Runs the split `a` asks for and writes `a.out/accuracy-split.md`; returns the README's block.
fn split_report(a: &BenchSplitArgs) -> Result<String> {
    use hairbake::measure::split::{self, Lighting};
    let args = SceneArgs { scene: a.scene.clone(), strands: None, environment: None, layer: None };
    let (mut desc, base) = scene_desc(&args, Some(a.width), Some(a.height))?;
    desc.image.tessellation = 1;
    let mut lightings = vec![Lighting::Scene];
    if !a.no_sunless {
        lightings.push(Lighting::NoSun);
    }
    lightings.extend(a.probe.iter().cloned().map(Lighting::Probe));
    lightings.extend(a.band.iter().map(|&(low_deg, high_deg)| Lighting::Band { low_deg, high_deg }));
    if a.residuals {
        let residuals: Vec<Lighting> = lightings.iter().filter(|l| !matches!(l, Lighting::Band { .. })).map(|l| Lighting::Residual(Box::new(l.clone()))).collect();
        lightings.extend(residuals);
    }
    let config = split::Config { strands: a.strands.clone(), lightings, samples: a.samples, rays: a.rays };
    let started = Instant::now();
    let cases = split::split(&desc, &base, &a.scene, &config, &|line| eprintln!("[{:>6.1} s] {line}", started.elapsed().as_secs_f64()))?;
    let command = format!("hairbake bench split --strands {} --samples {} --rays {} --width {} --height {}{}", a.strands.iter().map(u32::to_string).collect::<Vec<_>>().join(","), a.samples, a.rays, a.width, a.height, a.probe.iter().map(|p| format!(" --probe {}", p.display())).collect::<String>() + &a.band.iter().map(|(l, h)| format!(" --band {l}:{h}")).collect::<String>() + if a.no_sunless { " --no-sunless" } else { "" } + if a.residuals { " --residuals" } else { "" } + &if a.scene != hairbake::scene::DEFAULT_SCENE { format!(" --scene {}", a.scene) } else { String::new() });
    let block = format!("{}\n{}\nMade by `{command}` ({:.0} s).\n", split::table(&cases), split::details(&cases), started.elapsed().as_secs_f64());
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let path = a.out.join("accuracy-split.md");
    hairbake::fsutil::write_atomic(&path, split::report(&block).as_bytes()).with_context(|| format!("writing {}", path.display()))?;
    Ok(block)
}

/// Replaces the blocks `(name, text)` of the Markdown file at `path` as it is now (read again:
/// it may have been edited during the minutes of measuring), all or none.
fn splice_file(path: &Path, blocks: &[(String, String)]) -> Result<()> {
    let mut text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    for (name, block) in blocks {
        text = hairbake::measure::docs::splice(&text, name, block).with_context(|| format!("{}", path.display()))?;
    }
    hairbake::fsutil::write_atomic(path, text.as_bytes()).with_context(|| format!("writing {}", path.display()))
}

/// `bench docs`: both ladders and the split, their reports into `docs/`, their tables into the
/// README's blocks. Every input and block is checked before the minutes of work; the README is
/// read again and written once, at the end.
fn bench_docs(a: BenchDocsArgs) -> Result<()> {
    use hairbake::measure::docs;
    let started = Instant::now();
    let readme = std::fs::read_to_string(&a.readme).with_context(|| format!("reading {}", a.readme.display()))?;
    for block in ["accuracy-default", "accuracy-grace", "split"] {
        docs::splice(&readme, block, "").with_context(|| format!("--readme {}", a.readme.display()))?;
    }
    let probe = |name: &str| -> Result<PathBuf> {
        let p = a.probes.join(name);
        anyhow::ensure!(p.is_file(), "--probes {}: no {name} there (bench docs lights with grace.hdr and pisa.hdr)", a.probes.display());
        Ok(p)
    };
    let (grace, pisa) = (probe("grace.hdr")?, probe("pisa.hdr")?);
    std::fs::create_dir_all(&a.docs).with_context(|| format!("creating {}", a.docs.display()))?;
    let copy = |from: PathBuf, to: &str| -> Result<()> {
        let bytes = std::fs::read(&from).with_context(|| format!("reading {}", from.display()))?;
        let to = a.docs.join(to);
        hairbake::fsutil::write_atomic(&to, &bytes).with_context(|| format!("writing {}", to.display()))
    };
    let (strands, size, truth) = if a.quick { (Some(3000), (64, 48), 16) } else { (None, (320, 240), 128) };
    let ladder_args = |environment: Option<PathBuf>, dir: &str, no_animation: bool| BenchAccuracyArgs {
        scene: SceneArgs { scene: DEFAULT_SCENE.into(), strands, environment, layer: None },
        width: size.0,
        height: size.1,
        tessellation: 1,
        truth_samples: truth,
        no_animation,
        quick: a.quick,
        out: a.work.join(dir),
    };
    // Per ladder: its name, its probe, whether it has the animated frame, the rungs whose images
    // and whose heat maps go into the docs.
    let ladders = [
        ("default", None, false, &["reference", "seed-planned", "default-path"][..], &["seed-planned", "default-path", "seed-skin-source"][..]),
        ("grace", Some(grace.clone()), true, &[][..], &[][..]),
    ];
    let command = format!("hairbake bench docs{}", if a.quick { " --quick" } else { "" });
    let mut blocks = Vec::new();
    for (name, environment, no_animation, images, heat_maps) in ladders {
        let made = Instant::now();
        let args = ladder_args(environment, name, no_animation);
        let work = args.out.clone();
        let (ladder, _) = accuracy_ladder(args)?;
        copy(work.join("accuracy.md"), &format!("accuracy-{name}.md"))?;
        for plot in ["still", "animated"].iter().take(ladder.references.len()) {
            for ext in ["png", "svg"] {
                copy(work.join(format!("accuracy-{plot}.{ext}")), &format!("accuracy-{name}-{plot}.{ext}"))?;
            }
        }
        for rung in images {
            copy(work.join(format!("{rung}.png")), &format!("accuracy-{name}-{rung}.png"))?;
        }
        for rung in heat_maps {
            copy(work.join("heat").join(format!("{rung}.png")), &format!("accuracy-{name}-heat-{rung}.png"))?;
        }
        let block = format!("{}Made by `{command}` ({:.0} s for this ladder); the full tables: docs/accuracy-{name}.md.\n", docs::ladder_tables(&ladder), made.elapsed().as_secs_f64());
        blocks.push((format!("accuracy-{name}"), block));
    }
    let split = BenchSplitArgs {
        scene: DEFAULT_SCENE.into(),
        strands: if a.quick { vec![3000] } else { vec![20_000, 60_000] },
        probe: vec![grace, pisa],
        band: Vec::new(),
        no_sunless: false,
        residuals: false,
        width: if a.quick { 64 } else { 200 },
        height: if a.quick { 48 } else { 150 },
        samples: if a.quick { 2 } else { 16 },
        rays: if a.quick { 8 } else { 64 },
        out: a.docs.clone(),
        readme: None,
    };
    blocks.push(("split".into(), split_report(&split)?));
    splice_file(&a.readme, &blocks)?;
    say!("updated {} and {} in {:.0} s", a.readme.display(), a.docs.display(), started.elapsed().as_secs_f64());
    Ok(())
}

fn serve(a: ServeArgs) -> Result<()> {
    let token = read_token(a.token_file.as_deref())?;
    let limits = hairbake::service::listen::Limits {
        header_timeout: std::time::Duration::from_secs_f64(a.header_timeout),
        body_timeout: std::time::Duration::from_secs_f64(a.body_timeout),
        max_connections: a.max_connections as usize,
        shutdown_deadline: std::time::Duration::from_secs_f64(a.shutdown_deadline),
    };
    let retain = std::time::Duration::from_secs_f64(a.retain_days * 86_400.0);
    let config = hairbake::service::Config {
        token,
        files: a.files.clone(),
        limits,
        retain,
        workers: a.workers > 0,
        ..farm_config(a.data.clone(), &a.farm)?
    };
    config.check(a.addr)?;
    let open = if config.token.is_some() { "need the bearer token" } else { "are open (loopback only)" };
    Ok(hairbake::service::serve(a.addr, config, |addr| {
        say!("hairbake serving on http://{addr} (data in {})", a.data.display());
        say!("mutating requests {open}");
    })?)
}

/// The service configuration of `data` and the farm flags. (The database is parsed here, not by
/// clap, whose message would repeat the value, password and all.)
fn farm_config(data: PathBuf, a: &FarmArgs) -> Result<hairbake::service::Config> {
    let database = a.database.parse().map_err(|e: String| anyhow::anyhow!("--database {e}"))?;
    Ok(hairbake::service::Config {
        database,
        store: a.store.clone(),
        frame_cache_bytes: a.cache_mib << 20,
        lease: std::time::Duration::from_secs_f64(a.lease),
        ..hairbake::service::Config::new(data)
    })
}

fn worker(a: WorkerArgs) -> Result<()> {
    let config = hairbake::service::Config { concurrency: a.concurrency as usize, ..farm_config(a.data.clone(), &a.farm)? };
    Ok(hairbake::service::work(config, a.metrics_addr, |owner, metrics| match metrics {
        Some(addr) => say!("hairbake worker {owner} running (data in {}; metrics on http://{addr}/metrics)", a.data.display()),
        None => say!("hairbake worker {owner} running (data in {})", a.data.display()),
    })?)
}

fn submit(a: SubmitArgs) -> Result<()> {
    let authority = client::authority(&a.server.server)?;
    let scene: serde_json::Value = if a.scene == DEFAULT_SCENE {
        serde_json::Value::String(a.scene.clone())
    } else {
        let bytes = hairbake::fsutil::read_limited(Path::new(&a.scene), MAX_READ_BYTES).with_context(|| format!("reading {}", a.scene))?;
        let text = String::from_utf8(bytes).with_context(|| format!("reading {}: not UTF-8", a.scene))?;
        serde_json::from_str(&text).with_context(|| format!("{} is not JSON", a.scene))?
    };
    let request = client::BakeRequest { scene, strands: a.strands, rays: a.rays, source: a.source };
    let v = client::submit(&authority, &request, a.server.bearer()?.as_deref(), a.wait)?;
    say!("{v}");
    if a.wait && v["state"] != "succeeded" {
        bail!("bake {} ended {}", v["id"].as_str().unwrap_or_default(), v["state"]);
    }
    Ok(())
}

fn fetch(a: FetchArgs) -> Result<()> {
    let authority = client::authority(&a.server.server)?;
    let bytes = client::frame(&authority, &a.id, a.frame, &a.format, a.width, a.height)?;
    hairbake::fsutil::write_atomic(&a.out, &bytes).with_context(|| format!("writing {}", a.out.display()))?;
    say!("wrote {} ({} bytes)", a.out.display(), bytes.len());
    Ok(())
}
