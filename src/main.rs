//! The `hairbake` command line: arguments are parsed into the scene description and options,
//! then the library does the work; this file only prints, draws progress bars and writes files.

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use hairbake::render::{Stage, output};
use hairbake::scene::{self, DEFAULT_SCENE, desc::*};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// `println!` that ignores a closed stdout (`hairbake render | head` must not panic).
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write;
        let _ = writeln!(std::io::stdout(), $($arg)*);
    }};
}

#[derive(Parser)]
#[command(name = "hairbake", version, about = "Quick image-based lighting of hair: occlusion bake, Kajiya-Kay shading, frames")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Render a frame to PREFIX.exr (linear RGBA) and PREFIX.png (sRGB preview).
    Render(RenderArgs),
    /// Compute N_O and h_O for every control point and write them as a bake file.
    Bake(BakeArgs),
    /// Summarise a bake file (or dump it as JSON).
    Inspect(InspectArgs),
    /// Write the scene's groom as a Cem Yuksel .hair file (and its skin as OBJ).
    Export(ExportArgs),
    /// Print the JSON Schema of scene files (the content of proto/scene.schema.json).
    Schema,
    /// Decide which effects the scene calls for and which it can skip, with reasons, estimated
    /// costs and claimed errors (what `render` and `bake` then do).
    Plan(PlanCmdArgs),
    /// Serve the bake API over HTTP (queues bakes, serves shaded frames).
    Serve(ServeArgs),
    /// Submit a bake to a server and print its id (for render-farm scripts).
    Submit(SubmitArgs),
    /// Print a bake's state on a server as JSON.
    Status(StatusArgs),
    /// Fetch a shaded frame of a finished bake from a server.
    Fetch(FetchArgs),
    /// Measure what accuracy costs in time (prints Markdown tables).
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Args)]
struct ServeArgs {
    /// Address to listen on. Beyond loopback a token is required.
    #[arg(long, default_value = "127.0.0.1:8080")]
    addr: std::net::SocketAddr,
    /// File whose first line is the bearer token that POST and DELETE requests must carry
    /// (also read from $HAIRBAKE_TOKEN). Required to listen beyond loopback.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Directory of the database, bakes and cached frames (created if needed).
    #[arg(long, default_value = "hairbake-data")]
    data: PathBuf,
    /// Directory whose files requested scenes may reference (skin OBJ, cyHair, environment
    /// maps, OBJ sequences); nothing outside it is read. Without it, file references are refused.
    #[arg(long)]
    files: Option<PathBuf>,
}

#[derive(Args)]
struct ServerArg {
    /// The server, as http://host:port.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    server: String,
    /// File whose first line is the server's bearer token (also read from $HAIRBAKE_TOKEN).
    #[arg(long)]
    token_file: Option<PathBuf>,
}

impl ServerArg {
    /// The Authorization header value, if a token is configured.
    fn bearer(&self) -> Result<Option<String>> {
        let token = match &self.token_file {
            Some(p) => Some(std::fs::read_to_string(p).with_context(|| format!("reading --token-file {}", p.display()))?.lines().next().unwrap_or("").trim().to_string()),
            None => std::env::var("HAIRBAKE_TOKEN").ok().map(|t| t.trim().to_string()),
        };
        Ok(token.map(|t| format!("Bearer {t}")))
    }
}

#[derive(Args)]
struct SubmitArgs {
    #[command(flatten)]
    server: ServerArg,
    /// A scene JSON file (without file references), or the built-in `furry-torus`.
    #[arg(long, default_value = DEFAULT_SCENE)]
    scene: String,
    #[arg(long)]
    strands: Option<u32>,
    #[arg(long)]
    rays: Option<u32>,
    #[arg(long, value_enum)]
    source: Option<SourceArg>,
    /// Wait until the bake has finished (prints its final state).
    #[arg(long)]
    wait: bool,
}

#[derive(Args)]
struct StatusArgs {
    #[command(flatten)]
    server: ServerArg,
    /// The bake's id.
    id: String,
}

#[derive(Args)]
struct FetchArgs {
    #[command(flatten)]
    server: ServerArg,
    /// The bake's id.
    id: String,
    /// Frame number.
    frame: u32,
    #[arg(long, default_value = "png", value_parser = ["png", "exr"])]
    format: String,
    #[arg(long)]
    width: Option<u32>,
    #[arg(long)]
    height: Option<u32>,
    /// Where to write the image.
    #[arg(long)]
    out: PathBuf,
}

fn submit(a: SubmitArgs) -> Result<()> {
    use hairbake::service::client;
    let authority = client::authority(&a.server.server).map_err(anyhow::Error::msg)?;
    let scene: serde_json::Value = if a.scene == DEFAULT_SCENE {
        serde_json::Value::String(a.scene.clone())
    } else {
        let text = std::fs::read_to_string(&a.scene).with_context(|| format!("reading {}", a.scene))?;
        serde_json::from_str(&text).with_context(|| format!("{} is not JSON", a.scene))?
    };
    let mut body = serde_json::json!({ "scene": scene });
    if let Some(n) = a.strands {
        body["strands"] = n.into();
    }
    if let Some(k) = a.rays {
        body["rays"] = k.into();
    }
    if let Some(s) = a.source {
        body["source"] = match s { SourceArg::Skin => "skin", SourceArg::Raytrace => "raytrace", SourceArg::Auto => "auto" }.into();
    }
    let bearer = a.server.bearer()?;
    let mut headers = vec![("Content-Type", "application/json")];
    if let Some(b) = &bearer {
        headers.push(("Authorization", b.as_str()));
    }
    let r = client::request(&authority, "POST", "/v1/bakes", &headers, body.to_string().as_bytes()).map_err(anyhow::Error::msg)?;
    let mut v = r.json().map_err(anyhow::Error::msg)?;
    let id = v["id"].as_str().unwrap_or_default().to_string();
    while a.wait && matches!(v["state"].as_str(), Some("queued" | "running")) {
        std::thread::sleep(Duration::from_millis(200));
        v = client::request(&authority, "GET", &format!("/v1/bakes/{id}"), &[], b"").map_err(anyhow::Error::msg)?.json().map_err(anyhow::Error::msg)?;
    }
    say!("{v}");
    if a.wait && v["state"] != "succeeded" {
        bail!("bake {id} ended {}", v["state"]);
    }
    Ok(())
}

fn status(a: StatusArgs) -> Result<()> {
    use hairbake::service::client;
    let authority = client::authority(&a.server.server).map_err(anyhow::Error::msg)?;
    let v = client::request(&authority, "GET", &format!("/v1/bakes/{}", a.id), &[], b"").map_err(anyhow::Error::msg)?.json().map_err(anyhow::Error::msg)?;
    say!("{v}");
    Ok(())
}

fn fetch(a: FetchArgs) -> Result<()> {
    use hairbake::service::client;
    let authority = client::authority(&a.server.server).map_err(anyhow::Error::msg)?;
    let mut path = format!("/v1/bakes/{}/frames/{}?format={}", a.id, a.frame, a.format);
    if let Some(w) = a.width {
        path.push_str(&format!("&width={w}"));
    }
    if let Some(h) = a.height {
        path.push_str(&format!("&height={h}"));
    }
    let r = client::request(&authority, "GET", &path, &[], b"").map_err(anyhow::Error::msg)?;
    if r.status != 200 {
        r.json().map_err(anyhow::Error::msg)?;
        bail!("HTTP {}", r.status);
    }
    hairbake::fsutil::write_atomic(&a.out, &r.body).map_err(|e| anyhow::anyhow!("writing {}: {e}", a.out.display()))?;
    say!("wrote {} ({} bytes)", a.out.display(), r.body.len());
    Ok(())
}

#[derive(Subcommand)]
enum BenchCommand {
    /// The ray-traced bake: K, AO radius, traversal rays/s, threads, and the skin source.
    Bake(BenchBakeArgs),
    /// Animation: rotated N_O against a re-bake of the frame, per deformer and amplitude.
    Animation(BenchAnimationArgs),
    /// The service: cold, warm-bake and cached frames; throughput and latency under load.
    Service(BenchServiceArgs),
    /// What accuracy costs in time: the ladder from the reference renderer to the seed's method,
    /// each rung timed and compared with the reference (Markdown table, plots, heat maps).
    Accuracy(BenchAccuracyArgs),
}

#[derive(Args)]
struct BenchAccuracyArgs {
    /// The scene (the built-in one at 20000 strands unless --strands says otherwise).
    #[command(flatten)]
    scene: SceneArgs,
    /// Image size of the compared frames.
    #[arg(long, default_value_t = 320)]
    width: u32,
    #[arg(long, default_value_t = 240)]
    height: u32,
    /// Tessellated points per span (the reference's cost grows with it).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=16))]
    tessellation: u32,
    /// Samples per point of the reference every rung is compared with.
    #[arg(long, default_value_t = 128, value_parser = clap::value_parser!(u32).range(16..=65536))]
    truth_samples: u32,
    /// Skip the animated-frame rungs (and their second reference render).
    #[arg(long)]
    no_animation: bool,
    /// A short ladder (K 2 and 8, maps 8/16 and 16/32, one bake of 16 rays): a smoke test of
    /// the command, not a measurement.
    #[arg(long)]
    quick: bool,
    /// Directory for accuracy.md, the plots (PNG and SVG), the images and the heat maps.
    #[arg(long, default_value = "out/accuracy")]
    out: PathBuf,
}

#[derive(Args)]
struct BenchServiceArgs {
    /// Strands of the built-in groom.
    #[arg(long, default_value_t = 20_000)]
    strands: u32,
}

#[derive(Args)]
struct BenchAnimationArgs {
    #[command(flatten)]
    scene: SceneArgs,
    /// Where N_O and h_O come from, for the rest bake and the re-bakes.
    #[arg(long, value_enum, default_value = "auto")]
    source: SourceArg,
    /// Rays per control point when the source is ray tracing.
    #[arg(long, default_value_t = 32)]
    rays: u32,
    /// Image size of the compared frames.
    #[arg(long, default_value_t = 512)]
    width: u32,
    #[arg(long, default_value_t = 384)]
    height: u32,
}

#[derive(Args)]
struct BenchBakeArgs {
    #[command(flatten)]
    scene: SceneArgs,
    /// About this many CPs are sampled for the errors and times.
    #[arg(long, default_value_t = 2000)]
    sample: usize,
    /// Rays per CP of the reference.
    #[arg(long, default_value_t = 4096)]
    reference_rays: u32,
}

/// How the planner is asked, and what overrides it (shared by `plan` and `render`).
#[derive(Args)]
struct PlanArgs {
    /// Largest relative RMS error of the prefilter and shading-normal discretisation the plan
    /// may cost (against the converged method, measured on probes of the environment).
    #[arg(long, default_value_t = hairbake::plan::DEFAULT_TARGET_ERROR)]
    target_error: f64,
    /// K shading normals, overriding the plan (and the scene).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=256))]
    normals: Option<u32>,
    /// Prefilter face sizes DIFFUSE/SPECULAR, e.g. 16/32, overriding the plan (and the scene).
    #[arg(long, value_name = "D/S")]
    maps: Option<String>,
    /// Use the scene's settings as written (defaults where it has none): no planning.
    #[arg(long)]
    no_plan: bool,
}

impl PlanArgs {
    /// Applies --normals and --maps to a scene as fixed settings.
    fn overrides(&self, scene: &mut scene::Scene) -> Result<()> {
        if let Some(k) = self.normals {
            scene.material.normals = k;
            scene.fixed.normals = true;
        }
        if let Some(m) = &self.maps {
            let parse = |v: &str, max: u32| -> Result<usize> {
                let n: u32 = v.trim().parse().with_context(|| format!("--maps {m}: {v:?} is not a face size"))?;
                if !(2..=max).contains(&n) {
                    bail!("--maps {m}: face sizes must be in [2, {max}], got {n}");
                }
                Ok(n as usize)
            };
            let (d, sp) = m.split_once('/').with_context(|| format!("--maps {m}: expected DIFFUSE/SPECULAR, e.g. 16/32"))?;
            scene.prefilter.diffuse_size = parse(d, scene::limits::MAX_DIFFUSE_MAP_SIZE)?;
            scene.prefilter.specular_size = parse(sp, scene::limits::MAX_SPECULAR_MAP_SIZE)?;
            scene.fixed.maps = true;
        }
        if !(self.target_error > 0.0 && self.target_error < 10.0) {
            bail!("--target-error must be in (0, 10), got {}", self.target_error);
        }
        Ok(())
    }

    /// Plans the scene unless --no-plan, applies the plan, and returns it with the prefiltered
    /// environment (computed once either way).
    fn plan(&self, scene: &mut scene::Scene, reference: bool) -> Result<(Option<hairbake::plan::Plan>, hairbake::environment::prefilter::Prefiltered)> {
        self.overrides(scene)?;
        if self.no_plan {
            return Ok((None, hairbake::pipeline::prefilter(scene)));
        }
        let request = hairbake::plan::Request { target_error: self.target_error, reference, ..Default::default() };
        let (plan, env) = hairbake::plan::plan(scene, &request);
        plan.apply(scene);
        Ok((Some(plan), env))
    }
}

#[derive(Args)]
struct PlanCmdArgs {
    #[command(flatten)]
    scene: SceneArgs,
    #[command(flatten)]
    plan: PlanArgs,
    /// Plan for the reference renderer as well.
    #[arg(long)]
    reference: bool,
    /// Print the plan as JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct SceneArgs {
    /// A scene JSON file, or the built-in `furry-torus`.
    #[arg(long, default_value = DEFAULT_SCENE)]
    scene: String,
    /// Override the strand count of a built-in groom (quick previews).
    #[arg(long)]
    strands: Option<u32>,
    /// Light with this lat-long .exr or .hdr file instead of the scene's environment.
    #[arg(long)]
    environment: Option<PathBuf>,
}

#[derive(Args)]
struct RenderArgs {
    #[command(flatten)]
    scene: SceneArgs,
    #[command(flatten)]
    plan: PlanArgs,
    /// Image width in pixels (overrides the scene).
    #[arg(long)]
    width: Option<u32>,
    /// Image height in pixels (overrides the scene).
    #[arg(long)]
    height: Option<u32>,
    /// Output prefix: writes PREFIX.exr and PREFIX.png (directories are created).
    #[arg(long, default_value = "out/frame")]
    out: PathBuf,
    /// Shade with the N_O and h_O of this bake file (made by `hairbake bake` for this scene)
    /// instead of computing them.
    #[arg(long, conflicts_with = "source")]
    bake: Option<PathBuf>,
    /// Where N_O and h_O come from when there is no --bake.
    #[arg(long, value_enum)]
    source: Option<SourceArg>,
    /// Rays per control point when the source is ray tracing.
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..=65536))]
    rays: u32,
    /// Animate the skin with a built-in deformer: twist, bend or wave, optionally with an
    /// amplitude (radians for twist and bend, world units for wave), e.g. `twist:0.8`.
    #[arg(long, value_name = "NAME[:AMPLITUDE]")]
    animation: Option<String>,
    /// Render frames A to B inclusive of the animation, to PREFIX.NNNN.exr and .png.
    #[arg(long, value_name = "A..B")]
    frames: Option<String>,
    /// The frame whose N_O and h_O are computed and then rotated to every other frame
    /// (default: the rest pose). Not with --bake, which holds the rest pose.
    #[arg(long, conflicts_with = "bake")]
    bake_frame: Option<u32>,
    /// Render the reference instead: Monte Carlo integration of Kajiya-Kay against the full
    /// environment with visibility ray-traced through the hair and skin (slow; the measuring
    /// stick of `bench accuracy`).
    #[arg(long, conflicts_with_all = ["bake", "source", "frames", "bake_frame"])]
    reference: bool,
    /// Samples per shading point of --reference (three rays each).
    #[arg(long, default_value_t = 64, requires = "reference", value_parser = clap::value_parser!(u32).range(1..=65536))]
    samples: u32,
    /// Seed of --reference's random numbers (the image is a function of it).
    #[arg(long, default_value_t = 1, requires = "reference")]
    seed: u64,
}

/// Parses `A..B` (inclusive).
fn parse_frames(s: &str) -> Result<(u32, u32)> {
    let (a, b) = s.split_once("..").with_context(|| format!("--frames {s}: expected A..B, e.g. 0..23"))?;
    let a: u32 = a.trim().parse().with_context(|| format!("--frames {s}: {a:?} is not a frame number"))?;
    let b: u32 = b.trim().parse().with_context(|| format!("--frames {s}: {b:?} is not a frame number"))?;
    if b < a {
        bail!("--frames {s}: the range ends before it starts");
    }
    Ok((a, b))
}

/// Applies `--animation NAME[:AMPLITUDE]` to a description.
fn apply_animation(desc: &mut SceneDesc, arg: &str) -> Result<()> {
    let (name, amplitude) = match arg.split_once(':') {
        Some((n, a)) => (n, Some(a.parse::<f32>().with_context(|| format!("--animation {arg}: {a:?} is not an amplitude"))?)),
        None => (arg, None),
    };
    let deformer = match name {
        "twist" => DeformerDesc::Twist,
        "bend" => DeformerDesc::Bend,
        "wave" => DeformerDesc::Wave,
        other => bail!("--animation {arg}: unknown deformer {other:?} (twist, bend or wave)"),
    };
    let mut d = match &desc.animation {
        Some(AnimationDesc::Deform(d)) => d.clone(),
        _ => DeformDesc::default(),
    };
    d.deformer = deformer;
    if name == "wave" && amplitude.is_none() && !matches!(&desc.animation, Some(AnimationDesc::Deform(_))) {
        d.amplitude = 0.05;
    }
    if let Some(a) = amplitude {
        d.amplitude = a;
    }
    desc.animation = Some(AnimationDesc::Deform(d));
    Ok(())
}

fn source_of(arg: Option<SourceArg>) -> hairbake::bake::Source {
    match arg.unwrap_or(SourceArg::Auto) {
        SourceArg::Skin => hairbake::bake::Source::Skin,
        SourceArg::Raytrace => hairbake::bake::Source::Raytrace,
        SourceArg::Auto => hairbake::bake::Source::Auto,
    }
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum SourceArg {
    /// Nearest skin point (short hair).
    Skin,
    /// Ray-traced bent-normal volumetric occlusion (long hair).
    Raytrace,
    /// Skin for short hair, ray tracing for long hair (see the README for the rule).
    Auto,
}

#[derive(Args)]
struct BakeArgs {
    #[command(flatten)]
    scene: SceneArgs,
    /// Rays per control point for the ray-traced source.
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..=65536))]
    rays: u32,
    /// Where N_O and h_O come from.
    #[arg(long, value_enum, default_value = "auto")]
    source: SourceArg,
    /// Longest distance a ray looks for hair, world units (default: no limit).
    #[arg(long)]
    ao_radius: Option<f32>,
    /// Trace every N-th control point of each strand (and its tip) and interpolate the rest.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
    stride: u32,
    /// The bake file to write.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct InspectArgs {
    /// A bake file.
    file: PathBuf,
    /// Print every control point as JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct ExportArgs {
    #[command(flatten)]
    scene: SceneArgs,
    /// The .hair file to write.
    #[arg(long)]
    hair: PathBuf,
    /// Also write the skin mesh as OBJ.
    #[arg(long)]
    skin: Option<PathBuf>,
}

fn main() {
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Render(a) => render(a),
        Command::Bake(a) => bake(a),
        Command::Inspect(a) => inspect(a),
        Command::Export(a) => export(a),
        Command::Bench(BenchCommand::Bake(a)) => {
            let (desc, base) = scene_desc(&a.scene, None, None)?;
            let scene = scene::build(&desc, &base, &a.scene.scene)?;
            let report = hairbake::bench::bake_ladder(&scene, a.sample, a.reference_rays, &|line| eprintln!("{line}"));
            say!("{report}");
            Ok(())
        }
        Command::Submit(a) => submit(a),
        Command::Status(a) => status(a),
        Command::Fetch(a) => fetch(a),
        Command::Serve(a) => {
            let token = match &a.token_file {
                Some(path) => {
                    let text = std::fs::read_to_string(path).with_context(|| format!("reading --token-file {}", path.display()))?;
                    Some(text.lines().next().unwrap_or("").trim().to_string())
                }
                None => std::env::var("HAIRBAKE_TOKEN").ok().map(|t| t.trim().to_string()),
            };
            if token.as_ref().is_some_and(|t| t.len() < 16) {
                bail!("the bearer token must be at least 16 characters");
            }
            if !a.addr.ip().is_loopback() && token.is_none() {
                bail!("--addr {}: serving beyond loopback needs a bearer token (--token-file or $HAIRBAKE_TOKEN)", a.addr);
            }
            let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
            runtime.block_on(async {
                let listener = tokio::net::TcpListener::bind(a.addr).await.with_context(|| format!("binding {}", a.addr))?;
                say!("hairbake serving on http://{} (data in {})", listener.local_addr()?, a.data.display());
                let shutdown = async {
                    let ctrl_c = tokio::signal::ctrl_c();
                    #[cfg(unix)]
                    {
                        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).expect("SIGTERM handler");
                        tokio::select! { _ = ctrl_c => {}, _ = term.recv() => {} }
                    }
                    #[cfg(not(unix))]
                    let _ = ctrl_c.await;
                };
                if let Some(f) = a.files.as_ref().filter(|f| !f.is_dir()) {
                    bail!("--files {}: not a directory", f.display());
                }
                let config = hairbake::service::Config { token, files: a.files.clone(), ..hairbake::service::Config::new(a.data.clone()) };
                say!("mutating requests {}", if config.token.is_some() { "need the bearer token" } else { "are open (loopback only)" });
                hairbake::service::run(listener, config, shutdown)
                    .await
                    .map_err(|e| anyhow::anyhow!(e))
            })
        }
        Command::Bench(BenchCommand::Accuracy(a)) => bench_accuracy(a),
        Command::Bench(BenchCommand::Service(a)) => {
            let report = hairbake::bench::service_ladder(a.strands, &|line| eprintln!("{line}")).map_err(anyhow::Error::msg)?;
            say!("{report}");
            Ok(())
        }
        Command::Bench(BenchCommand::Animation(a)) => {
            let (desc, base) = scene_desc(&a.scene, Some(a.width), Some(a.height))?;
            let scene = scene::build(&desc, &base, &a.scene.scene)?;
            let options = hairbake::pipeline::BakeOptions { source: source_of(Some(a.source)), rays: a.rays, ..Default::default() };
            let report = hairbake::bench::animation_ladder(&scene, &options, &|line| eprintln!("{line}"));
            say!("{report}");
            Ok(())
        }
        Command::Plan(a) => {
            let (desc, base) = scene_desc(&a.scene, None, None)?;
            let mut scene = scene::build(&desc, &base, &a.scene.scene)?;
            let (plan, _) = a.plan.plan(&mut scene, a.reference)?;
            let Some(plan) = plan else { bail!("--no-plan: nothing to show") };
            if a.json {
                say!("{}", serde_json::to_string_pretty(&plan)?);
            } else {
                say!("Plan for {} (target error {:.1} %):\n\n{}", a.scene.scene, 100.0 * plan.target_error, plan.table());
            }
            Ok(())
        }
        Command::Schema => {
            use std::io::Write;
            let _ = std::io::stdout().write_all(scene::schema_json().as_bytes());
            Ok(())
        }
    }
}

/// `bench accuracy`: runs the ladder, prints the table, writes plots, images and heat maps.
fn bench_accuracy(mut a: BenchAccuracyArgs) -> Result<()> {
    if a.scene.strands.is_none() && a.scene.scene == DEFAULT_SCENE {
        a.scene.strands = Some(20_000);
    }
    let (mut desc, base) = scene_desc(&a.scene, Some(a.width), Some(a.height))?;
    desc.image.tessellation = a.tessellation;
    scene::validate(&desc).map_err(|errors| scene::SceneError { source_name: a.scene.scene.clone(), errors })?;
    let scene = scene::build(&desc, &base, &a.scene.scene)?;
    let config = hairbake::accuracy::Config {
        truth_samples: a.truth_samples,
        reference_samples: [4, 16, 32].into_iter().filter(|&n| n < a.truth_samples).collect(),
        twist: if a.no_animation { None } else { Some(1.0) },
        ..Default::default()
    };
    let config = if a.quick {
        hairbake::accuracy::Config { bake_rays: vec![16], normals: vec![2, 8], map_sizes: vec![(8, 16), (16, 32)], exact_samples: 16, ..config }
    } else {
        config
    };
    let started = Instant::now();
    let ladder = hairbake::accuracy::ladder(&scene, &config, &|line| eprintln!("[{:>6.1} s] {line}", started.elapsed().as_secs_f64()))
        .map_err(anyhow::Error::msg)?;
    let heat = a.out.join("heat");
    std::fs::create_dir_all(&heat).with_context(|| format!("creating {}", heat.display()))?;
    let write = |path: PathBuf, bytes: &[u8]| -> Result<()> {
        hairbake::fsutil::write_atomic(&path, bytes).map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))
    };
    // Heat maps at a fixed scale (50 % of the mean hair radiance is white), so rungs compare.
    for r in &ladder.rungs {
        let (reference, _) = &ladder.references[r.against];
        let rgb = hairbake::accuracy::heat_map(&r.image, reference, &ladder.masks[r.against], 0.5);
        let png = hairbake::plot::encode_rgb_png(&rgb, r.image.width as u32, r.image.height as u32).map_err(anyhow::Error::msg)?;
        write(heat.join(format!("{}.png", r.name)), &png)?;
        write(a.out.join(format!("{}.png", r.name)), &output::encode_png(&r.image, scene.exposure).map_err(anyhow::Error::msg)?)?;
    }
    for (i, (reference, _)) in ladder.references.iter().enumerate() {
        let name = if i == 0 { "reference.png" } else { "reference-animated.png" };
        write(a.out.join(name), &output::encode_png(reference, scene.exposure).map_err(anyhow::Error::msg)?)?;
    }
    let caption = format!("{} strands, {}x{}", scene.hair.n_strands(), scene.width, scene.height);
    for (i, title) in ["still frame", "animated frame (twist 1.0, frame 23)"].iter().enumerate().take(ladder.references.len()) {
        let series = hairbake::plot::Series { title, rungs: &ladder.rungs, against: i };
        let (svg, png) = hairbake::plot::error_vs_time(&caption, &series, 1000, 700).map_err(anyhow::Error::msg)?;
        let stem = if i == 0 { "accuracy-still" } else { "accuracy-animated" };
        write(a.out.join(format!("{stem}.svg")), svg.as_bytes())?;
        write(a.out.join(format!("{stem}.png")), &png)?;
    }
    let md = format!(
        "Scene {}: {} strands, {} CPs, tessellation {}, {}x{}; environment {}x{}. Reference {} samples per point.\n\n{}",
        a.scene.scene,
        scene.hair.n_strands(),
        scene.hair.n_points(),
        scene.tessellation,
        scene.width,
        scene.height,
        scene.environment.width,
        scene.environment.height,
        a.truth_samples,
        hairbake::accuracy::table(&ladder)
    );
    write(a.out.join("accuracy.md"), md.as_bytes())?;
    say!("{md}");
    say!("wrote {}/accuracy.md, accuracy-*.png|svg, the rung images and heat/*.png", a.out.display());
    Ok(())
}

/// Loads the scene description and applies the command-line overrides, re-validating after.
fn scene_desc(a: &SceneArgs, width: Option<u32>, height: Option<u32>) -> Result<(SceneDesc, PathBuf)> {
    let (mut desc, base) = scene::load(&a.scene)?;
    if let Some(n) = a.strands {
        match &mut desc.hair {
            HairDesc::Groom(g) => g.strands = n,
            HairDesc::File(_) => bail!("--strands applies to a built-in groom, but scene {} reads its hair from a file", a.scene),
        }
    }
    if let Some(env) = &a.environment {
        let path = std::path::absolute(env).with_context(|| format!("--environment {}", env.display()))?;
        desc.environment = EnvironmentDesc::File(EnvironmentFileDesc {
            path: path.to_string_lossy().into_owned(),
            intensity: 1.0,
            rotation_deg: 0.0,
        });
    }
    if let Some(w) = width {
        desc.image.width = w;
    }
    if let Some(h) = height {
        desc.image.height = h;
    }
    scene::validate(&desc).map_err(|errors| scene::SceneError { source_name: a.scene.clone(), errors })?;
    Ok((desc, base))
}

fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(ProgressStyle::with_template("{prefix:>8} [{bar:40}] {pos}/{len} {elapsed}").unwrap().progress_chars("=> "));
    pb.set_prefix(what.to_string());
    pb
}

fn ms(d: Duration) -> String {
    format!("{:.1} ms", d.as_secs_f64() * 1e3)
}

fn render(a: RenderArgs) -> Result<()> {
    let total = Instant::now();
    let (mut desc, base) = scene_desc(&a.scene, a.width, a.height)?;
    if let Some(arg) = &a.animation {
        apply_animation(&mut desc, arg)?;
        scene::validate(&desc).map_err(|errors| scene::SceneError { source_name: a.scene.scene.clone(), errors })?;
    }
    if a.frames.is_some() || a.bake_frame.is_some() {
        return render_sequence(a, desc, base, total);
    }
    let t = Instant::now();
    let mut scene = scene::build(&desc, &base, &a.scene.scene)?;
    let build = t.elapsed();
    let t = Instant::now();
    let (plan, env) = a.plan.plan(&mut scene, a.reference)?;
    let planning = t.elapsed();
    if let Some(plan) = &plan {
        say!("plan ({}, target {:.1} %): {}", ms(planning), 100.0 * plan.target_error, plan_line(plan));
    }
    say!(
        "scene {}: {} strands, {} control points, skin {} triangles, environment {}x{}, image {}x{}",
        a.scene.scene,
        scene.hair.n_strands(),
        scene.hair.n_points(),
        scene.skin.triangles.len(),
        scene.environment.width,
        scene.environment.height,
        scene.width,
        scene.height
    );
    let shade_bar = bar(scene.hair.n_strands() as u64, "shade");
    let raster_bar = bar(0, "raster");
    let progress = |stage: Stage, done: u64, len: u64| {
        let pb = if stage == Stage::Shade { &shade_bar } else { &raster_bar };
        pb.set_length(len);
        pb.set_position(done);
    };
    if a.reference {
        let options = hairbake::reference::Options { samples: a.samples, seed: a.seed, visibility: hairbake::reference::Visibility::Traced };
        let (frame, stats) = hairbake::reference::render(&scene, None, &options, &progress);
        shade_bar.finish_and_clear();
        raster_bar.finish_and_clear();
        let (exr, png) = write_frame(&frame, &a.out, scene.exposure)?;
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
    let (attributes, source_line) = match &a.bake {
        Some(path) => {
            let bake = load_bake(path, &scene)?;
            let line = format!("  N_O, h_O from bake {} ({:?} source)", path.display(), bake.info.source);
            (bake.attributes, line)
        }
        None => {
            let source = match (a.source, &plan) {
                (None, Some(plan)) => plan.bake_source(),
                (s, _) => source_of(s),
            };
            let options = hairbake::pipeline::BakeOptions { source, rays: a.rays, ..Default::default() };
            let (bake, report) = bake_with_bar(&scene, &options, "N_O, h_O")?;
            let line = format!(
                "  N_O, h_O: {:?} source ({})\n    BVH build {}, {} {}",
                bake.info.source,
                if a.source.is_none() && plan.is_some() { "as planned" } else { report.choice.reason.as_str() },
                ms(report.build),
                if report.rays > 0 { "trace" } else { "closest-point queries" },
                ms(report.trace)
            );
            (bake.attributes, line)
        }
    };
    let (frame, render_stats) = hairbake::render::render(&scene, &attributes, &env, &progress);
    let timings = hairbake::pipeline::Timings { prefilter: planning, render: render_stats, ..Default::default() };
    shade_bar.finish_and_clear();
    raster_bar.finish_and_clear();

    let t = Instant::now();
    let (exr, png) = write_frame(&frame, &a.out, scene.exposure)?;
    let write = t.elapsed();
    let r = &timings.render;
    say!("wrote {} and {}", exr.display(), png.display());
    say!("  scene build (groom, skin, environment) {}", ms(build));
    say!("{source_line}");
    say!("  plan + environment prefilter           {}", ms(timings.prefilter));
    say!("  tessellate + shade ({} vertices)   {}", r.hair_vertices, ms(r.shade));
    say!("  rasterise ({} fragments)          {}", r.hair_fragments, ms(r.raster));
    say!("  write EXR + PNG                        {}", ms(write));
    say!(
        "  frame (shade + rasterise)              {}   total {}",
        ms(r.shade + r.raster),
        ms(total.elapsed())
    );
    Ok(())
}

/// The plan's decisions on one line.
fn plan_line(plan: &hairbake::plan::Plan) -> String {
    plan.choices.iter().map(|c| format!("{} {}", c.effect, c.decision)).collect::<Vec<_>>().join("; ")
}

/// Writes PREFIX.exr and PREFIX.png (creating directories); returns their paths.
fn write_frame(frame: &hairbake::render::Frame, prefix: &Path, exposure: f32) -> Result<(PathBuf, PathBuf)> {
    ensure_parent(prefix)?;
    let exr = with_extension(prefix, "exr");
    let png = with_extension(prefix, "png");
    output::write_exr(frame, &exr)?;
    output::write_png(frame, &png, exposure)?;
    Ok((exr, png))
}

/// `render --frames A..B`: N_O and h_O once, at the bake frame, then every frame re-posed.
fn render_sequence(a: RenderArgs, desc: SceneDesc, base: PathBuf, total: Instant) -> Result<()> {
    let mut scene = scene::build(&desc, &base, &a.scene.scene)?;
    let (plan, env) = a.plan.plan(&mut scene, false)?;
    if let Some(plan) = &plan {
        say!("plan (target {:.1} %): {}", 100.0 * plan.target_error, plan_line(plan));
    }
    let Some(motion) = &scene.motion else {
        bail!("--frames and --bake-frame need an animation: give --animation NAME[:AMPLITUDE] or an \"animation\" in the scene");
    };
    let n = motion.n_frames();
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
    // One binding of the strands to the rest skin serves the bake frame and every other frame.
    let binding = hairbake::pipeline::Shot::bind(&scene);
    let attributes = match &a.bake {
        Some(path) => load_bake(path, &scene)?.attributes,
        None => {
            // Bake the scene posed at the bake frame.
            let posed = hairbake::pipeline::Shot::posed_scene(&scene, &binding, a.bake_frame);
            let source = match (a.source, &plan) {
                (None, Some(plan)) => plan.bake_source(),
                (s, _) => source_of(s),
            };
            let options = hairbake::pipeline::BakeOptions { source, rays: a.rays, ..Default::default() };
            let cancel = std::sync::atomic::AtomicBool::new(false);
            let (bake, report) = hairbake::pipeline::bake(&posed, &options, &|_, _| {}, &cancel)?;
            say!("N_O, h_O at {}: {:?} source ({})", a.bake_frame.map_or("the rest pose".to_string(), |f| format!("frame {f}")), bake.info.source, report.choice.reason);
            bake.attributes
        }
    };
    let bake_time = t.elapsed();
    let shot = hairbake::pipeline::Shot::with_binding(&scene, &attributes, a.bake_frame, binding);
    ensure_parent(&a.out)?;
    say!("bake {} ; then per frame: deform, rotate, shade, rasterise, write", ms(bake_time));
    let pb = bar(u64::from(last - first + 1), "frames");
    for f in first..=last {
        let (frame, timings) = shot.render(Some(f), &env, &|_, _, _| {});
        let t = Instant::now();
        let prefix = PathBuf::from(format!("{}.{f:04}", a.out.display()));
        output::write_exr(&frame, &with_extension(&prefix, "exr"))?;
        output::write_png(&frame, &with_extension(&prefix, "png"), scene.exposure)?;
        pb.inc(1);
        pb.suspend(|| {
            say!(
                "  frame {f:04}: deform {}, rotate {}, shade {}, rasterise {}, write {}",
                ms(timings.deform),
                ms(timings.rotate),
                ms(timings.render.shade),
                ms(timings.render.raster),
                ms(t.elapsed())
            )
        });
    }
    pb.finish_and_clear();
    say!("wrote {}.{first:04}..{last:04}.exr/png in {}", a.out.display(), ms(total.elapsed()));
    Ok(())
}

fn bake(a: BakeArgs) -> Result<()> {
    let total = Instant::now();
    if let Some(r) = a.ao_radius {
        if !(r > 0.0) {
            bail!("--ao-radius must be a positive distance, got {r}");
        }
    }
    let (desc, base) = scene_desc(&a.scene, None, None)?;
    let mut scene = scene::build(&desc, &base, &a.scene.scene)?;
    // The occlusion half of the plan: the source (for auto) and the inner sphere.
    let occlusion = hairbake::plan::occlusion(&scene);
    scene.occlusion.inner_radius = occlusion.inner_radius;
    let options = hairbake::pipeline::BakeOptions {
        source: if matches!(a.source, SourceArg::Auto) { occlusion.bake_source() } else { source_of(Some(a.source)) },
        rays: a.rays,
        ao_radius: a.ao_radius.unwrap_or(f32::INFINITY),
        stride: a.stride,
    };
    let (bake, report) = bake_with_bar(&scene, &options, "bake")?;
    let bytes = hairbake::bake::file::encode(&bake);
    ensure_parent(&a.out)?;
    hairbake::fsutil::write_atomic(&a.out, &bytes).map_err(|e| anyhow::anyhow!("writing {}: {e}", a.out.display()))?;
    let secs = report.trace.as_secs_f64();
    say!("wrote {} ({} bytes)", a.out.display(), bytes.len());
    say!("  source      {:?}: {}", bake.info.source, report.choice.reason);
    say!("  CPs         {} in {} strands", scene.hair.n_points(), scene.hair.n_strands());
    if report.rays > 0 {
        say!("  rays        {} ({} per CP), {:.2} M rays/s", report.rays, bake.info.rays, report.rays as f64 / secs.max(1e-9) / 1e6);
        say!("  crossings   {} hair, {} rays blocked by skin", report.hair_crossings, report.skin_blocked);
        say!("  h_O fit     mean residual {:.4}, max {:.4} (table accuracy {:.1e}); {} CPs with a fallback N_O",
            bake.info.mean_residual, bake.info.max_residual, report.table_error, report.fallback_normals);
    } else {
        say!("  layer       thickness {:.4}", bake.info.layer_thickness);
    }
    say!("  time        BVH build {}, {} {}, total {}", ms(report.build), if report.rays > 0 { "trace" } else { "queries" }, ms(report.trace), ms(total.elapsed()));
    Ok(())
}

fn inspect(a: InspectArgs) -> Result<()> {
    let bytes = std::fs::read(&a.file).with_context(|| format!("reading {}", a.file.display()))?;
    let bake = hairbake::bake::file::decode(&bytes, None).with_context(|| format!("bake {}", a.file.display()))?;
    let i = &bake.info;
    let hash = hairbake::bake::file::hex(&i.scene_hash);
    if a.json {
        use std::io::Write;
        let mut out = std::io::BufWriter::new(std::io::stdout().lock());
        let write = |out: &mut std::io::BufWriter<std::io::StdoutLock>| -> std::io::Result<()> {
            write!(out, "{{\"scene_hash\": \"{hash}\", \"source\": \"{}\", \"rays\": {}, \"control_points\": [",
                if i.source == hairbake::bake::file::SourceKind::Skin { "skin" } else { "raytrace" }, i.rays)?;
            let mut first = true;
            for s in 0..bake.starts.len().saturating_sub(1) {
                for (j, k) in (bake.starts[s] as usize..bake.starts[s + 1] as usize).enumerate() {
                    let (p, n) = (bake.positions[k], bake.attributes.n_o[k]);
                    let h = bake.attributes.h_o[k];
                    write!(
                        out,
                        "{}{{\"strand\": {s}, \"index\": {j}, \"position\": [{}, {}, {}], \"n_o\": [{}, {}, {}], \"h_o\": {h}}}",
                        if first { "" } else { ", " },
                        p.x, p.y, p.z, n.x, n.y, n.z
                    )?;
                    first = false;
                }
            }
            writeln!(out, "]}}")?;
            out.flush()
        };
        let _ = write(&mut out);
        return Ok(());
    }
    let n = bake.positions.len();
    let mean_h = bake.attributes.h_o.iter().map(|&h| f64::from(h)).sum::<f64>() / n.max(1) as f64;
    say!("{}: hairbake bake, format version {}", a.file.display(), hairbake::bake::file::VERSION);
    say!("  source        {:?}{}", i.source, if i.rays > 0 { format!(", {} rays per CP", i.rays) } else { String::new() });
    say!("  scene hash    {hash}");
    say!("  strands       {}", bake.starts.len().saturating_sub(1));
    say!("  CPs           {n}");
    say!("  occlusion     rho {}, inner radius {}", i.rho, i.inner_radius);
    if i.source == hairbake::bake::file::SourceKind::Raytrace {
        say!("  AO radius     {}", if i.ao_radius.is_finite() { format!("{}", i.ao_radius) } else { "none".into() });
        say!("  h_O fit       mean residual {:.4}, max {:.4}", i.mean_residual, i.max_residual);
    } else {
        say!("  layer         thickness {:.4}", i.layer_thickness);
    }
    say!("  mean h_O      {mean_h:.4}");
    Ok(())
}

/// Bakes with a progress bar on the terminal.
fn bake_with_bar(
    scene: &scene::Scene,
    options: &hairbake::pipeline::BakeOptions,
    label: &str,
) -> Result<(hairbake::bake::file::Bake, hairbake::pipeline::BakeReport)> {
    let pb = bar(scene.hair.n_points() as u64, label);
    let cancel = std::sync::atomic::AtomicBool::new(false);
    let out = hairbake::pipeline::bake(scene, options, &|d, t| {
        pb.set_length(t);
        pb.set_position(d);
    }, &cancel)?;
    pb.finish_and_clear();
    Ok(out)
}

/// Reads a bake file and checks it belongs to `scene`.
fn load_bake(path: &Path, scene: &scene::Scene) -> Result<hairbake::bake::file::Bake> {
    let bytes = std::fs::read(path).with_context(|| format!("reading bake {}", path.display()))?;
    Ok(hairbake::pipeline::bake_for_scene(&bytes, scene).with_context(|| format!("bake {}", path.display()))?)
}

/// Creates the directory an output file goes into.
fn ensure_parent(path: &Path) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    Ok(())
}

fn with_extension(prefix: &Path, ext: &str) -> PathBuf {
    let mut name = prefix.as_os_str().to_os_string();
    name.push(".");
    name.push(ext);
    PathBuf::from(name)
}

fn export(a: ExportArgs) -> Result<()> {
    let (desc, base) = scene_desc(&a.scene, None, None)?;
    let scene = scene::build(&desc, &base, &a.scene.scene)?;
    let file = hairbake::strands::cyhair::HairFile {
        hair: scene.hair.clone(),
        transparency: None,
        colors: None,
        info: format!("hairbake export of {}", a.scene.scene),
    };
    let bytes = hairbake::strands::cyhair::encode(&file)?;
    std::fs::write(&a.hair, bytes).with_context(|| format!("writing {}", a.hair.display()))?;
    say!("wrote {}: {} strands, {} points", a.hair.display(), scene.hair.n_strands(), scene.hair.n_points());
    if let Some(path) = &a.skin {
        let f = std::fs::File::create(path).with_context(|| format!("writing {}", path.display()))?;
        hairbake::skin::obj::write(&scene.skin, std::io::BufWriter::new(f)).with_context(|| format!("writing {}", path.display()))?;
        say!("wrote {}: {} triangles", path.display(), scene.skin.triangles.len());
    }
    Ok(())
}
