//! Frames recorded before the frame recipe moved into `pipeline::Session` (issue 10; planned
//! without calibration, as the recipe was then), and frames of the calibrated default path
//! (issue 11), compared bit for bit: a change that moves a pixel of the seed's method, the
//! animation rule or the reference fails here, and says which. Re-recorded on purpose: the
//! ray-traced frames (calibrated and not) when the h_O table gained steps just above the skin
//! (`bake::fit`), the calibrated skin-source frame when its heights were keyed by exposure, both
//! calibrated frames when the calibration's rays were cut to a third (skin visibility smoothed over
//! triangles), the ray-traced frames (calibrated and not) when the bake began to average each
//! CP's bent vector and fraction with its strand neighbours' (`raytrace::filter_along_strands`),
//! the frames with the sun as a light and the traced reference when the skin's rays went through
//! the 4-wide tree (`accel::SkinBvh::trace`, every hit brute force's: a few rays grazing box faces
//! now meet the skin they missed; 36 of the 3,000-strand lit frame's 49,152 values moved, by at
//! most 3.8e-4, and 51 of the 4-sample reference's 12,288, by at most 1.7e-3), and the
//! calibrated skin-source frames (the calibrated default path, and the sun-lit ones) when the
//! calibrated heights were solved at 4,097 exposures and interpolated between them
//! (`bake::calibrate::calibrated_heights`; in the default 1024x768 frame 443,733 of 3.1 M values
//! moved, by at most 4.5e-5, 1.0e-4 relative), and all four calibrated frames (skin source,
//! ray-traced, both sun-lit) when the skin was shaded about each vertex's traced bent normal
//! through the lobe of a slab of fur (`bake::calibrate::SkinCalibration`; only pixels where skin
//! shows move).
//! Each hash is the blake3 of a frame's f32 pixels (RGBA,
//! little-endian, row-major), recorded with the code of commit 7d91397 through the old API
//! (`plan::plan` + `Plan::apply`, `pipeline::skin_source` or `pipeline::bake`, `render::render`,
//! `pipeline::Shot`, `reference::render`) on x86_64 Linux. The renderer's arithmetic is plain
//! f32 with the platform's libm: another libm may round `exp`, `sin` or `pow` differently, and
//! then these hashes, not the images' accuracy, are what changed.

mod common;

use hairbake::bake::Source;
use hairbake::pipeline::{BakeOptions, Planning, Session};
use hairbake::render::Frame;
use hairbake::scene::desc::{Deformer, ShadowsDesc};
use hairbake::shading::reference::{Options, Visibility};
use std::sync::atomic::AtomicBool;

fn hash(f: &Frame) -> String {
    let mut h = blake3::Hasher::new();
    for c in f.pixels.iter().flatten() {
        h.update(&c.to_le_bytes());
    }
    h.finalize().to_hex().to_string()
}

/// Frame `frame` of the built-in scene (3000 strands, 128 x 96, `animation`), planned (with or
/// without calibration), baked at rest from `source` with `rays`.
fn planned_frame(animation: Option<hairbake::scene::desc::AnimationDesc>, source: Source, rays: u32, frame: Option<u32>, calibrate: bool) -> String {
    let request = hairbake::plan::Request { calibrate, ..Default::default() };
    // The seed's method alone: the built-in sky's sun left to the virtual sphere, as it was then.
    let scene = hairbake::scene::Scene { lights: hairbake::scene::desc::LightsDesc::Off, ..common::default_animated(3000, 128, 96, animation) };
    let mut session = Session::new(scene, &Planning::Plan(request));
    let options = BakeOptions { source, rays, ..Default::default() };
    let (bake, _) = session.bake(&options, None, &|_, _| {}, &AtomicBool::new(false)).unwrap();
    session.adopt(bake, None);
    hash(&session.frame(frame, &session.view(), &|_, _, _| {}).0)
}

#[test]
fn the_planned_still_on_the_skin_source_is_the_recorded_frame() {
    assert_eq!(planned_frame(None, Source::Skin, 64, None, false), "0d11c0be0e687af55b73a3fec348c163dc9d8cf064a16ed2248eefe056f9c652");
}

#[test]
fn the_planned_still_on_a_ray_traced_bake_is_the_recorded_frame() {
    assert_eq!(planned_frame(None, Source::Raytrace, 16, None, false), "b7d08e532ebffcbb5637f428c9d4830c45d9839984fa0cb0a51272848859e3f0");
}

#[test]
fn a_twisted_frame_rotated_from_the_rest_bake_is_the_recorded_frame() {
    let twist = common::deform(Deformer::Twist, 0.5, 24);
    assert_eq!(planned_frame(twist, Source::Skin, 64, Some(7), false), "a4a4465b1fca0941a846a36812ab8b5b00c6561bcb69fa18bc5d285c0b0ab223");
}

/// The calibrated default path (issue 11), re-recorded when the skin visibility went to 2 rays per
/// vertex smoothed over its triangles and the height table to 1,024 CPs x 32 rays.
#[test]
fn the_calibrated_frames_are_the_recorded_frames() {
    assert_eq!(planned_frame(None, Source::Skin, 64, None, true), "ce20b7484c510e3c2b7d145f15871683be75832ecc0aa7bea26de5832c4d65da");
    assert_eq!(planned_frame(None, Source::Raytrace, 16, None, true), "da295ba2b20765e971c4d8c80ace81ed804177f2040cf8365dfbfe0e929334ca");
}

/// The default path under the built-in sky with its sun a shadowed light (issue 16), shadowed
/// by the planner's deep shadow map and by traced rays; re-recorded when the maps came, when the
/// glint's quadrature was skipped away from it (`shading::lights::NO_GLINT`), and when the skin
/// took each shadow ray's own cosine over the light's cone (`Shadows::skin_lit`).
#[test]
fn the_planned_frame_with_the_sun_as_a_light_is_the_recorded_frame() {
    for (shadows, expect) in [(ShadowsDesc::Auto, "e932e6bd0f58836a98e9827f77e02d4e6ba5da272a79e08a23f59ba56b6aad12"), (ShadowsDesc::Rays, "d20d60c379b74a10bbef5955c58537d868a0ef184e12d6e5967d8967f98a5209")] {
        let scene = hairbake::scene::Scene { shadows, ..common::default_scene(3000, 128, 96) };
        let mut session = Session::new(scene, &Planning::Plan(Default::default()));
        assert_eq!(session.lights().len(), 1);
        let (bake, _) = session.bake(&BakeOptions::default(), None, &|_, _| {}, &AtomicBool::new(false)).unwrap();
        session.adopt(bake, None);
        assert_eq!(hash(&session.frame(None, &session.view(), &|_, _, _| {}).0), expect, "{:?}", session.shadows());
    }
}

#[test]
fn the_traced_reference_is_the_recorded_frame() {
    let session = Session::new(common::default_scene(1000, 64, 48), &Planning::AsWritten);
    let options = Options { samples: 4, seed: 1, visibility: Visibility::Traced };
    let (frame, _) = session.reference(None, &session.view(), &options, &|_, _, _| {});
    assert_eq!(hash(&frame), "dbed320fba50ef961df09519f294ea21e9d034e69e2c08895cad729646b79776");
}
