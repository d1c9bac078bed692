//! Calibration against traced rays: the skin visibility agrees with an independent brute-force
//! trace, the calibrated skin-source heights come closer to a ray-traced bake's than the seed's
//! linear map, the fitted density gives the model the traced first moment of visibility, a
//! denser groom calibrates darker, and nothing depends on the thread count.

mod common;

use hairbake::accel::{HairBvh, SkinBvh};
use hairbake::bake::calibrate::{self, HeightTable};
use hairbake::bake::transmittance::{self, Ray};
use hairbake::bake::{Source, raytrace};
use hairbake::glam::{Quat, Vec3};
use hairbake::pipeline::{BakeOptions, Planning, Session};
use hairbake::sampling::splitmix;
use hairbake::scene::Scene;
use std::sync::atomic::AtomicBool;

fn fur(strands: u32) -> Scene {
    common::scene_from(&format!(r#"{{"hair": {{"groom": {{"strands": {strands}}}}}, "skin": {{"torus": {{"segments_u": 128, "segments_v": 48}}}}}}"#))
}

fn bvhs(scene: &Scene) -> (SkinBvh, HairBvh) {
    (SkinBvh::new(&scene.skin), HairBvh::new(&scene.hair))
}

fn calibrated_skin(scene: &Scene) -> f32 {
    let (sb, hb) = bvhs(scene);
    calibrate::area_weighted_mean(&scene.skin, &calibrate::skin_vertex_visibility(&scene.skin, &sb, &hb, scene.hair_opacity, calibrate::SKIN_VERTEX_RAYS).visibility)
}

fn uniform(h: u64) -> f64 {
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Rays from points on the skin drawn by area with random numbers, `rays` directions uniform over
/// each point's hemisphere: `visit(V, direction, cos theta)` for each, traced independently of
/// the calibration.
fn skin_rays(scene: &Scene, points: usize, rays: usize, mut visit: impl FnMut(f64, Vec3, f64)) {
    let (sb, hb) = bvhs(scene);
    let mesh = &scene.skin;
    let areas: Vec<f64> = (0..mesh.triangles.len()).map(|t| f64::from(mesh.area(t))).collect();
    let total: f64 = areas.iter().sum();
    let contact = transmittance::skin_contact_of(mesh);
    for k in 0..points as u64 {
        let mut u = uniform(splitmix(k * 31 + 7)) * total;
        let t = areas.iter().position(|&a| {
            u -= a;
            u <= 0.0
        });
        let t = t.unwrap_or(areas.len() - 1);
        let (a, b) = (uniform(splitmix(k * 31 + 8)) as f32, uniform(splitmix(k * 31 + 9)) as f32);
        let s = a.sqrt();
        let bary = Vec3::new(1.0 - s, s * (1.0 - b), s * b);
        let (p, n) = (mesh.point(t, bary), mesh.smooth_normal(t, bary));
        let frame = Quat::from_rotation_arc(Vec3::Z, n);
        for j in 0..rays as u64 {
            let z = uniform(splitmix((k << 20) ^ (j * 2 + 1)));
            let phi = std::f64::consts::TAU * uniform(splitmix((k << 20) ^ (j * 2 + 2)));
            let r = (1.0 - z * z).max(0.0).sqrt();
            let d = frame * Vec3::new((r * phi.cos()) as f32, (r * phi.sin()) as f32, z as f32);
            let ray = Ray { origin: p, dir: d, tmin: contact, tmax: f32::INFINITY };
            visit(f64::from(transmittance::through_skin_and_hair(&sb, &hb, ray, contact, scene.hair_opacity, |_, _| false)), d, z);
        }
    }
}

/// `(1/pi) integral V max(0, n.w) dw` averaged over the skin by area, estimated independently of
/// the calibration (`skin_rays`, each weighted by its cosine), in f64.
fn brute_force_skin(scene: &Scene, points: usize, rays: usize) -> f64 {
    let (mut num, mut den) = (0.0f64, 0.0f64);
    skin_rays(scene, points, rays, |v, _, z| {
        num += v * z;
        den += z;
    });
    num / den
}

#[test]
fn the_calibrated_skin_visibility_matches_a_brute_force_trace() {
    for strands in [5_000, 20_000] {
        let scene = fur(strands);
        let calibrated = f64::from(calibrated_skin(&scene));
        let brute = brute_force_skin(&scene, 4096, 128);
        eprintln!("{strands} strands: calibrated {calibrated:.4}, brute force {brute:.4}");
        assert!((calibrated - brute).abs() < 0.02 * brute, "{strands} strands: calibrated {calibrated} against {brute}");
        // The model's own value on the skin, exp(-rho (1 - r)), is what the calibration replaces.
        let model = f64::from((-scene.occlusion.rho * (1.0 - scene.occlusion.inner_radius)).exp());
        assert!((model - brute).abs() > 0.05, "the uncalibrated model would already do: {model} vs {brute}");
    }
}

/// `(1/pi) integral V(w) light(w) max(0, n.w) dw` averaged over the skin by area, by brute force
/// (`skin_rays`: directions uniform over the hemisphere, pdf 1/2pi), in f64.
fn brute_force_skin_lit(scene: &Scene, points: usize, rays: usize, light: impl Fn(Vec3) -> f64) -> f64 {
    let mut sum = 0.0f64;
    skin_rays(scene, points, rays, |v, d, z| sum += 2.0 * v * light(d) * z);
    sum / (points * rays) as f64
}

#[test]
fn the_skin_shaded_through_its_lobe_about_its_bent_normal_comes_closer_to_a_brute_force_trace() {
    // Fur passes light along the skin's normal and stops it near the horizon, and a vertex's light
    // comes from where the fur is thinnest (its bent normal), not always along its normal. Under
    // three lights (a band around the horizon, grazing for the torus's top and underside; a cap
    // about the zenith; a cap about +x, head-on for one rim), each vertex's calibrated visibility
    // through the lobe about its bent normal is closer to the traced integral than through the
    // diffuse map about its normal (a visibility the same in every direction, which makes the
    // horizon-lit skin too bright).
    let scene = fur(20_000);
    let (sb, hb) = bvhs(&scene);
    let skin = calibrate::skin_vertex_visibility(&scene.skin, &sb, &hb, scene.hair_opacity, calibrate::SKIN_VERTEX_RAYS);
    assert!(skin.depth > 0.05 && skin.depth < calibrate::MAX_SKIN_DEPTH, "depth {}", skin.depth);
    assert_eq!(skin.bent.len(), scene.skin.positions.len());
    assert!(skin.bent.iter().zip(&scene.skin.normals).all(|(b, n)| (b.length() - 1.0).abs() < 1e-4 && b.dot(*n) > 0.0), "unit, in the normal's hemisphere");
    let lights: [(&str, fn(Vec3) -> bool); 3] = [("horizon", |d| d.z.abs() < 0.25), ("zenith", |d| d.z > 0.75), ("side", |d| d.x > 0.75)];
    for (name, light) in lights {
        let lit = |d: Vec3| if light(d) { 1.0f32 } else { 0.0 };
        let env = hairbake::environment::LatLong::from_fn(512, 256, |d| Vec3::splat(lit(d)));
        let shaded = |depth: f32, axes: &[Vec3]| {
            let map = hairbake::environment::prefilter::slab_lobe(&env, 16, depth);
            let values: Vec<f32> = skin.visibility.iter().zip(axes).map(|(&v, &a)| v * map.lookup(a).x).collect();
            f64::from(calibrate::area_weighted_mean(&scene.skin, &values))
        };
        let (diffuse, lobe) = (shaded(0.0, &scene.skin.normals), shaded(skin.depth, &skin.bent));
        let brute = brute_force_skin_lit(&scene, 2048, 128, |d| f64::from(lit(d)));
        eprintln!("{name}: slab depth {:.3}: brute force {brute:.4}, diffuse map {diffuse:.4}, lobe about the bent normal {lobe:.4}", skin.depth);
        assert!((lobe - brute).abs() < (diffuse - brute).abs(), "{name}: lobe {lobe}, diffuse map {diffuse}, brute force {brute}");
        if name == "horizon" {
            assert!(diffuse > 1.2 * brute, "the diffuse map was not too bright at the horizon: {diffuse} against {brute}");
            assert!(lobe - brute < 0.85 * (diffuse - brute), "horizon: lobe {lobe}, diffuse map {diffuse}, brute force {brute}");
        }
    }
}

#[test]
fn a_denser_groom_calibrates_darker() {
    let (sparse, dense) = (fur(6_000), fur(18_000));
    let (vs, vd) = (calibrated_skin(&sparse), calibrated_skin(&dense));
    assert!(vd < 0.9 * vs, "skin visibility: {vs} with 6k strands, {vd} with 18k");
    // And its skin's light comes from nearer the normal: a steeper lobe.
    let lobe = |scene: &Scene| {
        let (sb, hb) = bvhs(scene);
        calibrate::skin_vertex_visibility(&scene.skin, &sb, &hb, scene.hair_opacity, calibrate::SKIN_VERTEX_RAYS).depth
    };
    let (ls, ld) = (lobe(&sparse), lobe(&dense));
    assert!(ld > ls && ls > 0.0, "skin slab depth: {ls} with 6k strands, {ld} with 18k");
    // The skin source's calibrated fraction of every CP: the table at its exposure.
    let fractions = |scene: &Scene| {
        let (sb, hb) = bvhs(scene);
        let near = hairbake::bake::nearest_skin::nearest(&scene.hair, &scene.skin, &sb);
        let normals: Vec<Vec3> = near.iter().map(|n| n.0).collect();
        let e = hairbake::bake::exposure::exposure(&scene.hair, &normals, scene.hair_opacity);
        let params = raytrace::Params { rays: 32, ao_radius: f32::INFINITY, opacity: scene.hair_opacity, occlusion: scene.occlusion, direction_frame: Quat::IDENTITY };
        let table: HeightTable = calibrate::skin_source(&scene.hair, &scene.skin, &sb, &hb, &params, &e, &normals, &AtomicBool::new(false)).unwrap().0;
        e.iter().map(|&e| table.fraction(e)).collect::<Vec<f32>>()
    };
    let mean = |f: &[f32]| f.iter().map(|&v| f64::from(v)).sum::<f64>() / f.len() as f64;
    let (fs, fd) = (fractions(&sparse), fractions(&dense));
    assert!(mean(&fd) < 0.9 * mean(&fs), "mean calibrated fraction: {} sparse, {} dense", mean(&fs), mean(&fd));
    // The fraction grows from the roots to the tips.
    for (scene, f) in [(&sparse, &fs), (&dense, &fd)] {
        let ends: Vec<(f32, f32)> = (0..scene.hair.n_strands()).map(|s| { let r = scene.hair.range(s); (f[r.start], f[r.end - 1]) }).collect();
        let (roots, tips) = (mean(&ends.iter().map(|e| e.0).collect::<Vec<_>>()), mean(&ends.iter().map(|e| e.1).collect::<Vec<_>>()));
        assert!(tips > roots + 0.1, "roots {roots} tips {tips}");
    }
}

#[test]
fn calibrated_skin_source_heights_come_closer_to_a_ray_traced_bake() {
    let scene = fur(12_000);
    let bake = |source, calibrate| {
        let session = Session::new(scene.clone(), &Planning::AsWritten);
        let options = BakeOptions { source, rays: 64, calibrate, ..Default::default() };
        session.bake(&options, None, &|_, _| {}, &AtomicBool::new(false)).unwrap().0
    };
    let traced = bake(Source::Raytrace, false);
    let (linear, calibrated) = (bake(Source::Skin, false), bake(Source::Skin, true));
    let mean_dh = |b: &hairbake::bake::file::Bake| {
        b.attributes.h_o.iter().zip(&traced.attributes.h_o).map(|(a, t)| f64::from((a - t).abs())).sum::<f64>() / traced.attributes.len() as f64
    };
    let (dl, dc) = (mean_dh(&linear), mean_dh(&calibrated));
    eprintln!("mean |h_O - traced h_O|: linear map {dl:.4}, calibrated {dc:.4}");
    assert!(dc < 0.6 * dl, "calibrated {dc} against linear {dl}");
    // The bake says how it was calibrated, and the file keeps it.
    let c = calibrated.info.calibration;
    assert!(c.height_cps > 1000 && c.skin_points as usize == scene.skin.positions.len() && calibrated.skin.len() == scene.skin.positions.len() && c.skin().is_some(), "{c:?}");
    let back = hairbake::bake::file::decode(&hairbake::bake::file::encode(&calibrated), None).unwrap();
    assert_eq!(back.info.calibration, c);
    assert_eq!(linear.info.calibration, Default::default());
}

#[test]
fn calibration_is_deterministic_and_independent_of_the_thread_count() {
    let scene = fur(4_000);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let session = Session::new(scene.clone(), &Planning::Occlusion);
            session.bake(&BakeOptions::default(), None, &|_, _| {}, &AtomicBool::new(false)).unwrap().0
        })
    };
    let (one, two) = (run(1), run(2));
    assert!(one.info.calibration.skin().is_some());
    assert!(one == two, "the calibrated bake differs between 1 and 2 threads");
}

#[test]
fn a_render_refuses_a_bake_it_would_calibrate_differently() {
    let scene = fur(500);
    let uncalibrated = Session::new(scene.clone(), &Planning::AsWritten).bake(&BakeOptions::default(), None, &|_, _| {}, &AtomicBool::new(false)).unwrap().0;
    let mut planned = Session::new(scene.clone(), &Planning::Plan(Default::default()));
    let e = planned.load_bake(&hairbake::bake::file::encode(&uncalibrated)).unwrap_err();
    assert!(e.to_string().contains("not calibrated") && e.to_string().contains("re-bake"), "{e}");
    // Other occlusion settings are refused too.
    let mut other = scene.clone();
    other.occlusion.rho = 3.0;
    let mut session = Session::new(other, &Planning::AsWritten);
    let e = session.load_bake(&hairbake::bake::file::encode(&uncalibrated)).unwrap_err();
    assert!(e.to_string().contains("rho 2") && e.to_string().contains("re-bake"), "{e}");
    // A calibrated bake loads; one whose skin visibility misses a vertex is refused, naming both counts.
    let calibrated = Session::new(scene.clone(), &Planning::Occlusion).bake(&BakeOptions::default(), None, &|_, _| {}, &AtomicBool::new(false)).unwrap().0;
    let mut planned = Session::new(scene.clone(), &Planning::Plan(Default::default()));
    assert!(planned.load_bake(&hairbake::bake::file::encode(&calibrated)).is_ok());
    let mut short = calibrated.clone();
    short.skin.pop();
    short.skin_bent.pop();
    let e = planned.load_bake(&hairbake::bake::file::encode(&short)).unwrap_err();
    let n = scene.skin.positions.len();
    assert!(e.to_string().contains(&format!("{} vertices but the scene's skin has {n}", n - 1)), "{e}");
    // And an uncalibrated render refuses the calibrated bake rather than shade it with another rho.
    let request = hairbake::plan::Request { calibrate: false, ..Default::default() };
    let e = Session::new(scene.clone(), &Planning::Plan(request)).load_bake(&hairbake::bake::file::encode(&calibrated)).unwrap_err();
    assert!(e.to_string().contains("is calibrated (rho fitted to"), "{e}");
    // Without the plan's calibration asked for, the uncalibrated bake is fine.
    let request = hairbake::plan::Request { calibrate: false, ..Default::default() };
    assert!(Session::new(scene, &Planning::Plan(request)).load_bake(&hairbake::bake::file::encode(&uncalibrated)).is_ok());
}

/// Mean over `cps` sample CPs of the first moment of visibility about each CP's N_O, traced
/// through the strands and skin along `rays` random directions per CP (the bake's rules: skin
/// opaque, the CP's own two segments skipped), and the model's at the bake's h_O and rho along
/// the same directions.
fn brute_force_moments(scene: &Scene, bake: &hairbake::bake::file::Bake, cps: usize, rays: usize) -> (f64, f64) {
    let (sb, hb) = bvhs(scene);
    let owner = scene.hair.strand_of_points();
    let n = scene.hair.n_points();
    let occluder = |i: usize| hairbake::occlusion::Params { rho: bake.info.rho, inner_radius: bake.info.inner_radius }.occluder(bake.attributes.n_o[i], bake.attributes.h_o[i]);
    let (mut traced, mut model) = (0.0f64, 0.0f64);
    for c in 0..cps {
        let i = (uniform(splitmix(900 + c as u64)) * n as f64) as usize;
        let (p, tmin, own, n_o) = (scene.hair.points[i], scene.hair.widths[i].max(1e-6), owner[i], bake.attributes.n_o[i]);
        let o = occluder(i);
        for k in 0..rays {
            let z = 2.0 * uniform(splitmix((c * rays + k) as u64 * 2 + 1)) - 1.0;
            let phi = std::f64::consts::TAU * uniform(splitmix((c * rays + k) as u64 * 2 + 2));
            let r = (1.0 - z * z).max(0.0).sqrt();
            let d = Vec3::new((r * phi.cos()) as f32, (r * phi.sin()) as f32, z as f32);
            let v = if sb.blocks_from(p, d, tmin) {
                0.0
            } else {
                let ray = Ray { origin: p, dir: d, tmin, tmax: f32::INFINITY };
                transmittance::through_hair(&hb, ray, scene.hair_opacity, |s, j| s == own && (j as usize == i || j as usize + 1 == i)).0
            };
            let mu = f64::from(d.dot(n_o));
            traced += f64::from(v) * mu;
            model += f64::from(o.visibility(d)) * mu;
        }
    }
    let count = (cps * rays) as f64;
    (traced / count, model / count)
}

#[test]
fn the_fitted_density_gives_the_model_the_traced_first_moment() {
    let scene = fur(10_000);
    for source in [Source::Raytrace, Source::Skin] {
        let bake = |calibrate| {
            let options = BakeOptions { source, rays: 64, calibrate, ..Default::default() };
            Session::new(scene.clone(), &Planning::AsWritten).bake(&options, None, &|_, _| {}, &AtomicBool::new(false)).unwrap().0
        };
        let (seed, calibrated) = (bake(false), bake(true));
        let (traced, model) = brute_force_moments(&scene, &calibrated, 400, 256);
        let (_, seed_model) = brute_force_moments(&scene, &seed, 400, 256);
        let c = calibrated.info.calibration;
        eprintln!("{source:?}: rho {} fitted on {} CPs; first moment traced {traced:.4}, model {model:.4} (seed's rho {}: {seed_model:.4})", calibrated.info.rho, c.density_cps, scene.occlusion.rho);
        assert!((model - traced).abs() < 0.02 * traced, "{source:?}: model {model} against traced {traced}");
        assert!((seed_model - traced).abs() > 0.06 * traced, "{source:?}: the seed's rho would already do: {seed_model} against {traced}");
        // The bake's own record of the fit agrees with the independent trace.
        assert!(c.fitted_density() && (f64::from(c.traced_moment) - traced).abs() < 0.05 * traced, "{c:?} against {traced}");
        assert!((c.model_moment / c.traced_moment - 1.0).abs() < 0.01, "{c:?}");
    }
}
