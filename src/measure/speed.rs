//! `hairbake bench speed`: the whole commands a user times, run as child processes of this
//! binary and alternated round by round, so that every ratio comes from one run on one machine:
//!
//! - the warm re-shade, `render --bake F` (the bake and its plan cache made beforehand);
//! - the first frame, `render` (the default path: skin source, calibration, plan, frame);
//! - the ray-traced bake, `bake --source raytrace --rays 64`, at a sixth of the strands and at all;
//! - with a probe, the frame lit by it, `render --environment P`, and with Blender, the same
//!   strands, skin, probe, camera and image rendered by Cycles (`benches/cycles/render.py`, run
//!   as `blender -b --factory-startup -P`): the peer the README compares against.
//!
//! A step that cannot run here (no probe file, no Blender) is left out with the reason in the
//! report; a command that fails stops the benchmark with its error.

use crate::fsutil;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

/// The Blender script, embedded so that the benchmark runs from any directory.
pub const CYCLES_SCRIPT: &str = include_str!("../../benches/cycles/render.py");

pub struct Settings {
    /// This binary (the commands are run as its children).
    pub exe: PathBuf,
    pub runs: u32,
    /// Strands of the built-in groom (the smaller bake has a sixth of them).
    pub strands: u32,
    /// Image size; `None`: the scene's (1024 x 768).
    pub size: Option<(u32, u32)>,
    /// The probe of the lit frame and of Cycles' render (skipped when the file is missing).
    pub probe: PathBuf,
    /// Blender's executable, or `None` to leave Cycles out.
    pub blender: Option<PathBuf>,
    pub cycles_samples: u32,
    /// Scratch directory for bakes, frames and the exported groom.
    pub work: PathBuf,
}

#[derive(Debug, thiserror::Error)]
pub enum SpeedError {
    #[error("{what}: could not start {program}: {source}")]
    Start { what: String, program: String, source: std::io::Error },
    #[error("{what} failed ({status}): {stderr}")]
    Failed { what: String, status: std::process::ExitStatus, stderr: String },
    #[error("{what} ended without writing {path}")]
    NoImage { what: String, path: PathBuf },
    #[error("writing {path}: {source}")]
    Write { path: PathBuf, source: fsutil::WriteError },
}

/// One timed command.
struct Step {
    name: String,
    program: PathBuf,
    args: Vec<String>,
    seconds: Vec<f64>,
}

impl Step {
    fn new(name: String, program: &Path, args: Vec<String>) -> Step {
        Step { name, program: program.to_path_buf(), args, seconds: Vec::new() }
    }
}

fn run(what: &str, program: &Path, args: &[String]) -> Result<f64, SpeedError> {
    let t = Instant::now();
    let out = Command::new(program)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .map_err(|source| SpeedError::Start { what: what.into(), program: program.display().to_string(), source })?;
    let seconds = t.elapsed().as_secs_f64();
    if !out.status.success() {
        let text = String::from_utf8_lossy(&out.stderr);
        let tail: Vec<&str> = text.lines().rev().take(5).collect();
        let stderr = tail.into_iter().rev().collect::<Vec<_>>().join(" / ");
        return Err(SpeedError::Failed { what: what.into(), status: out.status, stderr });
    }
    Ok(seconds)
}

fn path(p: &Path) -> String {
    p.display().to_string()
}

/// Blender's version line (`Blender 3.4.1`), or `None` if it does not start.
pub fn blender_version(blender: &Path) -> Option<String> {
    let out = Command::new(blender).arg("--version").stdin(Stdio::null()).stderr(Stdio::null()).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).lines().next().unwrap_or("").trim().to_string())
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n == 0 { f64::NAN } else if n % 2 == 1 { s[n / 2] } else { 0.5 * (s[n / 2 - 1] + s[n / 2]) }
}

/// Runs the benchmark; `progress` hears each command before it starts. Returns the Markdown
/// report.
pub fn measure(s: &Settings, progress: &dyn Fn(&str)) -> Result<String, SpeedError> {
    std::fs::create_dir_all(&s.work).map_err(|e| SpeedError::Write { path: s.work.clone(), source: fsutil::WriteError::io(e) })?;
    // Absolute paths: Blender reads relative ones against its own idea of the current file.
    let work = std::fs::canonicalize(&s.work).unwrap_or_else(|_| s.work.clone());
    let probe = std::fs::canonicalize(&s.probe).unwrap_or_else(|_| s.probe.clone());
    let w = |name: &str| path(&work.join(name));
    let mut scene = vec!["--strands".to_string(), s.strands.to_string()];
    if let Some((width, height)) = s.size {
        scene.extend(["--width".into(), width.to_string(), "--height".into(), height.to_string()]);
    }
    let with = |head: &[&str], tail: &[String]| -> Vec<String> { head.iter().map(|a| a.to_string()).chain(tail.iter().cloned()).collect() };
    let sizeless: Vec<String> = scene[..2].to_vec();
    let mut notes = Vec::new();

    // Set-up, untimed: the bake a re-shade reads, and one re-shade to fill its plan cache.
    progress("set-up: the default bake and its plan cache");
    run("hairbake bake", &s.exe, &with(&["bake", "--out", &w("default.hbake")], &sizeless))?;
    let reshade = with(&["render", "--bake", &w("default.hbake"), "--out", &w("reshade")], &scene);
    run("hairbake render --bake", &s.exe, &reshade)?;

    let small = (s.strands / 6).max(1);
    let mut steps = vec![
        Step::new("re-shade: `render --bake F` (plan cached)".into(), &s.exe, reshade),
        Step::new("first frame: `render` (default path, calibrated)".into(), &s.exe, with(&["render", "--out", &w("first")], &scene)),
        Step::new(format!("`bake --source raytrace --rays 64`, {small} strands"), &s.exe, with(&["bake", "--source", "raytrace", "--rays", "64", "--strands", &small.to_string(), "--out", &w("small.hbake")], &[])),
        Step::new(format!("`bake --source raytrace --rays 64`, {} strands", s.strands), &s.exe, with(&["bake", "--source", "raytrace", "--rays", "64", "--out", &w("full.hbake")], &sizeless)),
    ];
    let probe_name = s.probe.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    let mut lit = None;
    let mut cycles = None;
    let mut blender_line = None;
    if s.probe.is_file() {
        lit = Some(steps.len());
        steps.push(Step::new(format!("lit by {probe_name}: `render --environment` (first frame)"), &s.exe, with(&["render", "--environment", &path(&probe), "--out", &w("probe")], &scene)));
        match s.blender.as_deref().map(|b| (b, blender_version(b))) {
            Some((blender, Some(version))) => {
                progress("set-up: the groom and skin for Cycles");
                run("hairbake export", &s.exe, &with(&["export", "--hair", &w("groom.hair"), "--skin", &w("skin.obj")], &sizeless))?;
                let script = work.join("cycles.py");
                fsutil::write_atomic(&script, CYCLES_SCRIPT.as_bytes()).map_err(|source| SpeedError::Write { path: script.clone(), source })?;
                // The built-in scene's camera and image, from the scene description's defaults.
                let image = crate::scene::desc::ImageDesc::default();
                let (width, height) = s.size.unwrap_or((image.width, image.height));
                let camera = crate::scene::desc::CameraDesc::default();
                let triple = |v: [f32; 3]| format!("{},{},{}", v[0], v[1], v[2]);
                cycles = Some(steps.len());
                // `--python-exit-code 1`: a script that raises fails the command (Blender exits 0
                // after a Python error otherwise, and its time would count).
                let args = with(&["-b", "--factory-startup", "--python-exit-code", "1", "-P", &path(&script), "--"], &[])
                    .into_iter()
                    .chain(with(&["--hair", &w("groom.hair"), "--skin", &w("skin.obj"), "--probe", &path(&probe), "--out", &w("cycles")], &[]))
                    .chain(with(&["--samples", &s.cycles_samples.to_string(), "--width", &width.to_string(), "--height", &height.to_string()], &[]))
                    .chain(with(&["--eye", &triple(camera.eye), "--target", &triple(camera.target), "--fov", &camera.fov_deg.to_string()], &[]))
                    .collect();
                steps.push(Step::new(format!("{version} Cycles (CPU), {} samples, the same strands, skin, probe and camera", s.cycles_samples), blender, args));
                blender_line = Some(version);
            }
            Some((blender, None)) => notes.push(format!("Cycles left out: `{}` does not run here (install Blender, or pass --blender)", blender.display())),
            None => notes.push("Cycles left out (--no-cycles)".to_string()),
        }
    } else {
        notes.push(format!("the lit frame and Cycles left out: no probe at {}", s.probe.display()));
    }

    let image = work.join("cycles.png");
    for round in 0..s.runs.max(1) {
        for (k, step) in steps.iter_mut().enumerate() {
            progress(&format!("run {} of {}: {}", round + 1, s.runs.max(1), step.name));
            if Some(k) == cycles {
                let _ = std::fs::remove_file(&image);
            }
            let seconds = run(&step.name, &step.program, &step.args)?;
            if Some(k) == cycles && !image.is_file() {
                return Err(SpeedError::NoImage { what: step.name.clone(), path: image.clone() });
            }
            step.seconds.push(seconds);
        }
    }

    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let mut out = String::new();
    out += &format!("| command (whole process) | runs | min | median | max |\n|---|---|---|---|---|\n");
    for step in &steps {
        let (lo, hi) = step.seconds.iter().fold((f64::INFINITY, 0.0f64), |(a, b), &t| (a.min(t), b.max(t)));
        out += &format!("| {} | {} | {lo:.2} s | {:.2} s | {hi:.2} s |\n", step.name, step.seconds.len(), median(&step.seconds));
    }
    out += "\n";
    if let (Some(l), Some(c)) = (lit, cycles) {
        let ratio = median(&steps[c].seconds) / median(&steps[l].seconds);
        out += &format!("- **Cycles / hairbake, the frame lit by {probe_name}: {ratio:.1}x** (the ratio of the medians).\n");
    }
    out += &format!(
        "- hairbake {} on {cores} cores{}; {} alternating rounds, each command a fresh process (start-up, scene build and file writes included).\n",
        env!("CARGO_PKG_VERSION"),
        blender_line.map(|b| format!(", {b}")).unwrap_or_default(),
        s.runs.max(1)
    );
    for n in notes {
        out += &format!("- {n}.\n");
    }
    Ok(out)
}
