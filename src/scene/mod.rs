//! Scenes: the JSON description (`desc`), its validation, and the built scene the renderer
//! draws (meshes grown or read, environment loaded).
//!
//! Every error names the field path it is about (`hair.groom.strands: ...`). Validation checks
//! every limit before anything is allocated from a count in the description, and file paths are
//! resolved against the scene file's directory.

pub mod desc;

use crate::environment::prefilter;
use crate::environment::{LatLong, load as env_load, sky::Sky};
use crate::occlusion;
use crate::render::camera::Camera;
use crate::render::View;
use crate::shading::Material;
use crate::skin::Mesh;
use crate::strands::{Hair, cyhair, groom};
use desc::*;
use glam::Vec3;
use std::path::{Path, PathBuf};

/// The name of the built-in default scene.
pub const DEFAULT_SCENE: &str = "furry-torus";

/// Limits checked before allocation.
pub mod limits {
    pub const MAX_STRANDS: u32 = 2_000_000;
    pub const MAX_CPS_PER_STRAND: u32 = 256;
    pub const MAX_CONTROL_POINTS: u64 = 20_000_000;
    pub const MAX_IMAGE_SIDE: u32 = 16_384;
    pub const MAX_IMAGE_PIXELS: u64 = 64 * 1024 * 1024;
    pub const MAX_MESH_SEGMENTS: u32 = 4096;
    pub const MAX_SKY_HEIGHT: u32 = 4096;
    /// Cube map face sizes of the prefiltered maps.
    pub const MAX_DIFFUSE_MAP_SIZE: u32 = 64;
    pub const MAX_SPECULAR_MAP_SIZE: u32 = 128;
    /// Tessellated hair vertices (control points x tessellation).
    pub const MAX_HAIR_VERTICES: u64 = 60_000_000;
    /// Frames of an animation.
    pub const MAX_FRAMES: u32 = 100_000;
    /// Largest coordinate magnitude of skin and hair files.
    pub const MAX_COORDINATE: f32 = 1e6;
    pub const MAX_FILE_BYTES: u64 = 2 * 1024 * 1024 * 1024;
}

/// A problem with a scene, tied to the field it is about.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FieldError {
    /// Dotted path of the field, e.g. `hair.groom.strands` (empty for the whole document).
    pub path: String,
    pub message: String,
}

impl std::fmt::Display for FieldError {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        if self.path.is_empty() { write!(f, "{}", self.message) } else { write!(f, "{}: {}", self.path, self.message) }
    }
}

/// Everything wrong with a scene (at least one entry).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub struct SceneError {
    /// The scene's name or file.
    pub source_name: String,
    pub errors: Vec<FieldError>,
}

impl std::fmt::Display for SceneError {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "scene {}: ", self.source_name)?;
        for (i, e) in self.errors.iter().enumerate() {
            if i > 0 {
                write!(f, "; ")?;
            }
            write!(f, "{e}")?;
        }
        Ok(())
    }
}

fn error(source_name: &str, path: &str, message: impl Into<String>) -> SceneError {
    SceneError { source_name: source_name.into(), errors: vec![FieldError { path: path.into(), message: message.into() }] }
}

/// Parses a scene description from JSON text, naming the field of any type error.
pub fn parse(text: &str, source_name: &str) -> Result<SceneDesc, SceneError> {
    // A scene is one JSON object and nothing after it: serde's derived structs would also take
    // an array of their fields in order (`[]` as every default).
    if !text.trim_start().starts_with('{') {
        return Err(error(source_name, "", "a scene is a JSON object ({...})"));
    }
    let mut de = serde_json::Deserializer::from_str(text);
    let desc: SceneDesc = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let path = e.path().to_string();
        let path = if path == "." { String::new() } else { path };
        error(source_name, &path, e.into_inner().to_string())
    })?;
    de.end().map_err(|e| error(source_name, "", format!("text after the scene's object: {e}")))?;
    validate(&desc).map_err(|errors| SceneError { source_name: source_name.into(), errors })?;
    Ok(desc)
}

/// Resolves a scene argument: the built-in name, or a JSON file. Returns the description and the
/// directory its file paths are relative to.
pub fn load(arg: &str) -> Result<(SceneDesc, PathBuf), SceneError> {
    if arg == DEFAULT_SCENE {
        return Ok((SceneDesc::default(), PathBuf::from(".")));
    }
    let path = Path::new(arg);
    let text = read_limited(path, arg).map_err(|m| error(arg, "", m))?;
    let text = String::from_utf8(text).map_err(|_| error(arg, "", "not UTF-8 text"))?;
    let desc = parse(&text, arg)?;
    let base = path.parent().map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from("."));
    Ok((desc, base))
}

/// The bytes of `path` (at most `MAX_FILE_BYTES`), errors naming it `written` (the path as the
/// scene wrote it, which the writer can fix, and which shows no directory of a server's own).
fn read_limited(path: &Path, written: &str) -> Result<Vec<u8>, String> {
    crate::fsutil::read_limited(path, limits::MAX_FILE_BYTES).map_err(|e| format!("cannot read {written}: {e}"))
}

struct Checker {
    errors: Vec<FieldError>,
}

impl Checker {
    fn fail(&mut self, path: &str, message: String) {
        self.errors.push(FieldError { path: path.into(), message });
    }
    fn range(&mut self, path: &str, v: f32, lo: f32, hi: f32) {
        if !(v >= lo && v <= hi) {
            self.fail(path, format!("must be in [{lo}, {hi}], got {v}"));
        }
    }
    fn positive(&mut self, path: &str, v: f32, hi: f32) {
        if !(v > 0.0 && v <= hi) {
            self.fail(path, format!("must be in (0, {hi}], got {v}"));
        }
    }
    fn count(&mut self, path: &str, v: u32, lo: u32, hi: u32) {
        if !(lo..=hi).contains(&v) {
            self.fail(path, format!("must be in [{lo}, {hi}], got {v}"));
        }
    }
    fn colour(&mut self, path: &str, c: [f32; 3], hi: f32) {
        if !c.iter().all(|v| *v >= 0.0 && *v <= hi) {
            self.fail(path, format!("each component must be in [0, {hi}], got {c:?}"));
        }
    }
    fn finite(&mut self, path: &str, v: [f32; 3]) {
        if !v.iter().all(|c| c.is_finite() && c.abs() <= 1e6) {
            self.fail(path, format!("must be finite with |component| <= 1e6, got {v:?}"));
        }
    }
    fn file(&mut self, path: &str, p: &str) {
        if p.is_empty() {
            self.fail(path, "must not be empty".into());
        }
    }
}

/// Checks every range of a description; returns all problems found.
pub fn validate(d: &SceneDesc) -> Result<(), Vec<FieldError>> {
    let mut c = Checker { errors: Vec::new() };
    match &d.skin {
        SkinDesc::Torus(t) => {
            c.positive("skin.torus.major_radius", t.major_radius, 1e4);
            c.positive("skin.torus.minor_radius", t.minor_radius, 1e4);
            if t.minor_radius > t.major_radius {
                c.fail("skin.torus.minor_radius", format!("must not exceed major_radius ({}), got {}", t.major_radius, t.minor_radius));
            }
            c.count("skin.torus.segments_u", t.segments_u, 3, limits::MAX_MESH_SEGMENTS);
            c.count("skin.torus.segments_v", t.segments_v, 3, limits::MAX_MESH_SEGMENTS);
        }
        SkinDesc::Obj(f) => c.file("skin.obj.path", &f.path),
        SkinDesc::Usd(u) => c.file("skin.usd.path", &u.path),
    }
    match &d.hair {
        HairDesc::Groom(g) => {
            c.count("hair.groom.strands", g.strands, 0, limits::MAX_STRANDS);
            c.count("hair.groom.cps_per_strand", g.cps_per_strand, 2, limits::MAX_CPS_PER_STRAND);
            if u64::from(g.strands) * u64::from(g.cps_per_strand) > limits::MAX_CONTROL_POINTS {
                c.fail("hair.groom", format!("strands x cps_per_strand must be at most {}", limits::MAX_CONTROL_POINTS));
            }
            c.positive("hair.groom.length", g.length, 1e3);
            c.range("hair.groom.length_variation", g.length_variation, 0.0, 0.95);
            c.range("hair.groom.tilt_deg", g.tilt_deg, 0.0, 90.0);
            c.finite("hair.groom.comb", g.comb);
            c.range("hair.groom.gravity", g.gravity, 0.0, 1e3);
            c.range("hair.groom.curl_radius", g.curl_radius, 0.0, 1.0);
            c.range("hair.groom.curl_turns", g.curl_turns, 0.0, 100.0);
            c.positive("hair.groom.root_width", g.root_width, 1e2);
            c.range("hair.groom.tip_width", g.tip_width, 0.0, 1e2);
        }
        HairDesc::File(f) => {
            c.file("hair.file.path", &f.path);
            c.positive("hair.file.width", f.width, 1e2);
        }
        HairDesc::Usd(u) => {
            c.file("hair.usd.path", &u.path);
            c.positive("hair.usd.width", u.width, 1e2);
        }
        HairDesc::Xgen(x) => {
            c.file("hair.xgen.path", &x.path);
            if let Some(w) = x.width {
                c.positive("hair.xgen.width", w, 1e2);
            }
        }
    }
    match &d.environment {
        EnvironmentDesc::Sky(s) => {
            c.colour("environment.sky.zenith", s.zenith, 1e6);
            c.colour("environment.sky.horizon", s.horizon, 1e6);
            c.colour("environment.sky.ground", s.ground, 1e6);
            c.colour("environment.sky.sun_radiance", s.sun_radiance, 1e9);
            c.range("environment.sky.sun_elevation_deg", s.sun_elevation_deg, -90.0, 90.0);
            c.range("environment.sky.sun_azimuth_deg", s.sun_azimuth_deg, -360.0, 360.0);
            c.range("environment.sky.sun_radius_deg", s.sun_radius_deg, 0.0, 45.0);
            c.count("environment.sky.height", s.height, 8, limits::MAX_SKY_HEIGHT);
        }
        EnvironmentDesc::File(f) => {
            c.file("environment.file.path", &f.path);
            c.range("environment.file.intensity", f.intensity, 0.0, 1e9);
            c.range("environment.file.rotation_deg", f.rotation_deg, -3600.0, 3600.0);
        }
    }
    let cam = &d.camera;
    c.finite("camera.eye", cam.eye);
    c.finite("camera.target", cam.target);
    c.finite("camera.up", cam.up);
    let view = Vec3::from(cam.target) - Vec3::from(cam.eye);
    if !(view.length() > 1e-6) {
        c.fail("camera.target", "must differ from camera.eye".into());
    } else if !(view.normalize().cross(Vec3::from(cam.up).normalize_or_zero()).length() > 1e-4) {
        c.fail("camera.up", "must not be zero or parallel to the viewing direction".into());
    }
    c.range("camera.fov_deg", cam.fov_deg, 0.1, 179.0);
    let img = &d.image;
    c.count("image.width", img.width, 1, limits::MAX_IMAGE_SIDE);
    c.count("image.height", img.height, 1, limits::MAX_IMAGE_SIDE);
    if u64::from(img.width) * u64::from(img.height) > limits::MAX_IMAGE_PIXELS {
        c.fail("image", format!("width x height must be at most {} pixels", limits::MAX_IMAGE_PIXELS));
    }
    c.range("image.exposure", img.exposure, -30.0, 30.0);
    c.count("image.tessellation", img.tessellation, 1, 16);
    let o = &d.occlusion;
    c.range("occlusion.rho", o.rho, 0.0, 1e6);
    if !(o.inner_radius >= 0.0 && o.inner_radius < 1.0) {
        c.fail("occlusion.inner_radius", format!("must be in [0, 1), got {}", o.inner_radius));
    }
    if let Some(t) = o.layer_thickness {
        c.positive("occlusion.layer_thickness", t, 1e4);
    }
    let s = &d.shading;
    c.colour("shading.diffuse", s.diffuse, 1.0);
    c.colour("shading.specular", s.specular, 1.0);
    c.colour("shading.skin", s.skin, 1.0);
    c.range("shading.specular_exponent", s.specular_exponent, 1.0, 10_000.0);
    if let Some(k) = s.normals {
        c.count("shading.normals", k, 1, 256);
    }
    c.positive("shading.opacity", s.opacity, 1.0);
    match &d.animation {
        None => {}
        Some(AnimationDesc::Deform(a)) => {
            c.range("animation.deform.amplitude", a.amplitude, -100.0, 100.0);
            c.count("animation.deform.frames", a.frames, 1, limits::MAX_FRAMES);
        }
        Some(AnimationDesc::ObjSequence(q)) => {
            if q.paths.is_empty() || q.paths.len() > limits::MAX_FRAMES as usize {
                c.fail("animation.obj_sequence.paths", format!("must list 1 to {} files, got {}", limits::MAX_FRAMES, q.paths.len()));
            }
            if !matches!(d.skin, SkinDesc::Obj(_)) {
                c.fail("animation.obj_sequence", "animates an OBJ skin; this scene's skin is not one".into());
            }
        }
    }
    if let Some(n) = s.diffuse_map_size {
        c.count("shading.diffuse_map_size", n, 2, limits::MAX_DIFFUSE_MAP_SIZE);
    }
    if let Some(n) = s.specular_map_size {
        c.count("shading.specular_map_size", n, 2, limits::MAX_SPECULAR_MAP_SIZE);
    }
    if let HairDesc::Groom(g) = &d.hair {
        let vertices = u64::from(g.strands) * u64::from(g.cps_per_strand) * u64::from(img.tessellation);
        if vertices > limits::MAX_HAIR_VERTICES {
            c.fail("image.tessellation", format!("strands x cps_per_strand x tessellation must be at most {}, got {vertices}", limits::MAX_HAIR_VERTICES));
        }
    }
    if c.errors.is_empty() { Ok(()) } else { Err(c.errors) }
}

/// K and the prefilter sizes of a scene that leaves them to the planner, until it plans.
pub const DEFAULT_NORMALS: u32 = 8;
pub const DEFAULT_MAP_SIZES: (u32, u32) = (16, 32);

/// Which of the planner's settings the scene fixes itself.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Fixed {
    pub normals: bool,
    pub maps: bool,
}

/// A built scene: everything the renderer and the bake need, in memory.
#[derive(Clone, Debug)]
pub struct Scene {
    pub skin: Mesh,
    pub hair: Hair,
    pub hair_opacity: f32,
    pub environment: LatLong,
    /// Camera, image size, tessellation and background.
    pub view: View,
    /// Exposure of the PNG preview, stops.
    pub exposure: f32,
    pub occlusion: occlusion::Params,
    pub layer_thickness: Option<f32>,
    pub material: Material,
    pub skin_colour: Vec3,
    pub prefilter: prefilter::Params,
    /// blake3 of the bake's inputs: the skin, hair and occlusion sections and the files they
    /// name (`proto/bake-format.md`). A bake made for another value does not fit this scene.
    pub bake_hash: [u8; 32],
    /// How the skin moves, if the scene is animated.
    pub motion: Option<crate::skin::deform::SkinMotion>,
    /// Settings the scene fixes (the planner leaves them as they are).
    pub fixed: Fixed,
    /// Whether the environment's bright regions are shadowed lights (`auto`: planned;
    /// `light_regions`: which).
    pub lights: LightsDesc,
    /// How their shadows through the strands are found (`auto`: planned).
    pub shadows: crate::scene::desc::ShadowsDesc,
    /// Which regions are lights when lights are on: the compact ones unless a plan says more
    /// (`plan::lights`: broad regions as well where the light near the fur's horizon calls for
    /// them).
    pub light_regions: crate::environment::lights::Regions,
    /// What the build left out of the files it read.
    pub dropped: Dropped,
}

/// Input a scene build leaves out, as it changes nothing drawn: strands without length
/// (`Hair::with_length`) and skin faces that name a vertex twice or repeat another
/// (`skin::obj::parse_counted`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Dropped {
    pub strands: usize,
    pub faces: usize,
}

impl Scene {
    /// One line for people: strands, control points, skin triangles, environment and image sizes.
    pub fn describe(&self) -> String {
        let mut line = format!(
            "{} strands, {} control points, skin {} triangles, environment {}x{}, image {}x{}",
            self.hair.n_strands(),
            self.hair.n_points(),
            self.skin.triangles.len(),
            self.environment.width,
            self.environment.height,
            self.view.width,
            self.view.height
        );
        if self.dropped.strands > 0 {
            line += &format!("; left out {} strands without length", self.dropped.strands);
        }
        if self.dropped.faces > 0 {
            line += &format!("; left out {} skin faces naming a vertex twice or repeating another", self.dropped.faces);
        }
        line
    }
}

fn resolve(base: &Path, p: &str) -> PathBuf {
    base.join(p)
}

/// Builds a validated description: grows or reads the hair, builds or reads the skin, loads or
/// draws the environment. `base` is the directory relative paths start from.
pub fn build(d: &SceneDesc, base: &Path, source_name: &str) -> Result<Scene, SceneError> {
    validate(d).map_err(|errors| SceneError { source_name: source_name.into(), errors })?;
    let fail = |path: &str, m: String| error(source_name, path, m);
    let mut hasher = blake3::Hasher::new();
    hasher.update(b"hairbake bake inputs v1\n");
    for part in [
        serde_json::to_vec(&d.skin).expect("serialises"),
        serde_json::to_vec(&d.hair).expect("serialises"),
        serde_json::to_vec(&d.occlusion).expect("serialises"),
    ] {
        hasher.update(&part);
        hasher.update(b"\n");
    }
    let mut hash_file = |bytes: &[u8]| {
        hasher.update(&(bytes.len() as u64).to_le_bytes());
        hasher.update(bytes);
    };
    let mut dropped = Dropped::default();
    let skin = match &d.skin {
        SkinDesc::Torus(t) => Mesh::torus(t.major_radius, t.minor_radius, t.segments_u, t.segments_v),
        SkinDesc::Obj(f) => {
            let path = resolve(base, &f.path);
            let bytes = read_limited(&path, &f.path).map_err(|m| fail("skin.obj.path", m))?;
            hash_file(&bytes);
            let (mesh, faces) = crate::skin::obj::parse_counted(&bytes).map_err(|e| fail("skin.obj.path", format!("{}: {e}", f.path)))?;
            dropped.faces = faces;
            if let Some(i) = mesh.positions.iter().position(|p| p.abs().max_element() > limits::MAX_COORDINATE) {
                return Err(fail("skin.obj.path", format!("{}: vertex {i} is farther than {:e} from the origin", f.path, limits::MAX_COORDINATE)));
            }
            mesh
        }
        SkinDesc::Usd(u) => {
            let path = resolve(base, &u.path);
            let bytes = read_limited(&path, &u.path).map_err(|m| fail("skin.usd.path", m))?;
            hash_file(&bytes);
            let mesh = crate::usd::read_mesh(&path, &u.path, &u.prim, None).map_err(|e| fail("skin.usd", e.to_string()))?;
            if let Some(i) = mesh.positions.iter().position(|p| p.abs().max_element() > limits::MAX_COORDINATE) {
                return Err(fail("skin.usd", format!("{}: {}: point {i} is farther than {:e} from the origin", u.path, u.prim, limits::MAX_COORDINATE)));
            }
            mesh
        }
    };
    let hair = match &d.hair {
        HairDesc::Groom(g) => groom::grow(&skin, &groom_params(g)),
        HairDesc::File(f) => {
            let path = resolve(base, &f.path);
            let bytes = read_limited(&path, &f.path).map_err(|m| fail("hair.file.path", m))?;
            hash_file(&bytes);
            let max_points = (limits::MAX_CONTROL_POINTS).min(limits::MAX_HAIR_VERTICES / u64::from(d.image.tessellation));
            let file = cyhair::parse(&bytes, f.width, max_points).map_err(|e| fail("hair.file.path", format!("{}: {e}", f.path)))?;
            if let Some(i) = file.hair.points.iter().position(|p| p.abs().max_element() > limits::MAX_COORDINATE) {
                return Err(fail("hair.file.path", format!("{}: point {i} is farther than {:e} from the origin", f.path, limits::MAX_COORDINATE)));
            }
            if let Some(i) = file.hair.widths.iter().position(|&w| w > limits::MAX_COORDINATE) {
                return Err(fail("hair.file.path", format!("{}: thickness of point {i} exceeds {:e}", f.path, limits::MAX_COORDINATE)));
            }
            file.hair
        }
        HairDesc::Usd(u) => {
            let path = resolve(base, &u.path);
            let bytes = read_limited(&path, &u.path).map_err(|m| fail("hair.usd.path", m))?;
            hash_file(&bytes);
            let max_points = (limits::MAX_CONTROL_POINTS).min(limits::MAX_HAIR_VERTICES / u64::from(d.image.tessellation));
            let hair = crate::usd::read_curves(&path, &u.path, &u.prim, None, u.width, max_points).map_err(|e| fail("hair.usd", e.to_string()))?;
            if let Some(i) = hair.points.iter().position(|p| p.abs().max_element() > limits::MAX_COORDINATE) {
                return Err(fail("hair.usd", format!("{}: {}: point {i} is farther than {:e} from the origin", u.path, u.prim, limits::MAX_COORDINATE)));
            }
            if let Some(i) = hair.widths.iter().position(|&w| w > limits::MAX_COORDINATE) {
                return Err(fail("hair.usd", format!("{}: {}: the width of point {i} exceeds {:e}", u.path, u.prim, limits::MAX_COORDINATE)));
            }
            hair
        }
        HairDesc::Xgen(x) => {
            let path = resolve(base, &x.path);
            let bytes = read_limited(&path, &x.path).map_err(|m| fail("hair.xgen.path", m))?;
            hash_file(&bytes);
            let max_points = (limits::MAX_CONTROL_POINTS).min(limits::MAX_HAIR_VERTICES / u64::from(d.image.tessellation));
            let mut file = crate::strands::xgen::parse(&bytes, max_points).map_err(|e| fail("hair.xgen.path", format!("{}: {e}", x.path)))?;
            if let Some(w) = x.width {
                file.hair.widths.iter_mut().for_each(|v| *v = w);
            }
            if let Some(i) = file.hair.points.iter().position(|p| p.abs().max_element() > limits::MAX_COORDINATE) {
                return Err(fail("hair.xgen.path", format!("{}: CV {i} is farther than {:e} from the origin", x.path, limits::MAX_COORDINATE)));
            }
            if let Some(i) = file.hair.widths.iter().position(|&w| w > limits::MAX_COORDINATE) {
                return Err(fail("hair.xgen.path", format!("{}: the width of CV {i} exceeds {:e}", x.path, limits::MAX_COORDINATE)));
            }
            file.hair
        }
    };
    let (hair, no_length) = hair.with_length();
    dropped.strands = no_length;
    let bake_hash = *hasher.finalize().as_bytes();
    let motion = match &d.animation {
        // A USD skin whose points are time-sampled plays them, one frame per sample.
        None => match &d.skin {
            SkinDesc::Usd(u) => {
                let path = resolve(base, &u.path);
                let times = crate::usd::frames(&path, &u.path, &u.prim).map_err(|e| fail("skin.usd", e.to_string()))?;
                if times.len() > limits::MAX_FRAMES as usize {
                    return Err(fail("skin.usd", format!("{}: {}: {} time samples, more than {} frames", u.path, u.prim, times.len(), limits::MAX_FRAMES)));
                }
                if times.len() < 2 {
                    None
                } else {
                    let mut frames = Vec::with_capacity(times.len());
                    for &t in &times {
                        let mesh = crate::usd::read_mesh(&path, &u.path, &u.prim, Some(t)).map_err(|e| fail("skin.usd", e.to_string()))?;
                        if mesh.positions.len() != skin.positions.len() || mesh.triangles != skin.triangles {
                            return Err(fail("skin.usd", format!("{}: {}: at time {t} the mesh has {} points and {} triangles, at rest {} and {}: a sequence must keep the skin's topology", u.path, u.prim, mesh.positions.len(), mesh.triangles.len(), skin.positions.len(), skin.triangles.len())));
                        }
                        frames.push(mesh);
                    }
                    Some(crate::skin::deform::SkinMotion::Sequence(frames))
                }
            }
            _ => None,
        },
        Some(AnimationDesc::Deform(a)) => Some(crate::skin::deform::SkinMotion::Deform {
            deformer: a.deformer,
            amplitude: a.amplitude,
            frames: a.frames,
        }),
        Some(AnimationDesc::ObjSequence(q)) => {
            let mut frames = Vec::with_capacity(q.paths.len());
            for (k, p) in q.paths.iter().enumerate() {
                let field = format!("animation.obj_sequence.paths[{k}]");
                let path = resolve(base, p);
                let bytes = read_limited(&path, p).map_err(|m| fail(&field, m))?;
                let mesh = crate::skin::obj::parse(&bytes).map_err(|e| fail(&field, format!("{}: {e}", p)))?;
                if mesh.positions.len() != skin.positions.len() || mesh.triangles != skin.triangles {
                    let counts = (mesh.positions.len(), mesh.triangles.len());
                    // With the same counts, the first face that differs; else the counts.
                    let what = match mesh.triangles.iter().zip(&skin.triangles).position(|(a, b)| a != b) {
                        Some(t) if counts == (skin.positions.len(), skin.triangles.len()) => {
                            format!(": face {t} joins vertices {:?}, the skin's face {t} {:?}", mesh.triangles[t].map(|v| v + 1), skin.triangles[t].map(|v| v + 1))
                        }
                        _ => format!(" has {} vertices and {} faces, the skin {} and {}", counts.0, counts.1, skin.positions.len(), skin.triangles.len()),
                    };
                    return Err(fail(&field, format!("frame file {p}{what}: a sequence must keep the skin's topology")));
                }
                frames.push(mesh);
            }
            Some(crate::skin::deform::SkinMotion::Sequence(frames))
        }
    };
    let environment = match &d.environment {
        EnvironmentDesc::Sky(s) => sky(s).render(2 * s.height as usize, s.height as usize),
        EnvironmentDesc::File(f) => {
            let path = resolve(base, &f.path);
            let mut env = env_load::load_layer(&path, &f.path, f.layer.as_deref()).map_err(|e| {
                let field = match e {
                    env_load::EnvironmentError::AmbiguousLayer { .. } | env_load::EnvironmentError::UnknownLayer { .. } | env_load::EnvironmentError::LayerOfHdr { .. } => "environment.file.layer",
                    _ => "environment.file.path",
                };
                fail(field, e.to_string())
            })?;
            for t in &mut env.texels {
                *t *= f.intensity;
            }
            if env.texels.iter().any(|t| t.max_element() > env_load::MAX_RADIANCE) {
                return Err(fail("environment.file.intensity", format!("scales radiance beyond {:e}", env_load::MAX_RADIANCE)));
            }
            env.rotation = f.rotation_deg.to_radians();
            env
        }
    };
    let s = &d.shading;
    Ok(Scene {
        skin,
        hair,
        hair_opacity: s.opacity,
        environment,
        view: View {
            camera: Camera {
                eye: d.camera.eye.into(),
                target: d.camera.target.into(),
                up: d.camera.up.into(),
                fov_y: d.camera.fov_deg.to_radians(),
            },
            width: d.image.width as usize,
            height: d.image.height as usize,
            tessellation: d.image.tessellation,
            background: d.image.background,
        },
        exposure: d.image.exposure,
        occlusion: occlusion::Params { rho: d.occlusion.rho, inner_radius: d.occlusion.inner_radius },
        layer_thickness: d.occlusion.layer_thickness,
        material: Material { diffuse: s.diffuse.into(), specular: s.specular.into(), normals: s.normals.unwrap_or(DEFAULT_NORMALS) },
        skin_colour: s.skin.into(),
        prefilter: prefilter::Params {
            diffuse_size: s.diffuse_map_size.unwrap_or(DEFAULT_MAP_SIZES.0) as usize,
            specular_size: s.specular_map_size.unwrap_or(DEFAULT_MAP_SIZES.1) as usize,
            exponent: s.specular_exponent,
        },
        fixed: Fixed { normals: s.normals.is_some(), maps: s.diffuse_map_size.is_some() || s.specular_map_size.is_some() },
        lights: s.lights,
        shadows: s.shadows,
        light_regions: crate::environment::lights::Regions::COMPACT,
        bake_hash,
        motion,
        dropped,
    })
}

/// The groom parameters of a description.
pub fn groom_params(g: &GroomDesc) -> groom::GroomParams {
    groom::GroomParams {
        strands: g.strands,
        cps_per_strand: g.cps_per_strand,
        length: g.length,
        length_variation: g.length_variation,
        tilt: g.tilt_deg.to_radians(),
        comb: g.comb.into(),
        gravity: g.gravity,
        curl_radius: g.curl_radius,
        curl_turns: g.curl_turns,
        root_width: g.root_width,
        tip_width: g.tip_width,
        seed: g.seed,
    }
}

/// The sky of a description.
pub fn sky(s: &SkyDesc) -> Sky {
    let (el, az) = (s.sun_elevation_deg.to_radians(), s.sun_azimuth_deg.to_radians());
    Sky {
        zenith: s.zenith.into(),
        horizon: s.horizon.into(),
        ground: s.ground.into(),
        sun_direction: Vec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()),
        sun_radius: s.sun_radius_deg.to_radians(),
        sun_radiance: s.sun_radiance.into(),
    }
}

/// The JSON Schema of scene files, as committed in `proto/scene.schema.json`.
pub fn schema_json() -> String {
    let schema = schemars::schema_for!(SceneDesc);
    serde_json::to_string_pretty(&schema).expect("schema serialises") + "\n"
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_document_is_the_default_scene() {
        assert_eq!(parse("{}", "t").unwrap(), SceneDesc::default());
    }

    #[test]
    fn errors_name_the_field_path() {
        let e = parse(r#"{"hair": {"groom": {"strands": "many"}}}"#, "t").unwrap_err();
        assert_eq!(e.errors[0].path, "hair.groom.strands");
        assert!(e.to_string().contains("invalid type"), "{e}");
        let e = parse(r#"{"hair": {"groom": {"stands": 5}}}"#, "t").unwrap_err();
        assert_eq!(e.errors[0].path, "hair.groom.stands");
        assert!(e.errors[0].message.contains("unknown field `stands`"), "{e}");
        let e = parse(r#"{"shading": {"normals": 0, "opacity": 2}}"#, "t").unwrap_err();
        let paths: Vec<&str> = e.errors.iter().map(|e| e.path.as_str()).collect();
        assert_eq!(paths, vec!["shading.normals", "shading.opacity"]);
        let e = parse(r#"{"camera": {"eye": [0, 0, 1], "target": [0, 0, 0]}}"#, "t").unwrap_err();
        assert_eq!(e.errors[0].path, "camera.up");
        let e = parse(r#"{"occlusion": {"rho": -1}}"#, "t").unwrap_err();
        assert_eq!(e.to_string(), "scene t: occlusion.rho: must be in [0, 1000000], got -1");
        let e = parse(r#"{"hair": {"groom": {"strands": 2000000, "cps_per_strand": 256}}}"#, "t").unwrap_err();
        assert_eq!(e.errors[0].path, "hair.groom");
        let e = parse(r#"{"camera": {"fov_deg": 1e-40}}"#, "t").unwrap_err();
        assert_eq!(e.errors[0].path, "camera.fov_deg");
        let e = parse(r#"{"image": {"tessellation": 16}, "hair": {"groom": {"strands": 2000000, "cps_per_strand": 10}}}"#, "t").unwrap_err();
        assert_eq!(e.errors[0].path, "image.tessellation");
        let e = parse(r#"{"image": {"width": 5"#, "t").unwrap_err();
        assert!(e.to_string().contains("EOF while parsing"), "{e}");
        // One object and nothing else: not an array of fields, not text after the object.
        for text in ["[]", r#"[{"torus": {}}]"#, "  7", ""] {
            let e = parse(text, "t").unwrap_err();
            assert!(e.to_string().contains("a scene is a JSON object"), "{text:?}: {e}");
        }
        for text in ["{} garbage", r#"{"camera": {}}xyz"#, "{}{}"] {
            let e = parse(text, "t").unwrap_err();
            assert!(e.to_string().contains("text after the scene's object"), "{text:?}: {e}");
        }
        assert!(parse("  {}\n\n", "t").is_ok());
    }

    #[test]
    fn missing_files_name_the_field() {
        let d = parse(r#"{"environment": {"file": {"path": "nope.hdr"}}}"#, "t").unwrap();
        let e = build(&d, Path::new("/nonexistent"), "t").unwrap_err();
        assert_eq!(e.errors[0].path, "environment.file.path");
        assert!(e.errors[0].message.contains("nope.hdr"), "{e}");
        let d = parse(r#"{"hair": {"file": {"path": "x.hair"}}, "skin": {"obj": {"path": "y.obj"}}}"#, "t").unwrap();
        let e = build(&d, Path::new("/nonexistent"), "t").unwrap_err();
        assert_eq!(e.errors[0].path, "skin.obj.path");
    }

    #[test]
    fn committed_schema_matches_the_types() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("proto/scene.schema.json");
        let committed = std::fs::read_to_string(&path).expect("proto/scene.schema.json exists");
        assert!(committed == schema_json(), "proto/scene.schema.json is stale: run `cargo run -- schema > proto/scene.schema.json`");
    }
}
