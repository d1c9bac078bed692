//! The command line's types (clap) and their conversion into library requests: scene
//! descriptions with the flags applied, plan requests, bake options, frame ranges.

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use hairbake::bake::Source;
use hairbake::scene::{self, DEFAULT_SCENE, desc::*};
use std::path::PathBuf;

/// `--source skin|raytrace|auto` as a `Source`.
fn source_parser() -> impl clap::builder::TypedValueParser<Value = Source> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(Source::ALL.map(Source::name)).map(|s| Source::parse(&s).expect("a possible value"))
}

#[derive(Parser)]
#[command(name = "hairbake", version, about = "Quick image-based lighting of hair: occlusion bake, Kajiya-Kay shading, frames")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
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
    /// Serve the bake API over HTTP (queues bakes, serves shaded frames); runs the workers too
    /// unless --workers 0.
    Serve(ServeArgs),
    /// Run bake and job workers alone, without the API, on records shared with `serve` nodes
    /// (--database postgres://...) and a shared store.
    Worker(WorkerArgs),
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

/// Where records and files live, and how long a claim lasts: the flags `serve` and `worker` share.
#[derive(Args)]
pub struct FarmArgs {
    /// Where the records (the queue of bakes, jobs and frames) live: `sqlite`, in --data, for one
    /// server alone; or a postgres://USER@HOST/DB URL that many API nodes and workers share.
    #[arg(long, env = "HAIRBAKE_DATABASE", hide_env_values = true, default_value = "sqlite")]
    pub database: String,
    /// Where the bakes, the copies of request inputs and the frames live for every process of a
    /// farm: file:///DIR (a directory all reach) or s3://BUCKET/PREFIX (S3 settings from the
    /// usual AWS_* variables: AWS_ENDPOINT_URL, AWS_REGION, AWS_ACCESS_KEY_ID,
    /// AWS_SECRET_ACCESS_KEY, AWS_ALLOW_HTTP). Each process caches it in --data/cache.
    /// Default: the files are inside --data, this server's alone.
    #[arg(long, env = "HAIRBAKE_STORE", value_parser = store_parser)]
    pub store: Option<hairbake::service::store::Location>,
    /// MiB of files kept on local disk: the frame cache; with --store, everything cached from
    /// the shared store (least recently used evicted first).
    #[arg(long, env = "HAIRBAKE_CACHE_MIB", default_value_t = 2048, value_parser = clap::value_parser!(u64).range(1..=1 << 30))]
    pub cache_mib: u64,
    /// Seconds a worker's claim on a bake or frame lasts without renewal (renewed every third of
    /// it): a worker killed or frozen longer loses its work to another.
    #[arg(long, env = "HAIRBAKE_LEASE", default_value_t = 30.0, value_parser = seconds_parser)]
    pub lease: f64,
}

#[derive(Args)]
pub struct WorkerArgs {
    /// Directory of this worker's own files (its lock; created if needed).
    #[arg(long, env = "HAIRBAKE_DATA", default_value = "hairbake-worker-data")]
    pub data: PathBuf,
    #[command(flatten)]
    pub farm: FarmArgs,
    /// Serve this worker's /metrics (its leases among them) and /healthz here; nothing else.
    #[arg(long, env = "HAIRBAKE_METRICS_ADDR")]
    pub metrics_addr: Option<std::net::SocketAddr>,
    /// Bakes and job frames run at once (each bake already uses every core).
    #[arg(long, env = "HAIRBAKE_CONCURRENCY", default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub concurrency: u32,
}

#[derive(Args)]
pub struct ServeArgs {
    /// Address to listen on. Beyond loopback a token is required.
    #[arg(long, env = "HAIRBAKE_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: std::net::SocketAddr,
    /// File whose first line is the bearer token that POST and DELETE requests must carry
    /// (also read from $HAIRBAKE_TOKEN). Required to listen beyond loopback.
    #[arg(long, env = "HAIRBAKE_TOKEN_FILE")]
    pub token_file: Option<PathBuf>,
    /// Directory of the database, bakes and cached frames (created if needed).
    #[arg(long, env = "HAIRBAKE_DATA", default_value = "hairbake-data")]
    pub data: PathBuf,
    #[command(flatten)]
    pub farm: FarmArgs,
    /// Bake and job workers in this process: 1, or 0 for the API alone (workers run elsewhere
    /// as `hairbake worker`; frames asked for over HTTP are still rendered here).
    #[arg(long, env = "HAIRBAKE_WORKERS", default_value_t = 1, value_parser = clap::value_parser!(u32).range(0..=1))]
    pub workers: u32,
    /// Directory whose files requested scenes may reference (skin OBJ, cyHair, environment
    /// maps, OBJ sequences); nothing outside it is read. Without it, file references are refused.
    #[arg(long)]
    pub files: Option<PathBuf>,
    /// Seconds a client has to send a request's head; also the longest idle wait between
    /// requests on a kept-alive connection.
    #[arg(long, default_value_t = 10.0, value_parser = seconds_parser)]
    pub header_timeout: f64,
    /// Seconds a client has to send a request's body.
    #[arg(long, default_value_t = 30.0, value_parser = seconds_parser)]
    pub body_timeout: f64,
    /// Connections open at once; one more is answered 503 with Retry-After.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u32).range(1..=65536))]
    pub max_connections: u32,
    /// Days finished jobs, Idempotency-Keys and failed or canceled bakes are kept (succeeded
    /// bakes are kept; frames are capped by bytes).
    #[arg(long, default_value_t = 30.0, value_parser = days_parser)]
    pub retain_days: f64,
    /// Seconds open requests get to finish after SIGTERM or Ctrl-C.
    #[arg(long, default_value_t = 20.0, value_parser = seconds_parser)]
    pub shutdown_deadline: f64,
}

#[derive(Args)]
pub struct ServerArg {
    /// The server, as http://host:port.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    pub server: String,
    /// File whose first line is the server's bearer token (also read from $HAIRBAKE_TOKEN).
    #[arg(long)]
    pub token_file: Option<PathBuf>,
}

impl ServerArg {
    /// The Authorization header value, if a token is configured.
    pub fn bearer(&self) -> Result<Option<String>> {
        Ok(read_token(self.token_file.as_deref())?.map(|t| format!("Bearer {t}")))
    }
}

/// The bearer token: the first line of `file`, or $HAIRBAKE_TOKEN.
pub fn read_token(file: Option<&std::path::Path>) -> Result<Option<String>> {
    Ok(match file {
        Some(p) => {
            // A token is short: a file beyond 64 KiB (or an endless one) is not one.
            let bytes = hairbake::fsutil::read_limited(p, 64 * 1024).with_context(|| format!("reading --token-file {}", p.display()))?;
            let text = String::from_utf8(bytes).with_context(|| format!("reading --token-file {}: not UTF-8", p.display()))?;
            Some(text.lines().next().unwrap_or("").trim().to_string())
        }
        None => std::env::var("HAIRBAKE_TOKEN").ok().map(|t| t.trim().to_string()),
    })
}

#[derive(Args)]
pub struct SubmitArgs {
    #[command(flatten)]
    pub server: ServerArg,
    /// A scene JSON file (without file references), or the built-in `furry-torus`.
    #[arg(long, default_value = DEFAULT_SCENE)]
    pub scene: String,
    #[arg(long)]
    pub strands: Option<u32>,
    #[arg(long)]
    pub rays: Option<u32>,
    #[arg(long, value_parser = source_parser())]
    pub source: Option<Source>,
    /// Wait until the bake has finished (prints its final state).
    #[arg(long)]
    pub wait: bool,
}

#[derive(Args)]
pub struct StatusArgs {
    #[command(flatten)]
    pub server: ServerArg,
    /// The bake's id.
    pub id: String,
}

#[derive(Args)]
pub struct FetchArgs {
    #[command(flatten)]
    pub server: ServerArg,
    /// The bake's id.
    pub id: String,
    /// Frame number.
    pub frame: u32,
    #[arg(long, default_value = "png", value_parser = ["png", "exr"])]
    pub format: String,
    #[arg(long)]
    pub width: Option<u32>,
    #[arg(long)]
    pub height: Option<u32>,
    /// Where to write the image.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Subcommand)]
pub enum BenchCommand {
    /// The ray-traced bake: K, AO radius, traversal rays/s, threads, and the skin source.
    Bake(BenchBakeArgs),
    /// Animation: rotated N_O against a re-bake of the frame, per deformer and amplitude.
    Animation(BenchAnimationArgs),
    /// A re-shade's stages, side by side: the plan afresh against from the plan cache, shading and
    /// rasterising, the output encoded sequentially against in parallel.
    Frame(BenchFrameArgs),
    /// The service: cold, warm-bake and cached frames; throughput and latency under load.
    Service(BenchServiceArgs),
    /// What accuracy costs in time: the ladder from the reference renderer to the seed's method,
    /// each rung timed and compared with the reference (Markdown table, plots, heat maps).
    Accuracy(BenchAccuracyArgs),
    /// Where the error falls: the default path (calibrated and not) and the calibrated
    /// ray-traced bake against the reference, over hair / skin / frame pixels, per strand count
    /// and lighting (the scene's, its sky without the sun, probes).
    Split(BenchSplitArgs),
    /// The README's accuracy tables and `docs/`, regenerated: the ladder under the built-in sky
    /// (with the animated frame) and under Grace Cathedral, and the split at 20,000 and 60,000
    /// strands under the sky, the sky without its sun, Grace and Pisa (about 20 minutes).
    Docs(BenchDocsArgs),
    /// The service under a mixed load for minutes (submits, cancels, frames, jobs): resident
    /// memory, open descriptors and the database's size at the start and the end.
    Soak(BenchSoakArgs),
    /// The whole commands a user times (re-shade, first frame, ray-traced bakes, a probe-lit
    /// frame), alternated in one run, beside Blender Cycles rendering the same scene.
    Speed(BenchSpeedArgs),
    /// The queue of record and scale-out: claim latency with 100,000 frames queued (SQLite and
    /// PostgreSQL side by side), then with real processes on PostgreSQL the time from a worker's
    /// kill -9 to its bake running elsewhere, and job frames per second with 1, 2 and 3 workers.
    Farm(BenchFarmArgs),
}

#[derive(Args)]
pub struct BenchFarmArgs {
    /// A PostgreSQL server to measure on (a database of its own is made there and dropped);
    /// without it, SQLite alone.
    #[arg(long)]
    pub database: Option<String>,
    /// Strands of the bent torus the job frames show.
    #[arg(long, default_value_t = 20_000, value_parser = clap::value_parser!(u32).range(1..=500_000))]
    pub strands: u32,
    /// Frames of the job per row.
    #[arg(long, default_value_t = 24, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    pub frames: u32,
    /// An S3 store (s3://BUCKET/PREFIX, with the AWS_* settings) to measure beside the file
    /// store: the 2-worker row again with the farm's files there.
    #[arg(long, value_parser = store_parser)]
    pub s3: Option<hairbake::service::store::Location>,
}

#[derive(Args)]
pub struct BenchSpeedArgs {
    /// Alternating rounds of every command.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..=100))]
    pub runs: u32,
    /// Strands of the built-in groom (the smaller ray-traced bake has a sixth of them).
    #[arg(long, default_value_t = 60_000, value_parser = clap::value_parser!(u32).range(1..=2_000_000))]
    pub strands: u32,
    /// Image size (default: the scene's, 1024 x 768).
    #[arg(long, requires = "height")]
    pub width: Option<u32>,
    #[arg(long, requires = "width")]
    pub height: Option<u32>,
    /// The probe of the lit frame and of Cycles' render (left out if the file is missing).
    #[arg(long, default_value = "../shared/data/probes/grace.hdr")]
    pub probe: PathBuf,
    /// Blender's executable (Cycles is left out, with a note, where it does not run).
    #[arg(long, default_value = "blender")]
    pub blender: PathBuf,
    /// Leave Cycles out.
    #[arg(long)]
    pub no_cycles: bool,
    /// Cycles' samples per pixel.
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u32).range(1..=65536))]
    pub cycles_samples: u32,
    /// Scratch directory (bakes, frames, the exported groom).
    #[arg(long, default_value = "out/speed")]
    pub work: PathBuf,
    /// Also replace the block between `<!-- speed:begin -->` and `<!-- speed:end -->` in this
    /// Markdown file (the README) with the report.
    #[arg(long)]
    pub readme: Option<PathBuf>,
}

#[derive(Args)]
pub struct BenchSoakArgs {
    /// Minutes of load.
    #[arg(long, default_value_t = 10.0)]
    pub minutes: f64,
    /// Client threads.
    #[arg(long, default_value_t = 8)]
    pub clients: usize,
}

#[derive(Args, Clone)]
pub struct BenchSplitArgs {
    /// A scene JSON file, or the built-in `furry-torus`.
    #[arg(long, default_value = DEFAULT_SCENE)]
    pub scene: String,
    /// Strand counts of the built-in groom, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = [20_000u32, 60_000])]
    pub strands: Vec<u32>,
    /// A lat-long probe (.exr or .hdr) to light with besides the scene's own; repeat for more.
    #[arg(long)]
    pub probe: Vec<PathBuf>,
    /// Also light with white light from the elevations LOW to HIGH degrees above the horizon
    /// (`-10:20`), nothing else; repeat for more bands (where an error comes from).
    #[arg(long = "band", value_name = "LOW:HIGH", allow_hyphen_values = true, value_parser = hairbake::measure::split::parse_band)]
    pub band: Vec<(f32, f32)>,
    /// Leave out the scene's sky without its sun (needed for a scene lit by a file).
    #[arg(long)]
    pub no_sunless: bool,
    /// Also light with each lighting's residual alone, lights off: the map the planner leaves the
    /// seed's method where it takes lights out (the error of that share by itself; with the
    /// truth's means, the lights' part is the rest).
    #[arg(long)]
    pub residuals: bool,
    /// Image size of the compared frames.
    #[arg(long, default_value_t = 200)]
    pub width: u32,
    #[arg(long, default_value_t = 150)]
    pub height: u32,
    /// Reference samples per point of each of the two truth renders (their average is the truth).
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u32).range(1..=65536))]
    pub samples: u32,
    /// Rays per CP of the ray-traced bake.
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..=65536))]
    pub rays: u32,
    /// Write the table to DIR/accuracy-split.md.
    #[arg(long, default_value = "out/accuracy")]
    pub out: PathBuf,
    /// Also replace the block between `<!-- split:begin -->` and `<!-- split:end -->` in this
    /// Markdown file (the README) with the table.
    #[arg(long)]
    pub readme: Option<PathBuf>,
}

#[derive(Args)]
pub struct BenchDocsArgs {
    /// Directory of the real probes: grace.hdr and pisa.hdr are read from it.
    #[arg(long, default_value = "../shared/data/probes")]
    pub probes: PathBuf,
    /// The Markdown file whose `accuracy-default`, `accuracy-grace` and `split` blocks are
    /// replaced.
    #[arg(long, default_value = "README.md")]
    pub readme: PathBuf,
    /// Where the reports, plots and chosen images go.
    #[arg(long, default_value = "docs")]
    pub docs: PathBuf,
    /// Scratch directory for the ladders' whole output.
    #[arg(long, default_value = "out/docs")]
    pub work: PathBuf,
    /// Every step at a tiny size (3,000 strands, 64 x 48, few samples): a smoke test of the
    /// command, not a measurement.
    #[arg(long)]
    pub quick: bool,
}

#[derive(Args, Clone)]
pub struct BenchAccuracyArgs {
    /// The scene (the built-in one at 20000 strands unless --strands says otherwise).
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Image size of the compared frames.
    #[arg(long, default_value_t = 320)]
    pub width: u32,
    #[arg(long, default_value_t = 240)]
    pub height: u32,
    /// Tessellated points per span (the reference's cost grows with it).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=16))]
    pub tessellation: u32,
    /// Samples per point of the reference every rung is compared with.
    #[arg(long, default_value_t = 128, value_parser = clap::value_parser!(u32).range(16..=65536))]
    pub truth_samples: u32,
    /// Skip the animated-frame rungs (and their second reference render).
    #[arg(long)]
    pub no_animation: bool,
    /// A short ladder (K 2 and 8, maps 8/16 and 16/32, one bake of 16 rays): a smoke test of
    /// the command, not a measurement.
    #[arg(long)]
    pub quick: bool,
    /// Directory for accuracy.md, the plots (PNG and SVG), the images and the heat maps.
    #[arg(long, default_value = "out/accuracy")]
    pub out: PathBuf,
}

#[derive(Args)]
pub struct BenchServiceArgs {
    /// Strands of the built-in groom.
    #[arg(long, default_value_t = 20_000)]
    pub strands: u32,
}

#[derive(Args)]
pub struct BenchFrameArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Runs of each variant (alternating).
    #[arg(long, default_value_t = 4)]
    pub runs: usize,
    /// Image size (default: the scene's).
    #[arg(long)]
    pub width: Option<u32>,
    #[arg(long)]
    pub height: Option<u32>,
}

#[derive(Args)]
pub struct BenchAnimationArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Where N_O and h_O come from, for the rest bake and the re-bakes.
    #[arg(long, value_parser = source_parser(), default_value = "auto")]
    pub source: Source,
    /// Rays per control point when the source is ray tracing.
    #[arg(long, default_value_t = 32)]
    pub rays: u32,
    /// Image size of the compared frames.
    #[arg(long, default_value_t = 512)]
    pub width: u32,
    #[arg(long, default_value_t = 384)]
    pub height: u32,
}

#[derive(Args)]
pub struct BenchBakeArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    /// About this many CPs are sampled for the errors and times.
    #[arg(long, default_value_t = 2000)]
    pub sample: usize,
    /// Rays per CP of the reference.
    #[arg(long, default_value_t = 4096)]
    pub reference_rays: u32,
}

/// How the planner is asked, and what overrides it (shared by `plan` and `render`).
#[derive(Args)]
pub struct PlanArgs {
    /// Largest relative RMS error of the prefilter and shading-normal discretisation the plan
    /// may cost (against the converged method, measured on probes of the environment).
    #[arg(long, default_value_t = hairbake::plan::DEFAULT_TARGET_ERROR)]
    pub target_error: f64,
    /// K shading normals, overriding the plan (and the scene).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=256))]
    pub normals: Option<u32>,
    /// Prefilter face sizes DIFFUSE/SPECULAR, e.g. 16/32, overriding the plan (and the scene).
    #[arg(long, value_name = "D/S")]
    pub maps: Option<String>,
    /// Use the scene's settings as written (defaults where it has none): no planning.
    #[arg(long)]
    pub no_plan: bool,
    /// Do not calibrate the occlusion model against traced rays (the seed's model as it stands).
    #[arg(long)]
    pub no_calibrate: bool,
}

impl PlanArgs {
    /// Applies --normals and --maps to a scene as fixed settings.
    pub fn overrides(&self, scene: &mut scene::Scene) -> Result<()> {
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

    /// The planning the flags ask for (after `overrides` applied the fixed settings).
    pub fn planning(&self, reference: bool) -> hairbake::pipeline::Planning {
        if self.no_plan {
            return hairbake::pipeline::Planning::AsWritten;
        }
        let calibrate = !self.no_calibrate;
        hairbake::pipeline::Planning::Plan(hairbake::plan::Request { target_error: self.target_error, reference, calibrate, ..Default::default() })
    }
}

#[derive(Args)]
pub struct PlanCmdArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    #[command(flatten)]
    pub plan: PlanArgs,
    /// Plan for the reference renderer as well.
    #[arg(long)]
    pub reference: bool,
    /// Print the plan as JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Clone)]
pub struct SceneArgs {
    /// A scene JSON file, or the built-in `furry-torus`.
    #[arg(long, default_value = DEFAULT_SCENE)]
    pub scene: String,
    /// Override the strand count of a built-in groom (quick previews).
    #[arg(long)]
    pub strands: Option<u32>,
    /// Light with this lat-long .exr or .hdr file instead of the scene's environment.
    #[arg(long)]
    pub environment: Option<PathBuf>,
    /// The layer of --environment's OpenEXR file to read, where it has several (e.g.
    /// `View Layer.Combined`).
    #[arg(long, requires = "environment")]
    pub layer: Option<String>,
}

#[derive(Args)]
pub struct RenderArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    #[command(flatten)]
    pub plan: PlanArgs,
    /// Image width in pixels (overrides the scene).
    #[arg(long)]
    pub width: Option<u32>,
    /// Image height in pixels (overrides the scene).
    #[arg(long)]
    pub height: Option<u32>,
    /// Output prefix: writes PREFIX.exr and PREFIX.png (directories are created).
    #[arg(long, default_value = "out/frame")]
    pub out: PathBuf,
    /// Shade with the N_O and h_O of this bake file (made by `hairbake bake` for this scene)
    /// instead of computing them.
    #[arg(long, conflicts_with = "source")]
    pub bake: Option<PathBuf>,
    /// Where N_O and h_O come from when there is no --bake: skin (the nearest skin point, short
    /// hair), raytrace (ray-traced bent-normal volumetric occlusion, long hair) or auto (as
    /// planned; see the README for the rule).
    #[arg(long, value_parser = source_parser())]
    pub source: Option<Source>,
    /// Rays per control point when the source is ray tracing.
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..=65536))]
    pub rays: u32,
    /// Animate the skin with a built-in deformer: twist, bend or wave, optionally with an
    /// amplitude (radians for twist and bend, world units for wave), e.g. `twist:0.8`.
    #[arg(long, value_name = "NAME[:AMPLITUDE]")]
    pub animation: Option<String>,
    /// Render frames A to B inclusive of the animation, to PREFIX.NNNN.exr and .png.
    #[arg(long, value_name = "A..B")]
    pub frames: Option<String>,
    /// The frame whose N_O and h_O are computed and then rotated to every other frame
    /// (default: the rest pose). Not with --bake, which holds the rest pose.
    #[arg(long, conflicts_with = "bake")]
    pub bake_frame: Option<u32>,
    /// Render the reference instead: Monte Carlo integration of Kajiya-Kay against the full
    /// environment with visibility ray-traced through the hair and skin (slow; the measuring
    /// stick of `bench accuracy`).
    #[arg(long, conflicts_with_all = ["bake", "source", "frames", "bake_frame"])]
    pub reference: bool,
    /// Samples per shading point of --reference (three rays each).
    #[arg(long, default_value_t = 64, requires = "reference", value_parser = clap::value_parser!(u32).range(1..=65536))]
    pub samples: u32,
    /// Seed of --reference's random numbers (the image is a function of it).
    #[arg(long, default_value_t = 1, requires = "reference")]
    pub seed: u64,
}

/// Parses `A..B` (inclusive).
pub fn parse_frames(s: &str) -> Result<(u32, u32)> {
    let (a, b) = s.split_once("..").with_context(|| format!("--frames {s}: expected A..B, e.g. 0..23"))?;
    let a: u32 = a.trim().parse().with_context(|| format!("--frames {s}: {a:?} is not a frame number"))?;
    let b: u32 = b.trim().parse().with_context(|| format!("--frames {s}: {b:?} is not a frame number"))?;
    if b < a {
        bail!("--frames {s}: the range ends before it starts");
    }
    Ok((a, b))
}

/// Applies `--animation NAME[:AMPLITUDE]` to a description.
pub fn apply_animation(desc: &mut SceneDesc, arg: &str) -> Result<()> {
    let (name, amplitude) = match arg.split_once(':') {
        Some((n, a)) => (n, Some(a.parse::<f32>().with_context(|| format!("--animation {arg}: {a:?} is not an amplitude"))?)),
        None => (arg, None),
    };
    let Some(deformer) = Deformer::parse(name) else {
        bail!("--animation {arg}: unknown deformer {name:?} (twist, bend or wave)");
    };
    let mut d = match &desc.animation {
        Some(AnimationDesc::Deform(d)) => d.clone(),
        _ => DeformDesc::default(),
    };
    d.deformer = deformer;
    if deformer == Deformer::Wave && amplitude.is_none() && !matches!(&desc.animation, Some(AnimationDesc::Deform(_))) {
        d.amplitude = 0.05;
    }
    if let Some(a) = amplitude {
        d.amplitude = a;
    }
    desc.animation = Some(AnimationDesc::Deform(d));
    Ok(())
}


#[derive(Args)]
pub struct BakeArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Rays per control point for the ray-traced source.
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..=65536))]
    pub rays: u32,
    /// Where N_O and h_O come from.
    #[arg(long, value_parser = source_parser(), default_value = "auto")]
    pub source: Source,
    /// Longest distance a ray looks for hair, world units (default: no limit).
    #[arg(long)]
    pub ao_radius: Option<f32>,
    /// Trace every N-th control point of each strand (and its tip) and interpolate the rest.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub stride: u32,
    /// The bake file to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the bake as a USD layer (.usda): N_O and h_O as vertex primvars
    /// `hairbake:occlusionNormal` and `hairbake:occlusionHeight` over the scene's USD groom prim
    /// (or of a `/Hair` prim of the strands for any other groom), the calibration and the scene
    /// hash as its custom data.
    #[arg(long)]
    pub usd_out: Option<PathBuf>,
}

#[derive(Args)]
pub struct InspectArgs {
    /// A bake file.
    pub file: PathBuf,
    /// Print every control point as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct ExportArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    /// The .hair file to write.
    #[arg(long)]
    pub hair: PathBuf,
    /// Also write the skin mesh as OBJ.
    #[arg(long)]
    pub skin: Option<PathBuf>,
}

/// Loads the scene description and applies the command-line overrides, re-validating after.
pub fn scene_desc(a: &SceneArgs, width: Option<u32>, height: Option<u32>) -> Result<(SceneDesc, PathBuf)> {
    let (mut desc, base) = scene::load(&a.scene)?;
    if let Some(n) = a.strands {
        match &mut desc.hair {
            HairDesc::Groom(g) => g.strands = n,
            HairDesc::File(_) | HairDesc::Xgen(_) | HairDesc::Usd(_) => bail!("--strands applies to a built-in groom, but scene {} reads its hair from a file", a.scene),
        }
    }
    if let Some(env) = &a.environment {
        let path = std::path::absolute(env).with_context(|| format!("--environment {}", env.display()))?;
        desc.environment = EnvironmentDesc::File(EnvironmentFileDesc {
            path: path.to_string_lossy().into_owned(),
            intensity: 1.0,
            rotation_deg: 0.0,
            layer: a.layer.clone(),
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

/// A duration in seconds: finite, above 0 and at most a day.
/// A store location: file:///DIR (an absolute directory) or s3://BUCKET/PREFIX.
fn store_parser(text: &str) -> Result<hairbake::service::store::Location, String> {
    text.parse()
}

fn seconds_parser(text: &str) -> Result<f64, String> {
    let s: f64 = text.parse().map_err(|_| format!("{text:?} is not a number of seconds"))?;
    if s.is_finite() && s > 0.0 && s <= 86_400.0 { Ok(s) } else { Err(format!("{text}: must be above 0 and at most 86400 seconds")) }
}

/// A number of days: finite, at least 0 and at most 100 years.
fn days_parser(text: &str) -> Result<f64, String> {
    let d: f64 = text.parse().map_err(|_| format!("{text:?} is not a number of days"))?;
    if d.is_finite() && (0.0..=36_500.0).contains(&d) { Ok(d) } else { Err(format!("{text}: must be in [0, 36500] days")) }
}
