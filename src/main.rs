//! The `hairbake` command line: arguments are parsed into the scene description and options,
//! then the library does the work; this file only prints, draws progress bars and writes files.

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use hairbake::render::{Stage, output};
use hairbake::scene::{self, DEFAULT_SCENE, desc::*};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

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
    /// Write the scene's groom as a Cem Yuksel .hair file (and its skin as OBJ).
    Export(ExportArgs),
    /// Print the JSON Schema of scene files (the content of proto/scene.schema.json).
    Schema,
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
    /// Image width in pixels (overrides the scene).
    #[arg(long)]
    width: Option<u32>,
    /// Image height in pixels (overrides the scene).
    #[arg(long)]
    height: Option<u32>,
    /// Output prefix: writes PREFIX.exr and PREFIX.png (directories are created).
    #[arg(long, default_value = "out/frame")]
    out: PathBuf,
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
    match cli.command {
        Command::Render(a) => render(a),
        Command::Export(a) => export(a),
        Command::Schema => {
            use std::io::Write;
            let _ = std::io::stdout().write_all(scene::schema_json().as_bytes());
            Ok(())
        }
    }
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
    let (desc, base) = scene_desc(&a.scene, a.width, a.height)?;
    let t = Instant::now();
    let scene = scene::build(&desc, &base, &a.scene.scene)?;
    let build = t.elapsed();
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
    let (frame, timings) = hairbake::pipeline::frame(&scene, &progress);
    shade_bar.finish_and_clear();
    raster_bar.finish_and_clear();

    let t = Instant::now();
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let exr = with_extension(&a.out, "exr");
    let png = with_extension(&a.out, "png");
    output::write_exr(&frame, &exr)?;
    output::write_png(&frame, &png, scene.exposure)?;
    let write = t.elapsed();
    let r = &timings.render;
    say!("wrote {} and {}", exr.display(), png.display());
    say!("  scene build (groom, skin, environment) {}", ms(build));
    say!("  skin BVH build                         {}", ms(timings.skin_bvh));
    say!("  N_O, h_O from the skin                 {}", ms(timings.skin_source));
    say!("  environment prefilter                  {}", ms(timings.prefilter));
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
