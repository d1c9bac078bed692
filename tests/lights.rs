//! The environment's compact bright regions as shadowed lights (issue 16), on whole frames: the
//! planner's decision, and frames against the traced reference where the seed's method alone is
//! wrong (a sun behind the torus, a low sun across it).

mod common;

use hairbake::measure::accuracy::{ErrorStats, compare, hair_mask};
use hairbake::pipeline::{BakeOptions, Planning, Session};
use hairbake::plan::Request;
use hairbake::render::Frame;
use hairbake::scene::desc::*;
use hairbake::shading::lights::Technique;
use hairbake::shading::reference::{Options, Visibility};
use std::sync::atomic::AtomicBool;

/// The built-in scene (`strands`, `width` x `height`) under the built-in sky with its sun at
/// (`elevation`, `azimuth`) degrees, `radius` degrees wide, `radiance` bright, lights as `lights`.
fn sunlit(strands: u32, width: u32, height: u32, sun: (f32, f32, f32, f32), lights: LightsDesc) -> hairbake::scene::Scene {
    let mut desc = common::default_desc(strands, width, height, None);
    let EnvironmentDesc::Sky(sky) = &mut desc.environment else { unreachable!("the built-in scene has the built-in sky") };
    (sky.sun_elevation_deg, sky.sun_azimuth_deg, sky.sun_radius_deg) = (sun.0, sun.1, sun.2);
    sky.sun_radiance = [sun.3, 0.9 * sun.3, 0.75 * sun.3];
    desc.shading.lights = lights;
    // The sun behind the torus is in view through its hole: the hair pixels' error is the hair's.
    desc.image.background = Background::Black;
    hairbake::scene::build(&desc, std::path::Path::new("."), "test").unwrap()
}

/// The default path's frame: planned, baked as planned (calibrated), shaded.
fn default_path(scene: hairbake::scene::Scene) -> (Session, Frame) {
    let mut session = Session::new(scene, &Planning::Plan(Request::default()));
    let (bake, _) = session.bake(&BakeOptions::default(), None, &|_, _| {}, &AtomicBool::new(false)).unwrap();
    session.adopt(bake, None);
    let frame = session.frame(None, &session.view(), &|_, _, _| {}).0;
    (session, frame)
}

fn reference(scene: &hairbake::scene::Scene, samples: u32) -> Frame {
    let session = Session::new(scene.clone(), &Planning::AsWritten);
    session.reference(None, &session.view(), &Options { samples, seed: 7, visibility: Visibility::Traced }, &|_, _, _| {}).0
}

/// The default path's frame of `lit` with its one light shadowed by the planner's technique (a
/// deep shadow map here) and by traced rays, each compared with `truth` over `mask` (printed
/// beside the seed's method alone, `alone`, under `case`).
fn by_both_techniques(case: &str, lit: &hairbake::scene::Scene, truth: &Frame, mask: &[bool], alone: &ErrorStats) -> Vec<(Technique, ErrorStats)> {
    [ShadowsDesc::Auto, ShadowsDesc::Rays]
        .into_iter()
        .map(|shadows| {
            let (session, with_lights) = default_path(hairbake::scene::Scene { shadows, ..lit.clone() });
            assert_eq!(session.lights().len(), 1, "the sun is a light");
            let e = compare(&with_lights, truth, mask);
            eprintln!("{case}: lights + residual ({}) rel. mean {:+.3}, RMSE {:.3}; seed alone {:+.3}, {:.3}", session.shadows().name(), e.mean, e.rmse, alone.mean, alone.rmse);
            (session.shadows(), e)
        })
        .collect()
}

/// Direction (elevation, azimuth) in degrees of the unit vector `d`.
fn angles(d: glam::Vec3) -> (f32, f32) {
    (d.z.asin().to_degrees(), d.y.atan2(d.x).to_degrees())
}

#[test]
fn the_planner_shadows_a_sun_only_where_it_carries_light_and_the_scene_can_force_it() {
    let sunny = Session::new(sunlit(500, 64, 48, (35.0, -120.0, 2.5, 450.0), LightsDesc::Auto), &Planning::Plan(Request::default()));
    let plan = sunny.plan().unwrap();
    let choice = plan.choices.iter().find(|c| c.effect == "lights").expect("a lights decision");
    // At this size a map per light is cheaper than a ray per point; the scene may ask for rays.
    assert_eq!(choice.decision, "on, 1 shadowed (maps 512)", "{choice:?}");
    assert_eq!(sunny.shadows(), Technique::Maps { resolution: 512 });
    assert!(choice.reason.contains("deep shadow map") && choice.reason.contains("against"), "{choice:?}");
    let mut rays = sunlit(500, 64, 48, (35.0, -120.0, 2.5, 450.0), LightsDesc::Auto);
    rays.shadows = ShadowsDesc::Rays;
    let traced = Session::new(rays.clone(), &Planning::Plan(Request::default()));
    assert_eq!(traced.shadows(), Technique::Rays);
    let choice = traced.plan().unwrap().choices.iter().find(|c| c.effect == "lights").unwrap().clone();
    assert_eq!(choice.decision, "on, 1 shadowed (rays)");
    assert!(choice.reason.contains("set by the scene: a traced shadow ray"), "{choice:?}");
    // The plan writes its technique into the scene, and a session as written follows it.
    assert_eq!(sunny.scene().shadows, ShadowsDesc::Maps);
    assert_eq!(Session::new(sunny.scene().clone(), &Planning::AsWritten).shadows(), sunny.shadows());
    assert_eq!(Session::new(traced.scene().clone(), &Planning::AsWritten).shadows(), Technique::Rays);
    assert_eq!(sunny.lights().len(), 1);
    assert!(plan.light_share > 0.05 && plan.light_share < 1.0, "{}", plan.light_share);
    let (elevation, azimuth) = angles(sunny.lights()[0].direction);
    assert!((elevation - 35.0).abs() < 0.5 && (azimuth + 120.0).abs() < 0.5, "{elevation} {azimuth}");
    // No sun: the seed's method on the whole map, exactly as before.
    let overcast = Session::new(sunlit(500, 64, 48, (35.0, -120.0, 0.0, 450.0), LightsDesc::Auto), &Planning::Plan(Request::default()));
    assert!(overcast.lights().is_empty());
    assert_eq!(overcast.plan().unwrap().choices.iter().find(|c| c.effect == "lights").unwrap().decision, "off");
    // Forced off: no lights, and the decision claims the sun's share as its error.
    let off = Session::new(sunlit(500, 64, 48, (35.0, -120.0, 2.5, 450.0), LightsDesc::Off), &Planning::Plan(Request::default()));
    assert!(off.lights().is_empty());
    let choice = off.plan().unwrap().choices.iter().find(|c| c.effect == "lights").unwrap();
    assert_eq!(choice.tolerance, Some(plan.light_share), "{choice:?}");
    // A faint sun (well under 5 % of the light) is left to the virtual sphere unless forced on.
    let faint = sunlit(500, 64, 48, (35.0, -120.0, 1.0, 100.0), LightsDesc::Auto);
    let left = Session::new(faint.clone(), &Planning::Plan(Request::default()));
    assert!(left.lights().is_empty());
    let choice = left.plan().unwrap().choices.iter().find(|c| c.effect == "lights").unwrap();
    let claimed = choice.tolerance.expect("leaving a light to the virtual sphere claims its share");
    assert!(claimed > 0.01 && claimed < 0.05, "{choice:?}");
    let forced = Session::new(hairbake::scene::Scene { lights: LightsDesc::On, ..faint }, &Planning::Plan(Request::default()));
    assert_eq!(forced.lights().len(), 1);
    // As written, lights only where the scene asks.
    assert!(Session::new(sunlit(500, 64, 48, (35.0, -120.0, 2.5, 450.0), LightsDesc::Auto), &Planning::AsWritten).lights().is_empty());
    assert_eq!(Session::new(sunlit(500, 64, 48, (35.0, -120.0, 2.5, 450.0), LightsDesc::On), &Planning::AsWritten).lights().len(), 1);
}

#[test]
fn a_sun_behind_the_torus_darkens_the_near_side_as_the_reference_does() {
    // The camera looks from (0, -3.6, 1.5) at the torus: the sun straight behind it, along
    // (target - eye), carrying three times the sky's irradiance.
    let (elevation, azimuth) = angles(glam::Vec3::new(0.0, 3.6, -1.6).normalize());
    let sun = (elevation, azimuth, 2.0, 1500.0);
    let (w, h) = (160, 120);
    let lit = sunlit(4000, w, h, sun, LightsDesc::Auto);
    let mask = hair_mask(&lit);
    let truth = reference(&lit, 32);
    let (_, alone) = default_path(hairbake::scene::Scene { lights: LightsDesc::Off, ..lit.clone() });
    let e_alone = compare(&alone, &truth, &mask);
    // Shadowed by deep shadow maps (the planner's choice here) and by traced rays.
    for (technique, e_lit) in by_both_techniques("sun behind", &lit, &truth, &mask, &e_alone) {
        assert!(e_lit.mean.abs() <= 0.05, "lights + residual ({technique:?}): {e_lit:?}");
        assert!(e_alone.mean > e_lit.mean.abs() + 0.05, "the seed alone is brighter: {e_alone:?}");
    }
}

#[test]
fn a_low_sun_across_the_torus_is_within_five_percent_of_the_reference() {
    let sun = (15.0, 20.0, 1.5, 3000.0);
    let lit = sunlit(4000, 160, 120, sun, LightsDesc::Auto);
    let mask = hair_mask(&lit);
    let truth = reference(&lit, 32);
    let (_, alone) = default_path(hairbake::scene::Scene { lights: LightsDesc::Off, ..lit.clone() });
    let e_alone = compare(&alone, &truth, &mask);
    for (technique, e_lit) in by_both_techniques("low sun", &lit, &truth, &mask, &e_alone) {
        assert!(e_lit.mean.abs() <= 0.05, "lights + residual ({technique:?}): {e_lit:?}");
        assert!(e_lit.rmse < e_alone.rmse, "{e_lit:?} against {e_alone:?}");
    }
}

#[test]
fn a_bright_wall_at_the_furs_horizon_is_shaded_apart_and_within_five_percent_of_the_reference() {
    // A wall of light from 5 degrees below the horizon to 10 above, 60 degrees wide, on a dim
    // sky: no compact region, and light the virtual sphere passes too easily (issue 11: Ennis
    // and Wells were 8-14 % too bright). The planner shades it apart as broad lights.
    let mut lit = sunlit(4000, 160, 120, (35.0, -120.0, 0.0, 0.0), LightsDesc::Auto);
    lit.environment = hairbake::environment::LatLong::from_fn(256, 128, |d| {
        let (e, a) = (d.z.clamp(-1.0, 1.0).asin().to_degrees(), d.y.atan2(d.x).to_degrees());
        if (-5.0..10.0).contains(&e) && (a - 60.0).abs() < 30.0 { glam::Vec3::splat(20.0) } else { glam::Vec3::splat(0.5) }
    });
    let mask = hair_mask(&lit);
    let truth = reference(&lit, 32);
    let (_, alone) = default_path(hairbake::scene::Scene { lights: LightsDesc::Off, ..lit.clone() });
    let e_alone = compare(&alone, &truth, &mask);
    let (session, with_lights) = default_path(lit.clone());
    let reason = &session.plan().unwrap().choices.iter().find(|c| c.effect == "lights").unwrap().reason;
    assert!(!session.lights().is_empty() && reason.contains("broad regions"), "{reason}");
    let e = compare(&with_lights, &truth, &mask);
    eprintln!("horizon wall: broad lights {} rel. mean {:+.3}, RMSE {:.3}; seed alone {:+.3}, {:.3}", session.lights().len(), e.mean, e.rmse, e_alone.mean, e_alone.rmse);
    assert!(e.mean.abs() <= 0.05 && e_alone.mean > 0.05, "broad lights {e:?}, the seed alone {e_alone:?}");
    assert!(e.rmse < e_alone.rmse, "{e:?} against {e_alone:?}");
}

#[test]
fn an_animated_frame_is_shadowed_by_its_own_pose() {
    // The shot's frame 23 against a still made of that frame's posed skin, strands and N_O: the
    // same image bit for bit only if the shot's shadows were traced through the posed strands;
    // for a bake rotated from the rest pose, and for one made at frame 23 itself (whose pose the
    // shot keeps and lends out).
    // By both techniques.
    for shadows in [ShadowsDesc::Maps, ShadowsDesc::Rays] {
        let scene = hairbake::scene::Scene { lights: LightsDesc::On, shadows, ..common::default_animated(2000, 96, 72, common::deform(Deformer::Twist, 1.0, 24)) };
        let mut shot = Session::new(scene.clone(), &Planning::AsWritten);
        assert_eq!(shot.lights().len(), 1);
        assert_eq!(shot.shadows() == Technique::Rays, shadows == ShadowsDesc::Rays);
        let options = BakeOptions { source: hairbake::bake::Source::Skin, ..Default::default() };
        let never = AtomicBool::new(false);
        let rest_frame = |shot: &Session| shot.frame(None, &shot.view(), &|_, _, _| {}).0;
        let posed_still = |shot: &Session| {
            let (pose, _) = shot.pose(Some(23));
            let posed = hairbake::scene::Scene { skin: pose.skin.into_owned(), hair: pose.hair.into_owned(), motion: None, ..scene.clone() };
            let mut still = Session::new(posed, &Planning::AsWritten);
            still.use_bake(pose.attributes.into_owned(), None);
            still
        };
        for bake_frame in [None, Some(23)] {
            let (bake, _) = shot.bake(&options, bake_frame, &|_, _| {}, &never).unwrap();
            shot.use_bake(bake.attributes, bake_frame);
            let moving = shot.frame(Some(23), &shot.view(), &|_, _, _| {});
            assert!(moving.1.shadows > std::time::Duration::ZERO, "a posed frame builds its own shadows");
            let still = posed_still(&shot);
            let fixed = still.frame(None, &still.view(), &|_, _, _| {});
            assert!(fixed.1.shadows > std::time::Duration::ZERO);
            assert!(moving.0.pixels == fixed.0.pixels, "baked at {bake_frame:?}: the shot's frame 23 is the posed still");
            // A still builds its shadows once: the second frame reuses them.
            let again = still.frame(None, &still.view(), &|_, _, _| {});
            assert_eq!(again.1.shadows, std::time::Duration::ZERO);
            assert!(again.0.pixels == fixed.0.pixels);
            assert!(rest_frame(&shot).pixels != fixed.0.pixels);
        }
    }
}

#[test]
fn a_deep_shadow_map_keeps_to_its_budget_on_strands_long_across_the_light() {
    use hairbake::environment::lights::Light;
    use hairbake::shading::shadow_map::{DeepShadowMap, MAX_PIECES, RESOLUTION};
    // 40,000 one-segment strands straight across the light's view: at full resolution each
    // would be cut into about a thousand pieces, 41 million in all.
    let strands: Vec<Vec<glam::Vec3>> = (0..40_000).map(|i| {
        let y = i as f32 / 20_000.0 - 1.0;
        vec![glam::Vec3::new(-1.0, y, 0.5), glam::Vec3::new(1.0, y, 0.5)]
    }).collect();
    let mut scene = sunlit(500, 64, 48, (35.0, -120.0, 2.5, 450.0), LightsDesc::On);
    scene.hair = hairbake::strands::Hair::from_strands(&strands, 0.001);
    scene.shadows = ShadowsDesc::Maps;
    let light = Light { direction: glam::Vec3::Z, solid_angle: 1e-3, radiance: glam::Vec3::splat(100.0), power: glam::DVec3::splat(0.1), share: 0.5, texels: 4 };
    assert!(DeepShadowMap::size(&scene.hair, light.direction, RESOLUTION).1 > MAX_PIECES);
    let (technique, _, reason) = hairbake::plan::shadows(&scene, &[light], 1.0, 1e6);
    let Technique::Maps { resolution } = technique else { panic!("{technique:?}: {reason}") };
    assert!((16..RESOLUTION).contains(&resolution), "{resolution}");
    let (_, pieces) = DeepShadowMap::size(&scene.hair, light.direction, resolution);
    assert!(pieces <= MAX_PIECES && pieces > MAX_PIECES / 2, "{pieces} pieces at {resolution}");
}
