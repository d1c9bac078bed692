//! The effect planner: for each effect, a scene that needs it and one that does not, with the
//! expected plan; and for every approximating skip, the image with the effect forced on differs
//! from the planned image by less than the tolerance the planner claims.

mod common;

use common::scene_from;
use hairbake::glam::Vec3;
use hairbake::measure::accuracy::{compare, hair_mask};
use hairbake::pipeline::{Planning, Session};
use hairbake::plan::{Plan, Request, plan};
use hairbake::scene::Scene;

/// A small furry torus with `extra` merged into the scene JSON's top level.
fn small(extra: &str) -> Scene {
    let sep = if extra.is_empty() { "" } else { "," };
    scene_from(&format!(r#"{{"hair": {{"groom": {{"strands": 6000}}}}, "image": {{"width": 160, "height": 120}}{sep}{extra}}}"#))
}

fn choice<'a>(p: &'a Plan, effect: &str) -> &'a hairbake::plan::Choice {
    p.choices.iter().find(|c| c.effect == effect).unwrap_or_else(|| panic!("no choice for {effect}"))
}

/// The planned image and the same with `force` applied to the planned scene.
fn planned_and_forced(scene: &Scene, request: &Request, force: impl Fn(&mut Scene)) -> (f64, Plan) {
    let (p, env) = plan(scene, request);
    let mut planned = scene.clone();
    p.apply(&mut planned);
    let (attributes, _, _, _) = hairbake::pipeline::skin_source(&planned);
    let mut forced = planned.clone();
    force(&mut forced);
    let frame = |session: &mut Session| {
        session.use_bake(attributes.clone(), None);
        session.frame(None, &session.view(), &|_, _, _| {}).0
    };
    let a = frame(&mut Session::with_environment(planned.clone(), env));
    let b = frame(&mut Session::new(forced, &Planning::AsWritten));
    let mask = hair_mask(&planned);
    let errors = compare(&a, &b, &mask);
    assert!(errors.pixels > 200, "only {} hair pixels to compare", errors.pixels);
    (errors.rmse, p)
}

#[test]
fn the_occlusion_source_follows_the_hair() {
    // Short fur grown on the skin: the nearest skin point.
    let p = hairbake::plan::occlusion(&small(""));
    assert_eq!(p.source, hairbake::bake::Source::Skin);
    assert!(p.inner_radius > 0.0);
    // Long hair: ray tracing.
    let long = scene_from(r#"{"hair": {"groom": {"strands": 500, "length": 1.0}}, "image": {"width": 160, "height": 120}}"#);
    assert_eq!(hairbake::plan::occlusion(&long).source, hairbake::bake::Source::Raytrace);
}

#[test]
fn the_inner_sphere_only_where_there_is_skin_under_the_hair() {
    let rooted = small("");
    let p = hairbake::plan::occlusion(&rooted);
    assert_eq!(p.inner_radius, rooted.occlusion.inner_radius);
    assert!(p.choices[1].reason.contains("100 % of the roots"), "{}", p.choices[1].reason);
    // The same fur lifted off the skin (a floating hair piece): no inner sphere, and ray tracing,
    // since the distance to the skin says nothing about its occlusion.
    let mut floating = rooted.clone();
    for q in &mut floating.hair.points {
        *q += Vec3::new(0.0, 0.0, 1.0);
    }
    let p = hairbake::plan::occlusion(&floating);
    assert_eq!(p.inner_radius, 0.0);
    assert_eq!(p.source, hairbake::bake::Source::Raytrace);
    assert!(p.choices[1].reason.contains("no skin under the hair"), "{}", p.choices[1].reason);
    // A scene that sets r = 0 keeps it, saying so.
    let none = small(r#""occlusion": {"inner_radius": 0}"#);
    assert_eq!(hairbake::plan::occlusion(&none).choices[1].reason, "the scene sets r = 0");
}

#[test]
fn specular_only_where_its_weight_is_not_zero() {
    let request = Request::default();
    // Present: on.
    let (p, _) = plan(&small(""), &request);
    assert!(p.specular);
    assert_eq!(choice(&p, "specular").decision, "on");
    // Zero colour: off, and exact (it claims no tolerance and costs nothing). The term it drops
    // is c_s times the lookups, zero whatever they are, so there is no image to compare: what
    // can go wrong is the plan calling it an approximation, or turning it off at a colour that
    // is not zero (next case, and `shading`'s furnace tests for the term itself).
    let zero = small(r#""shading": {"specular": [0, 0, 0]}"#);
    let (p, _) = plan(&zero, &request);
    let c = choice(&p, "specular");
    assert!(!p.specular && c.tolerance.is_none() && c.cost_seconds == 0.0, "{}", p.table());
    // A trace of specular: skipped, within the share it claims.
    // (Left to the seed's method: with the sun a light its glints keep the specular on.)
    let faint = small(r#""shading": {"specular": [0.0004, 0.0004, 0.0004], "lights": "off"}"#);
    let (diff, p) = planned_and_forced(&faint, &request, |s| s.material.specular = Vec3::splat(0.0004));
    let claimed = choice(&p, "specular").tolerance.expect("an approximation claims a tolerance");
    assert!(!p.specular, "{}", p.table());
    assert!(diff > 0.0 && diff < claimed, "forcing specular on changed the image by {diff}, claimed {claimed}");
    let lit = small(r#""shading": {"specular": [0.0004, 0.0004, 0.0004]}"#);
    let (p, _) = plan(&lit, &request);
    assert!(p.specular && choice(&p, "specular").reason.starts_with("the lights' glints"), "{}", p.table());
}

#[test]
fn the_rotation_step_only_for_animated_scenes() {
    let (p, _) = plan(&small(""), &Request::default());
    assert!(!p.rotation);
    let animated = small(r#""animation": {"deform": {"deformer": "twist", "frames": 4}}"#);
    let (p, _) = plan(&animated, &Request::default());
    assert!(p.rotation);
    assert!(choice(&p, "rotation step").reason.contains("4 frames"));
}

#[test]
fn the_reference_only_when_asked() {
    let scene = small("");
    let (p, _) = plan(&scene, &Request::default());
    assert!(!p.reference && choice(&p, "reference").decision == "off");
    let (p, _) = plan(&scene, &Request { reference: true, ..Default::default() });
    assert!(p.reference && choice(&p, "reference").cost_seconds > 0.0);
}

const CONSTANT_SKY: &str = r#""environment": {"sky": {"zenith": [0.5, 0.5, 0.5], "horizon": [0.5, 0.5, 0.5], "ground": [0.5, 0.5, 0.5], "sun_radius_deg": 0}}"#;
const SMALL_SUN: &str = r#""environment": {"sky": {"sun_radius_deg": 1.0, "sun_radiance": [4000, 3600, 3000]}}"#;
/// The seed's method alone: the sun left to the virtual sphere.
const NO_LIGHTS: &str = r#""shading": {"lights": "off"}"#;

#[test]
fn a_constant_sky_needs_little_and_a_small_bright_sun_more() {
    let request = Request::default();
    let (flat, _) = plan(&small(CONSTANT_SKY), &request);
    let (sun, _) = plan(&small(&format!("{SMALL_SUN}, {NO_LIGHTS}")), &request);
    assert!(flat.estimated_error <= request.target_error && sun.estimated_error <= request.target_error, "{}\n{}", flat.table(), sun.table());
    // The README's figures: K = 2 and maps 8/16 for the constant sky, K = 16 for the sun left to
    // the seed's method.
    assert_eq!((flat.normals, flat.diffuse_map_size, flat.specular_map_size), (2, 8, 16), "{}", flat.table());
    assert_eq!(sun.normals, 16, "{}", sun.table());
    // With the sun a shadowed light, the seed's method shades the smooth residual: fewer normals.
    let (lit, _) = plan(&small(SMALL_SUN), &request);
    assert_eq!(lit.lights.len(), 1, "{}", lit.table());
    assert!(lit.normals < sun.normals && lit.estimated_error <= request.target_error, "{}", lit.table());
}

const GRACE: &str = r#""environment": {"file": {"path": "../shared/data/probes/grace.hdr"}}"#;

#[test]
#[cfg_attr(not(shared_data), ignore = "needs ../shared/data/probes/grace.hdr, absent here")]
fn the_grace_probe_plans_sixteen_normals() {
    let (p, _) = plan(&small(&format!("{GRACE}, {NO_LIGHTS}")), &Request::default());
    assert_eq!(p.normals, 16, "{}", p.table());
    assert!(p.estimated_error <= Request::default().target_error, "{}", p.table());
}

#[test]
fn the_planned_environment_settings_stay_within_their_claimed_tolerance() {
    let request = Request::default();
    let mut skies = vec![CONSTANT_SKY, SMALL_SUN];
    if cfg!(shared_data) {
        skies.push(GRACE);
    }
    for sky in skies {
        let scene = small(sky);
        // The finest setting: K = 32 and the largest maps the planner tries cheaply.
        let (diff, p) = planned_and_forced(&scene, &request, |s| {
            s.material.normals = 32;
            s.prefilter.diffuse_size = 32;
            s.prefilter.specular_size = 64;
        });
        let claimed = choice(&p, "shading normals").tolerance.unwrap();
        eprintln!("{sky}: image difference {diff:.4}, probe error {:.4}, claimed {claimed:.4}", p.estimated_error);
        assert!(diff < claimed, "{sky}: forcing the finest setting changed the image by {diff}, claimed {claimed}\n{}", p.table());
        // The claim is twice the probe error; the image must also keep near the probe error
        // itself (the probes are hair points under the same environment).
        assert!(diff < 1.25 * p.estimated_error.max(0.01), "{sky}: image difference {diff} against a probe error of {}", p.estimated_error);
    }
}

#[test]
fn settings_the_scene_fixes_are_kept() {
    let fixed = small(r#""shading": {"normals": 3, "diffuse_map_size": 12, "specular_map_size": 24}"#);
    let (p, _) = plan(&fixed, &Request::default());
    assert_eq!((p.normals, p.diffuse_map_size, p.specular_map_size), (3, 12, 24));
    assert!(choice(&p, "shading normals").reason.contains("set by the scene"));
}

#[test]
fn the_skin_source_claims_its_error_and_stays_within_it_of_a_ray_traced_bake() {
    // Invariant 12 for the occlusion source: the skin source is an approximation of ray tracing
    // and claims an error (larger uncalibrated); forcing ray tracing on moves the planned image
    // by less than the claim (relative mean over hair pixels).
    let scene = small("");
    let (p, _) = plan(&scene, &Request::default());
    let claimed = choice(&p, "occlusion source").tolerance.expect("the skin source claims its error");
    let (uncalibrated, _) = plan(&scene, &Request { calibrate: false, ..Default::default() });
    assert!(choice(&uncalibrated, "occlusion source").tolerance.unwrap() > claimed, "{}", uncalibrated.table());
    let never = std::sync::atomic::AtomicBool::new(false);
    let mut session = Session::new(scene.clone(), &Planning::Plan(Request::default()));
    let mut frame_of = |source| {
        let options = hairbake::pipeline::BakeOptions { source, rays: 64, ..Default::default() };
        let (bake, _) = session.bake(&options, None, &|_, _| {}, &never).unwrap();
        session.adopt(bake, None);
        session.frame(None, &session.view(), &|_, _, _| {}).0
    };
    let (planned, traced) = (frame_of(hairbake::bake::Source::Auto), frame_of(hairbake::bake::Source::Raytrace));
    let e = compare(&planned, &traced, &hair_mask(&scene));
    assert!(e.pixels > 200 && e.mean.abs() < claimed, "the skin source is {:+.1} % from the ray-traced bake, claimed {claimed}", 100.0 * e.mean);
}

#[test]
fn a_cached_environment_plan_is_the_plan_made_afresh_and_its_key_follows_every_input() {
    use hairbake::plan::cache::{Cache, Memory};
    use hairbake::plan::{EnvironmentInputs, plan_with};
    // Lights off: the key of the whole map (with lights on it is the residual's, below).
    let scene = small(NO_LIGHTS);
    let request = Request::default();
    let cache = Memory::new(4);
    let (fresh, fresh_env) = plan_with(&scene, &request, &cache);
    assert!(!fresh.cached);
    assert_eq!(cache.len(), 1);
    let (again, again_env) = plan_with(&scene, &request, &cache);
    assert!(again.cached && again_env == fresh_env, "a second plan of the same scene is taken from the cache, maps bit for bit");
    let settings = |p: &Plan| (p.source, p.inner_radius, p.specular, p.normals, p.diffuse_map_size, p.specular_map_size, p.estimated_error.to_bits());
    assert_eq!(settings(&again), settings(&fresh));
    // The choices read the same, but for saying where the environment half came from.
    for (a, f) in again.choices.iter().zip(&fresh.choices) {
        if a.effect == "environment prefilter" {
            assert!(a.reason.ends_with(", reused from the plan cache)") && a.cost_seconds == 0.0, "{}", a.reason);
        } else {
            assert_eq!(a, f);
        }
    }
    // Nothing was cached that a fresh plan without a cache would not compute.
    let (uncached, uncached_env) = plan(&scene, &request);
    assert_eq!((settings(&uncached), uncached_env), (settings(&fresh), fresh_env));

    // The key: every input of the environment half moves it; what the half does not read does not.
    let key = |s: &Scene, r: &Request| EnvironmentInputs::of(s, fresh.inner_radius, r).key();
    let base = key(&scene, &request);
    let changed = |what: &str, edit: &dyn Fn(&mut Scene)| {
        let mut s = scene.clone();
        edit(&mut s);
        assert_ne!(key(&s, &request), base, "{what} must change the key");
    };
    changed("one texel's last bit", &|s| s.environment.texels[777].y = f32::from_bits(s.environment.texels[777].y.to_bits() ^ 1));
    changed("the rotation", &|s| s.environment.rotation += 0.01);
    changed("the specular colour", &|s| s.material.specular *= 0.5);
    changed("rho", &|s| s.occlusion.rho += 0.125);
    changed("the exponent", &|s| s.prefilter.exponent += 1.0);
    changed("fixing the normals", &|s| s.fixed.normals = true);
    changed("the tessellation", &|s| s.view.tessellation += 1);
    assert_ne!(key(&scene, &Request { target_error: 0.2, ..request }), base, "the target must change the key");
    assert_ne!(EnvironmentInputs::of(&scene, 0.0, &request).key(), base, "the inner sphere must change the key");
    let mut other = scene.clone();
    other.exposure *= 2.0;
    other.skin_colour = Vec3::ONE;
    assert_eq!(key(&other, &Request { reference: true, ..request }), base, "exposure, skin colour and the reference are not the environment half's");
    // A scene planned from a cache holding another environment's plan is planned afresh.
    let mut dark = scene.clone();
    dark.environment.texels.iter_mut().for_each(|t| *t *= 0.5);
    assert!(!plan_with(&dark, &request, &cache).0.cached);
    assert!(cache.get(&base).is_some());
    // With the sun a light the environment half is the residual's: another entry.
    let lit = Scene { lights: hairbake::scene::desc::LightsDesc::Auto, ..scene.clone() };
    let (p, _) = plan_with(&lit, &request, &cache);
    assert!(!p.cached && !p.lights.is_empty(), "{}", p.table());
    assert!(plan_with(&lit, &request, &cache).0.cached);
}

#[test]
fn a_plan_is_a_function_of_its_inputs_not_of_the_machines_load() {
    // The prefilter's cost is estimated from the terms it sums, not timed: two plans of one
    // scene make the same decisions at the same estimated costs (only the probes' measured time,
    // reported in a reason, may differ).
    let scene = small("");
    let strip = |p: &Plan| -> Vec<(String, String, u64, Option<u64>)> {
        p.choices.iter().map(|c| (c.effect.clone(), c.decision.clone(), c.cost_seconds.to_bits(), c.tolerance.map(f64::to_bits))).collect()
    };
    let (a, env_a) = plan(&scene, &Request::default());
    let busy = std::thread::spawn(|| {
        // Load the machine while the second plan runs.
        let t = std::time::Instant::now();
        let mut x = 0u64;
        while t.elapsed() < std::time::Duration::from_millis(300) {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
        }
        x
    });
    let (b, env_b) = plan(&scene, &Request::default());
    busy.join().unwrap();
    assert_eq!(strip(&a), strip(&b));
    assert!(env_a == env_b);
    let prefilter = choice(&a, "environment prefilter");
    let (d, s) = hairbake::environment::prefilter::terms(scene.environment.width, hairbake::environment::prefilter::Params { diffuse_size: a.diffuse_map_size, specular_size: a.specular_map_size, exponent: scene.prefilter.exponent });
    let expect = d * hairbake::plan::cost::PREFILTER_DIFFUSE_TERM + s * hairbake::plan::cost::PREFILTER_SPECULAR_TERM;
    assert_eq!(prefilter.cost_seconds, expect);
}

#[test]
fn light_near_the_furs_horizon_is_claimed_as_the_virtual_spheres_error() {
    // The torus's visible fur faces up and towards the camera: white light from just above the
    // horizon gives it its horizon, light from the zenith its zenith.
    let band = |lo: f32, hi: f32| {
        // Lights off: the claim of the whole map (with lights on the band would be shaded apart,
        // below).
        let mut scene = small(NO_LIGHTS);
        scene.environment = hairbake::environment::LatLong::from_fn(256, 128, |d| {
            let e = d.z.clamp(-1.0, 1.0).asin().to_degrees();
            if e >= lo && e < hi { Vec3::ONE } else { Vec3::ZERO }
        });
        let (p, _) = plan(&scene, &Request::default());
        choice(&p, "light near the fur's horizon").clone()
    };
    let (horizon, zenith) = (band(0.0, 10.0), band(70.0, 90.0));
    let (h, z) = (horizon.tolerance.unwrap(), zenith.tolerance.unwrap());
    assert!(h > z + 0.02 && h > 0.05, "horizon {h}, zenith {z}");
    // The reason gives the share within 10 degrees of the fur's horizon first: a quarter for
    // light just above the world's horizon (the visible fur faces up, tilted towards the
    // camera), under a tenth for the zenith's (the fur on the torus's flanks).
    let share = |c: &hairbake::plan::Choice| c.reason.split(" %").next().and_then(|p| p.parse::<f64>().ok()).unwrap_or_else(|| panic!("no share in {}", c.reason));
    assert!(share(&horizon) > 20.0 && share(&zenith) < 12.0 && share(&horizon) > 2.0 * share(&zenith), "{} / {}", horizon.reason, zenith.reason);
    assert!(horizon.reason.contains("within 10 degrees of its horizon") && horizon.reason.contains("100 % of the light is shaded by the virtual sphere"), "{}", horizon.reason);
    // The built-in sky's sun is shaded apart (its shadows traced): only the rest is claimed.
    let sky = plan(&small(""), &Request::default()).0;
    let c = choice(&sky, "light near the fur's horizon");
    assert!(c.reason.contains("% of the light is shaded by the virtual sphere") && !c.reason.contains("100 % of the light"), "{}", c.reason);
    // Hair with no skin facing the camera: nothing to estimate, and it says so.
    let mut bare = small("");
    bare.skin.positions.clear();
    bare.skin.triangles.clear();
    bare.skin.normals.clear();
    let p = plan(&bare, &Request::default()).0;
    let c = choice(&p, "light near the fur's horizon");
    assert!(c.tolerance.is_none() && c.reason.contains("nothing to estimate"), "{c:?}");
    assert!(p.table().contains("| not estimated |"), "{}", p.table());
}

/// A sky of radiance `sky` and a wall of light of radiance 20 from elevations `lo` to `hi`
/// degrees, 60 degrees wide.
fn window(lo: f32, hi: f32, sky: f32) -> hairbake::environment::LatLong {
    hairbake::environment::LatLong::from_fn(256, 128, |d| {
        let (e, a) = (d.z.clamp(-1.0, 1.0).asin().to_degrees(), d.y.atan2(d.x).to_degrees());
        if (lo..hi).contains(&e) && a.abs() < 30.0 { Vec3::splat(20.0) } else { Vec3::splat(sky) }
    })
}

#[test]
fn light_near_the_furs_horizon_over_the_target_is_shaded_apart_as_broad_lights() {
    use hairbake::plan::HORIZON_TARGET;
    let mut scene = small("");
    scene.environment = window(0.0, 15.0, 0.5);
    // Left to the virtual sphere, the window on a dim sky claims more than the target (and it is
    // no compact region: 0.27 sr).
    let mut off = scene.clone();
    off.lights = hairbake::scene::desc::LightsDesc::Off;
    let (alone, _) = plan(&off, &Request::default());
    let before = choice(&alone, "light near the fur's horizon").tolerance.unwrap();
    assert!(before > HORIZON_TARGET && choice(&alone, "lights").decision == "off", "{}", alone.table());
    // Planned: broad lights take it, and what the virtual sphere is left claims under the target.
    let (p, _) = plan(&scene, &Request::default());
    let lights = choice(&p, "lights");
    assert!(lights.decision.starts_with("on, ") && lights.reason.starts_with("the light near the fur's horizon calls for broad regions"), "{}", p.table());
    assert!(lights.reason.contains(&format!("it claims {:.1} %", 100.0 * before)), "{}", lights.reason);
    let after = choice(&p, "light near the fur's horizon").tolerance.unwrap();
    assert!(after <= HORIZON_TARGET && after <= before - hairbake::plan::HORIZON_GAIN.1, "{after} from {before}\n{}", p.table());
    // The window's light above the sky behind it (the sky's own stays in the residual).
    assert!(!p.lights.is_empty() && p.light_share > 0.4, "{}", p.table());
    for l in &p.lights {
        let e = l.direction.z.asin().to_degrees();
        assert!(l.solid_angle <= 0.5 && (-1.0..16.0).contains(&e), "{l:?}");
    }
    // Applied, a session of the planned scene as written shades the same lights.
    let mut planned = scene.clone();
    p.apply(&mut planned);
    assert_eq!(Session::new(planned, &Planning::AsWritten).lights(), &p.lights[..]);
    assert_eq!(Session::new(scene.clone(), &Planning::Plan(Request::default())).lights(), &p.lights[..]);
    // With a sun too, the sun stays a compact light and the broad regions are taken from what
    // it leaves.
    let mut sunny = scene.clone();
    let sun = Vec3::new(-0.5, -0.4, 0.75).normalize();
    let wall = window(0.0, 15.0, 0.5);
    sunny.environment = hairbake::environment::LatLong::from_fn(256, 128, |d| if d.dot(sun) > 2f32.to_radians().cos() { Vec3::splat(600.0) } else { wall.lookup(d) });
    let (p, _) = plan(&sunny, &Request::default());
    let lights = choice(&p, "lights");
    assert!(lights.reason.contains("calls for broad regions") && lights.reason.contains("the 1 compact ones kept"), "{}", p.table());
    assert!(p.lights.len() >= 2 && p.lights[0].direction.dot(sun) > 0.999, "{:?}", p.lights);
    assert!(p.lights[1..].iter().all(|l| l.direction.z.asin().to_degrees() < 16.0), "{:?}", p.lights);
    let mut planned = sunny.clone();
    p.apply(&mut planned);
    assert_eq!(Session::new(planned, &Planning::AsWritten).lights(), &p.lights[..]);
    // The same wall high above a black ground and sky lights the fur from near its zenith: it
    // claims little, and no broad lights are taken.
    let mut high = small("");
    high.environment = window(60.0, 80.0, 0.0);
    let (p, _) = plan(&high, &Request::default());
    assert!(choice(&p, "light near the fur's horizon").tolerance.unwrap() <= HORIZON_TARGET, "{}", p.table());
    assert!(!choice(&p, "lights").reason.contains("broad"), "{}", p.table());
}
