//! The scene description: the serde (JSON) types of a scene file, with their defaults. Every
//! field is optional; `{}` is the built-in `furry-torus`. Unknown fields are errors.
//! `proto/scene.schema.json` is generated from these types (`hairbake schema`), and a test keeps
//! the two in step.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

pub use crate::render::Background;
pub use crate::skin::deform::Deformer;

/// A whole scene.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SceneDesc {
    pub skin: SkinDesc,
    pub hair: HairDesc,
    pub environment: EnvironmentDesc,
    pub camera: CameraDesc,
    pub image: ImageDesc,
    pub occlusion: OcclusionDesc,
    pub shading: ShadingDesc,
    /// How the skin moves over the shot (none: a still).
    pub animation: Option<AnimationDesc>,
}

/// Skin animation: a built-in deformer of the skin, or one OBJ per frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum AnimationDesc {
    Deform(DeformDesc),
    /// One OBJ per frame, each with the skin's vertex count and face list.
    ObjSequence(ObjSequenceDesc),
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct DeformDesc {
    pub deformer: Deformer,
    /// Radians for twist and bend, world units for wave.
    pub amplitude: f32,
    /// Frames in the shot (0 to frames - 1).
    pub frames: u32,
}

impl Default for DeformDesc {
    fn default() -> Self {
        DeformDesc { deformer: Deformer::Twist, amplitude: 0.5, frames: 24 }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ObjSequenceDesc {
    /// Frame files in order, relative to the scene file.
    pub paths: Vec<String>,
}

/// The skin under the hair.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum SkinDesc {
    /// The built-in torus around z.
    Torus(TorusDesc),
    /// A triangle mesh from an OBJ file.
    Obj(FileRef),
    /// A `Mesh` prim of a USD file (`.usda`, `.usdc`, `.usdz`); time-sampled points play as a
    /// sequence, one frame per sample.
    Usd(UsdPrimRef),
}

impl Default for SkinDesc {
    fn default() -> Self {
        SkinDesc::Torus(TorusDesc::default())
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct TorusDesc {
    /// Distance from the centre to the middle of the tube, world units.
    pub major_radius: f32,
    /// Radius of the tube, world units.
    pub minor_radius: f32,
    /// Mesh segments around z.
    pub segments_u: u32,
    /// Mesh segments around the tube.
    pub segments_v: u32,
}

impl Default for TorusDesc {
    fn default() -> Self {
        TorusDesc { major_radius: 1.0, minor_radius: 0.35, segments_u: 256, segments_v: 96 }
    }
}

/// A prim of a USD file, the file relative to the scene file's directory.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct UsdPrimRef {
    pub path: String,
    /// The prim's absolute path, e.g. `/Groom/Skin`.
    pub prim: String,
}

/// A `BasisCurves` prim of a USD file as the hair.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct UsdCurvesDesc {
    pub path: String,
    /// The prim's absolute path, e.g. `/Groom/Fur`.
    pub prim: String,
    /// Width for curves without widths, world units.
    #[serde(default = "default_file_width")]
    pub width: f32,
}

/// A file, relative to the scene file's directory.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FileRef {
    pub path: String,
}

/// The hair.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum HairDesc {
    /// The built-in groom, grown on the skin.
    Groom(GroomDesc),
    /// A Cem Yuksel `.hair` file.
    File(HairFileDesc),
    /// A Maya XGen BakedGroom Spline cache (`.xpd`).
    Xgen(XgenDesc),
    /// A `BasisCurves` prim of a USD file (`.usda`, `.usdc`, `.usdz`).
    Usd(UsdCurvesDesc),
}

impl Default for HairDesc {
    fn default() -> Self {
        HairDesc::Groom(GroomDesc::default())
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct GroomDesc {
    /// Number of strands.
    pub strands: u32,
    /// Control points per strand (>= 2).
    pub cps_per_strand: u32,
    /// Mean strand length, world units.
    pub length: f32,
    /// Relative spread of lengths: uniform in [1 - v, 1 + v].
    pub length_variation: f32,
    /// Angle of the root direction from the skin normal, degrees.
    pub tilt_deg: f32,
    /// Comb direction, projected on the skin at each root.
    pub comb: [f32; 3],
    /// Downward bending per unit length.
    pub gravity: f32,
    /// Curl radius as a fraction of the strand length.
    pub curl_radius: f32,
    /// Curl turns along a strand.
    pub curl_turns: f32,
    /// Strand width at the root, world units.
    pub root_width: f32,
    /// Strand width at the tip, world units.
    pub tip_width: f32,
    /// Seed of every random choice.
    pub seed: u64,
}

impl Default for GroomDesc {
    fn default() -> Self {
        GroomDesc {
            strands: 60_000,
            cps_per_strand: 10,
            length: 0.16,
            length_variation: 0.3,
            tilt_deg: 45.0,
            comb: [0.0, 0.0, -1.0],
            gravity: 1.5,
            curl_radius: 0.04,
            curl_turns: 1.0,
            root_width: 0.0035,
            tip_width: 0.0012,
            seed: 1,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct HairFileDesc {
    pub path: String,
    /// Width for files without thickness, world units.
    #[serde(default = "default_file_width")]
    pub width: f32,
}

/// An XGen `.xpd` groom.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct XgenDesc {
    pub path: String,
    /// Strand width (diameter), world units, instead of the file's widths (XGen's default 0.1
    /// is coarse for most grooms).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub width: Option<f32>,
}

fn default_file_width() -> f32 {
    0.003
}

/// The light.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum EnvironmentDesc {
    /// The built-in procedural sky.
    Sky(SkyDesc),
    /// A lat-long OpenEXR (.exr) or Radiance (.hdr) image.
    File(EnvironmentFileDesc),
}

impl Default for EnvironmentDesc {
    fn default() -> Self {
        EnvironmentDesc::Sky(SkyDesc::default())
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SkyDesc {
    pub zenith: [f32; 3],
    pub horizon: [f32; 3],
    pub ground: [f32; 3],
    /// Sun elevation above the horizon, degrees.
    pub sun_elevation_deg: f32,
    /// Sun azimuth from +x towards +y, degrees.
    pub sun_azimuth_deg: f32,
    /// Angular radius of the sun disc, degrees (0: no sun).
    pub sun_radius_deg: f32,
    pub sun_radiance: [f32; 3],
    /// Height of the drawn lat-long map, texels (width is twice this).
    pub height: u32,
}

impl Default for SkyDesc {
    fn default() -> Self {
        SkyDesc {
            zenith: [0.12, 0.25, 0.6],
            horizon: [0.8, 0.85, 0.95],
            ground: [0.25, 0.2, 0.15],
            sun_elevation_deg: 35.0,
            sun_azimuth_deg: -120.0,
            sun_radius_deg: 2.5,
            sun_radiance: [450.0, 400.0, 330.0],
            height: 256,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct EnvironmentFileDesc {
    pub path: String,
    /// Radiance scale.
    #[serde(default = "one")]
    pub intensity: f32,
    /// Rotation about +z, degrees.
    #[serde(default)]
    pub rotation_deg: f32,
    /// The OpenEXR layer to read where the file has several (a part's name and a channel
    /// prefix joined by a dot, as in `View Layer.Combined`; an unknown one is refused with the
    /// file's layers listed). Without it: the file's only RGB layer, or its plain R, G, B.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layer: Option<String>,
}

fn one() -> f32 {
    1.0
}

/// A look-at camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct CameraDesc {
    pub eye: [f32; 3],
    pub target: [f32; 3],
    pub up: [f32; 3],
    /// Vertical field of view, degrees.
    pub fov_deg: f32,
}

impl Default for CameraDesc {
    fn default() -> Self {
        CameraDesc { eye: [0.0, -3.6, 1.5], target: [0.0, 0.0, -0.1], up: [0.0, 0.0, 1.0], fov_deg: 38.0 }
    }
}

/// Image size and look.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ImageDesc {
    pub width: u32,
    pub height: u32,
    /// Exposure of the PNG preview, stops.
    pub exposure: f32,
    /// Background behind the hair: the environment or black.
    pub background: Background,
    /// Pieces each CP-to-CP span is split into.
    pub tessellation: u32,
}

impl Default for ImageDesc {
    fn default() -> Self {
        ImageDesc { width: 1024, height: 768, exposure: 0.5, background: Background::Environment, tessellation: 2 }
    }
}


/// The virtual-sphere occlusion model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct OcclusionDesc {
    /// Density rho of the virtual sphere, per sphere radius.
    pub rho: f32,
    /// Inner (skin) sphere radius ratio r in [0,1): h_O at the skin. 0 disables the inner sphere.
    pub inner_radius: f32,
    /// Hair layer thickness for the skin source, world units (default: the largest CP distance).
    pub layer_thickness: Option<f32>,
}

impl Default for OcclusionDesc {
    fn default() -> Self {
        OcclusionDesc { rho: 2.0, inner_radius: 0.4, layer_thickness: None }
    }
}

/// Hair and skin reflectance.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ShadingDesc {
    /// Diffuse colour (white-furnace albedo of the diffuse term), each in [0,1].
    pub diffuse: [f32; 3],
    /// Specular colour (white-furnace albedo of the specular term), each in [0,1].
    pub specular: [f32; 3],
    /// Phong exponent of the specular kernel.
    pub specular_exponent: f32,
    /// K, the number of shading normals per sample. Absent: the planner chooses (`plan`).
    pub normals: Option<u32>,
    /// Strand opacity in (0,1].
    pub opacity: f32,
    /// Skin albedo, each in [0,1].
    pub skin: [f32; 3],
    /// Face size of the prefiltered diffuse cube map, texels (a face spans 90 degrees).
    /// Absent (with `specular_map_size`): the planner chooses both.
    pub diffuse_map_size: Option<u32>,
    /// Face size of the prefiltered specular cube map, texels.
    pub specular_map_size: Option<u32>,
    /// The environment's compact bright regions (a sun, a window) as shadowed area lights, the
    /// seed's method on the rest: `auto` (the planner's choice: on where such a light carries a
    /// real share of the light, and broad bright regions too where the light near the fur's
    /// horizon calls for them), `on` or `off` (the seed's method on the whole environment).
    /// Not written when `auto`, so that a request's normalised form (and its id) reads as it
    /// did before the field existed.
    #[serde(skip_serializing_if = "LightsDesc::is_auto")]
    pub lights: LightsDesc,
    /// How the lights' shadows through the strands are found: `auto` (the planner's choice, the
    /// cheaper at the scene's size), `rays` (a traced ray per shading point and light) or `maps`
    /// (a deep shadow map of the strands per light). Not written when `auto`.
    #[serde(skip_serializing_if = "ShadowsDesc::is_auto")]
    pub shadows: ShadowsDesc,
}

/// How the lights' shadows through the strands are found.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ShadowsDesc {
    #[default]
    Auto,
    Rays,
    Maps,
}

impl ShadowsDesc {
    pub fn is_auto(&self) -> bool {
        *self == ShadowsDesc::Auto
    }
}

/// Whether bright compact regions of the environment become shadowed lights.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum LightsDesc {
    #[default]
    Auto,
    On,
    Off,
}

impl LightsDesc {
    pub fn is_auto(&self) -> bool {
        *self == LightsDesc::Auto
    }
}

impl Default for ShadingDesc {
    fn default() -> Self {
        ShadingDesc {
            diffuse: [0.75, 0.52, 0.3],
            specular: [0.35, 0.33, 0.3],
            specular_exponent: 60.0,
            normals: None,
            opacity: 0.85,
            skin: [0.45, 0.3, 0.25],
            diffuse_map_size: None,
            specular_map_size: None,
            lights: LightsDesc::Auto,
            shadows: ShadowsDesc::Auto,
        }
    }
}
