//! Whole-pipeline properties on the built-in scene and on a real light probe.

mod common;

use hairbake::environment::{LatLong, load, prefilter};
use hairbake::glam::{DVec3, Vec3};
use hairbake::pipeline::{Planning, Session};
use hairbake::shading::{HairPoint, shade_hair};
use std::path::Path;

fn small_default(strands: u32) -> hairbake::scene::Scene {
    common::default_scene(strands, 64, 48)
}

#[test]
fn hair_is_darker_near_the_skin() {
    let scene = small_default(500);
    let (attributes, thickness, _, _) = hairbake::pipeline::skin_source(&scene);
    assert!(thickness > 0.05 && thickness < 0.3, "layer thickness {thickness}");
    let env = prefilter::prefilter(&LatLong::constant(32, 16, Vec3::ONE), scene.prefilter);
    let (mut root_sum, mut tip_sum) = (0.0, 0.0);
    for s in 0..scene.hair.n_strands() {
        let r = scene.hair.range(s);
        let (root, tip) = (r.start, r.end - 1);
        // Roots sit on the skin: h_O = r there.
        assert!((attributes.h_o[root] - scene.occlusion.inner_radius).abs() < 1e-3, "strand {s}");
        let shade = |i: usize| {
            let p = HairPoint { tangent: Vec3::X, view: Vec3::Y, n_o: attributes.n_o[i], h_o: attributes.h_o[i], phase: 0.0 };
            shade_hair(&env, &scene.material, &scene.occlusion, &p).total().x
        };
        root_sum += shade(root);
        tip_sum += shade(tip);
    }
    assert!(root_sum < 0.6 * tip_sum, "roots {root_sum} vs tips {tip_sum}");
}

#[test]
fn every_attribute_is_finite_and_in_range() {
    let scene = small_default(2000);
    let (a, _, _, _) = hairbake::pipeline::skin_source(&scene);
    assert_eq!(a.len(), scene.hair.n_points());
    for (n, h) in a.n_o.iter().zip(&a.h_o) {
        assert!((n.length() - 1.0).abs() < 1e-5 && (0.0..=1.0).contains(h));
    }
}

/// Brute-force cosine-power integral of a full-resolution map around `d`, f64, normalised by the
/// kernel's own discrete integral.
fn brute_force(env: &LatLong, d: Vec3, power: f64) -> DVec3 {
    let d = d.as_dvec3();
    let (mut sum, mut norm) = (DVec3::ZERO, 0.0);
    for y in 0..env.height {
        let w = f64::from(env.texel_solid_angle(y));
        for x in 0..env.width {
            let c = env.texel_direction(x, y).as_dvec3().dot(d);
            if c > 0.0 {
                let k = c.powf(power) * w;
                sum += env.texels[y * env.width + x].as_dvec3() * k;
                norm += k;
            }
        }
    }
    sum / norm
}

/// Worst relative error of the prefiltered lookups against brute force, over 200 directions
/// spread over the sphere (a Fibonacci lattice), and at the maps' own texel centres.
fn prefilter_errors(env: &LatLong, params: prefilter::Params) -> [f64; 4] {
    let pre = prefilter::prefilter(env, params);
    let mut worst = [0.0f64; 4];
    let rel = |got: Vec3, expect: DVec3| (got.as_dvec3() - expect).length() / expect.length().max(1e-6);
    for i in 0..200 {
        let z = 1.0 - 2.0 * (i as f64 + 0.5) / 200.0;
        let a = i as f64 * 2.399_963_229_728_653;
        let d = DVec3::new((1.0 - z * z).sqrt() * a.cos(), (1.0 - z * z).sqrt() * a.sin(), z).as_vec3();
        worst[0] = worst[0].max(rel(pre.diffuse(d), brute_force(env, d, 1.0)));
        worst[1] = worst[1].max(rel(pre.specular(d), brute_force(env, d, f64::from(params.exponent))));
    }
    for (k, map, power) in [(2, &pre.diffuse, 1.0), (3, &pre.specular, f64::from(params.exponent))] {
        for face in 0..6 {
            for j in (1..=map.size).step_by(3) {
                for i in (1..=map.size).step_by(5) {
                    let d = hairbake::environment::cube::CubeMap::texel_direction(map.size, face, i, j);
                    worst[k] = worst[k].max(rel(map.texel(face, i, j), brute_force(env, d, power)));
                }
            }
        }
    }
    worst
}

#[test]
#[cfg_attr(not(shared_data), ignore = "needs ../shared/data/probes/grace.hdr, absent here")]
fn prefiltered_real_probe_matches_brute_force_integration() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/probes/grace.hdr");
    let env = load::load(&path).unwrap();
    let coarse = prefilter_errors(&env, prefilter::Params { diffuse_size: 16, specular_size: 32, exponent: 40.0 });
    let fine = prefilter_errors(&env, prefilter::Params { diffuse_size: 32, specular_size: 64, exponent: 40.0 });
    eprintln!("worst relative errors [diffuse lookup, specular lookup, diffuse texel, specular texel]: faces 16/32 {coarse:?}, 32/64 {fine:?}");
    // The README's figures, as bounds. At texel centres only the working-copy downsampling
    // separates the maps from brute force (measured 5e-8 diffuse, 1.5e-5 specular).
    assert!(coarse[2] < 1e-6 && coarse[3] < 5e-5, "{coarse:?}");
    // Between texels bilinear interpolation adds error where a bright window crosses the
    // kernel's horizon (a kink in the filtered field): measured 9.7 % and 8.2 % at faces 16/32,
    // 2.6 % and 1.7 % at 32/64.
    assert!(coarse[0] < 0.10 && coarse[1] < 0.085, "{coarse:?}");
    assert!(fine[0] < 0.03 && fine[1] < 0.02, "{fine:?}");
}

/// A lat-long map of 2 + w (per channel: 2 + w.x, 2 + w.y, 2 + w.z), its texel directions from
/// the documented layout (row 0 at the zenith, theta = pi (y + 1/2) / H, phi = 2 pi (x + 1/2) / W
/// - pi), not from the code under test.
fn linear_sky(width: usize, height: usize) -> LatLong {
    let mut texels = Vec::with_capacity(width * height);
    for y in 0..height {
        for x in 0..width {
            let theta = std::f64::consts::PI * (y as f64 + 0.5) / height as f64;
            let phi = std::f64::consts::TAU * (x as f64 + 0.5) / width as f64 - std::f64::consts::PI;
            let w = DVec3::new(theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos());
            texels.push((DVec3::splat(2.0) + w).as_vec3());
        }
    }
    LatLong { width, height, texels, rotation: 0.0 }
}

#[test]
fn the_prefilter_of_a_linear_sky_has_its_closed_form() {
    // For L(w) = 2 + a.w and the normalised lobe (p + 1)/(2 pi) max(0, n.w)^p, the integral is
    // 2 + a.n (p + 1)/(p + 2): a.w splits into (a.n)(n.w) and a part odd about n. Diffuse is
    // p = 1 (2 + 2/3 a.n). Independent of the prefilter's own sums and of brute_force above.
    let env = linear_sky(256, 128);
    let exponent = 40.0f32;
    let pre = prefilter::prefilter(&env, prefilter::Params { diffuse_size: 16, specular_size: 32, exponent });
    let p = f64::from(exponent);
    let mut worst = [0.0f64; 2];
    for i in 0..200 {
        let z = 1.0 - 2.0 * (i as f64 + 0.5) / 200.0;
        let a = i as f64 * 2.399_963_229_728_653;
        let n = DVec3::new((1.0 - z * z).sqrt() * a.cos(), (1.0 - z * z).sqrt() * a.sin(), z);
        let rel = |got: Vec3, expect: DVec3| ((got.as_dvec3() - expect) / expect).abs().max_element();
        worst[0] = worst[0].max(rel(pre.diffuse(n.as_vec3()), DVec3::splat(2.0) + n * (2.0 / 3.0)));
        worst[1] = worst[1].max(rel(pre.specular(n.as_vec3()), DVec3::splat(2.0) + n * ((p + 1.0) / (p + 2.0))));
    }
    // A smooth field: the maps' bilinear interpolation and the working copy cost well under 1 %
    // (a wrong normalisation, kernel power or orientation costs tens of percent).
    assert!(worst[0] < 0.01 && worst[1] < 0.01, "worst relative error diffuse {} specular {}", worst[0], worst[1]);
}

/// A CI that mounts the shared data says so (`HAIRBAKE_EXPECT_DATA=1`): then its absence is a
/// failure, not a list of ignored tests.
#[test]
fn the_shared_data_is_there_when_it_is_expected() {
    let expected = std::env::var("HAIRBAKE_EXPECT_DATA").is_ok_and(|v| v == "1");
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/probes/grace.hdr");
    assert!(!expected || path.exists(), "HAIRBAKE_EXPECT_DATA=1 but {} is absent", path.display());
    assert_eq!(cfg!(shared_data), path.exists(), "build.rs saw another ../shared/data: cargo clean -p hairbake");
}

#[test]
fn degenerate_strands_render_without_nan() {
    // One-CP strands, coincident CPs, a strand along the view axis, a strand through the eye and
    // a strand crossing the near plane: all drawn (or skipped) without NaN in the frame.
    let mut scene = small_default(0);
    let eye = scene.view.camera.eye;
    let towards = (scene.view.camera.target - eye).normalize();
    let strands = vec![
        vec![Vec3::new(0.0, 0.0, 0.4)],
        vec![Vec3::new(0.2, 0.0, 0.4); 5],
        vec![Vec3::new(0.3, 0.0, 0.4), Vec3::new(0.3, 0.0, 0.4), Vec3::new(0.3, 0.0, 0.5), Vec3::new(0.3, 0.0, 0.5)],
        vec![eye + towards * 2.0, eye + towards * 2.5, eye + towards * 3.0],
        vec![eye - towards * 0.5, eye, eye + towards * 0.5, eye + towards * 1.0],
        vec![eye + towards * 1e-4 + Vec3::X * 0.01, eye + towards * 1e-2, eye + towards + Vec3::Z * 0.1],
        vec![],
    ];
    scene.hair = hairbake::strands::Hair::from_strands(&strands, 0.01);
    let (attributes, _, _, _) = hairbake::pipeline::skin_source(&scene);
    assert!(attributes.n_o.iter().all(|n| n.is_finite()) && attributes.h_o.iter().all(|h| h.is_finite()));
    let mut session = Session::new(scene, &Planning::AsWritten);
    session.use_bake(attributes, None);
    let (frame, _) = session.frame(None, &session.view(), &|_, _, _| {});
    assert!(frame.pixels.iter().flatten().all(|v| v.is_finite()), "NaN or inf in the frame");
}

#[test]
fn a_bake_is_refused_for_other_skin_or_occlusion_and_kept_for_camera_light_and_shading() {
    let json = |extra: &str| format!(r#"{{"hair": {{"groom": {{"strands": 400}}}}, "image": {{"width": 48, "height": 36}}{extra}}}"#);
    let base = common::scene_from(&json(""));
    let never = std::sync::atomic::AtomicBool::new(false);
    let (bake, _) = Session::new(base, &Planning::AsWritten).bake(&Default::default(), None, &|_, _| {}, &never).unwrap();
    let bytes = hairbake::bake::file::encode(&bake);
    let load = |extra: &str| Session::new(common::scene_from(&json(extra)), &Planning::AsWritten).load_bake(&bytes).map(|_| ());
    for refused in [r#", "skin": {"torus": {"minor_radius": 0.37}}"#, r#", "occlusion": {"rho": 3}"#, r#", "occlusion": {"inner_radius": 0.3}"#] {
        let e = load(refused).expect_err(refused).to_string();
        assert!(e.contains("re-bake"), "{refused}: {e}");
    }
    for kept in [
        r#", "camera": {"eye": [1.0, -3.0, 2.0], "fov_deg": 30}"#,
        r#", "environment": {"sky": {"sun_radius_deg": 0}}"#,
        r#", "shading": {"diffuse": [0.5, 0.4, 0.3], "specular_exponent": 30}"#,
    ] {
        assert!(load(kept).is_ok(), "{kept}: {:?}", load(kept));
    }
}

#[test]
fn the_frame_loop_traces_no_rays() {
    // The README's promise that a frame only shades and rasterises (rays are the bake's and the
    // reference's): the renderer and the seed's shader do not name the tracer or its BVHs. A
    // source check, because a ray traced there would be correct, only slow.
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let files = ["render/mod.rs", "render/raster.rs", "render/camera.rs", "render/output.rs", "shading/mod.rs", "shading/prefiltering.rs"];
    for f in files {
        let text = std::fs::read_to_string(root.join(f)).unwrap();
        for name in ["transmittance", "HairBvh", "SkinBvh", "raytrace", "for_each_crossing"] {
            assert!(!text.contains(name), "src/{f} mentions {name}");
        }
    }
}

#[test]
fn bare_skin_is_as_bright_as_skin_under_a_single_strand() {
    // Without strands nothing occludes the skin; the model's visibility inside a sphere of hair
    // (exp(-rho (1 - r)), 0.30 by default) made the bare torus 6x too dark. Under one strand the
    // calibration traces the skin's shadow on itself too (the torus's hole), which the bare
    // skin's visibility of 1 leaves out: about 5 % brighter.
    let mean_skin = |strands: u32| {
        let session = Session::new(small_default(strands), &Planning::Plan(Default::default()));
        let (bake, _) = session.bake(&Default::default(), None, &|_, _| {}, &std::sync::atomic::AtomicBool::new(false)).unwrap();
        let mut session = session;
        session.load_bake(&hairbake::bake::file::encode(&bake)).unwrap();
        let (frame, _) = session.frame(None, &session.view(), &|_, _, _| {});
        let covered: Vec<f64> = frame.pixels.iter().filter(|p| p[3] > 0.99).map(|p| f64::from(p[0] + p[1] + p[2])).collect();
        covered.iter().sum::<f64>() / covered.len() as f64
    };
    let (bare, one) = (mean_skin(0), mean_skin(1));
    assert!(bare >= one && bare < 1.08 * one, "bare skin {bare}, under one strand {one}");
}

#[test]
fn a_bake_whose_strands_have_other_lengths_names_the_first_one() {
    // Same totals, one CP moved from strand 3 to strand 4 (a damaged or crafted file whose hash
    // still matches): the error names the strand, not two equal totals.
    let scene = small_default(20);
    let session = Session::new(scene.clone(), &Planning::AsWritten);
    let (mut bake, _) = session.bake(&Default::default(), None, &|_, _| {}, &std::sync::atomic::AtomicBool::new(false)).unwrap();
    bake.starts[4] -= 1;
    let e = hairbake::pipeline::bake_for_scene(&hairbake::bake::file::encode(&bake), &scene).unwrap_err();
    let n = scene.hair.range(3).len();
    assert_eq!(e.to_string(), format!("strand 3 has {} control points in the bake and {n} in the scene: re-bake", n - 1));
}

#[test]
#[cfg_attr(not(shared_data), ignore = "needs ../shared/data/probes/, absent here")]
fn lights_taken_out_of_real_probes_and_their_residuals_integrate_to_the_probe() {
    use hairbake::environment::lights::{ExtractOptions, extract};
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/probes");
    let mut probes: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|e| e == "hdr" || e == "exr")).collect();
    probes.sort();
    assert!(!probes.is_empty());
    let integral = |m: &hairbake::environment::LatLong| {
        let mut s = glam::DVec3::ZERO;
        for y in 0..m.height {
            for x in 0..m.width {
                s += m.texels[y * m.width + x].as_dvec3() * f64::from(m.texel_solid_angle(y));
            }
        }
        s
    };
    for path in probes {
        let env = load::load(&path).unwrap();
        let (lights, residual) = extract(&env, &ExtractOptions::default());
        assert_eq!(residual.is_none(), lights.is_empty(), "{}: a residual exactly when there are lights", path.display());
        let residual = residual.unwrap_or_else(|| env.clone());
        let shares: Vec<String> = lights.iter().map(|l| format!("{:.1} % in {:.4} sr", 100.0 * l.share, l.solid_angle)).collect();
        eprintln!("{}: {} light(s) {shares:?}", path.file_name().unwrap().to_string_lossy(), lights.len());
        let (before, after) = (integral(&env), integral(&residual) + lights.iter().map(|l| l.power).sum::<glam::DVec3>());
        for c in 0..3 {
            assert!((before[c] - after[c]).abs() <= 1e-9 * before[c], "{}: channel {c}", path.display());
        }
        for l in &lights {
            assert!(l.solid_angle <= 0.05 && l.share >= 0.05 && l.direction.is_normalized(), "{l:?}");
        }
        if lights.is_empty() {
            assert!(residual == env, "{}: nothing taken, the residual is the probe", path.display());
        }
    }
}

/// The real XGen groom (`../shared/data/grooms/sphere_xgen.xpd`: 242 Spline primitives of 5
/// CVs grown on a Maya sphere of radius 1 at the origin, its limit surface 0.98-1.0 from the
/// centre). On a sphere skin of radius R the nearest point to p is R p/|p|, so the skin source
/// has N_O = p/|p| and the distance max(0, |p| - R) in closed form: the reader's CVs and the
/// short-hair path are checked against that, and the groom draws through a scene file.
#[test]
#[cfg_attr(not(shared_data), ignore = "needs ../shared/data/grooms/sphere_xgen.xpd, absent here")]
fn the_xgen_sphere_groom_has_the_sphere_s_nearest_normals_and_heights() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/grooms/sphere_xgen.xpd");
    let file = hairbake::strands::xgen::parse(&std::fs::read(&path).unwrap(), 1 << 20).unwrap();
    let hair = &file.hair;
    assert_eq!((hair.n_strands(), file.cvs, file.space, file.faces, file.faces_with_primitives), (242, 5, 1, 480, 242));
    let roots: Vec<f32> = (0..hair.n_strands()).map(|s| hair.strand(s)[0].length()).collect();
    assert!(roots.iter().all(|&d| (0.979..0.997).contains(&d)), "roots on the sphere's limit surface");
    assert!(hair.widths.iter().all(|&w| w == 0.1), "XGen's width 0.1, untapered");
    // Outwards: tips about twice the radius from the centre.
    assert!((0..hair.n_strands()).all(|s| hair.strand(s)[4].length() > 1.5));

    let radius = 0.985f32;
    let skin = hairbake::skin::Mesh::sphere(radius, 512, 256);
    let bvh = hairbake::accel::SkinBvh::new(&skin);
    let params = hairbake::bake::nearest_skin::Params { inner_radius: 0.4, layer_thickness: None };
    let out = hairbake::bake::nearest_skin::compute(hair, &skin, &bvh, params);
    let distance = |p: Vec3| (f64::from(p.length()) - f64::from(radius)).max(0.0);
    let thickness = hair.points.iter().map(|&p| distance(p)).fold(0.0, f64::max);
    // The mesh's chords sit up to R (1 - cos(pi / 256)) = 7.4e-5 inside the sphere.
    assert!((f64::from(out.layer_thickness) - thickness).abs() < 2e-4, "{} against {thickness}", out.layer_thickness);
    let (mut worst_angle, mut worst_h) = (0.0f64, 0.0f64);
    for (i, &p) in hair.points.iter().enumerate() {
        let n = out.attributes.n_o[i];
        worst_angle = worst_angle.max(f64::from(n.dot(p.normalize()).clamp(-1.0, 1.0)).acos().to_degrees());
        let h = 0.4 + 0.6 * (distance(p) / thickness).clamp(0.0, 1.0);
        worst_h = worst_h.max((f64::from(out.attributes.h_o[i]) - h).abs());
    }
    eprintln!("xgen sphere: worst N_O {worst_angle:.3} deg from p/|p|, worst h_O {worst_h:.2e} from the closed form");
    assert!(worst_angle < 0.5, "N_O {worst_angle} degrees from the sphere's normal");
    assert!(worst_h < 1e-3, "h_O {worst_h} from the closed form");

    // Through a scene file: the sphere as OBJ, the groom by path, a thinner width.
    let dir = tempfile::tempdir().unwrap();
    let mut obj = Vec::new();
    hairbake::skin::obj::write(&skin, &mut obj).unwrap();
    std::fs::write(dir.path().join("sphere.obj"), obj).unwrap();
    let scene = format!(
        r#"{{"skin": {{"obj": {{"path": "sphere.obj"}}}}, "hair": {{"xgen": {{"path": "{}", "width": 0.01}}}}, "image": {{"width": 64, "height": 48}}, "camera": {{"eye": [0, -5, 1], "target": [0, 0, 0]}}}}"#,
        path.display()
    );
    let desc = hairbake::scene::parse(&scene, "xgen test").unwrap();
    let scene = hairbake::scene::build(&desc, dir.path(), "xgen test").unwrap();
    assert_eq!(scene.hair.n_strands(), 242);
    assert!(scene.hair.widths.iter().all(|&w| w == 0.01));
    let mut session = hairbake::pipeline::Session::new(scene, &hairbake::pipeline::Planning::Plan(hairbake::plan::Request::default()));
    let (bake, _) = session.bake(&Default::default(), None, &|_, _| {}, &std::sync::atomic::AtomicBool::new(false)).unwrap();
    session.adopt(bake, None);
    let (frame, _) = session.frame(None, &session.view(), &|_, _, _| {});
    assert!(frame.pixels.iter().all(|p| p.iter().all(|v| v.is_finite())));
    assert!(frame.pixels.iter().any(|p| p[3] > 0.0), "something drawn");
}

#[test]
fn a_progress_report_that_unwinds_stops_the_frame_at_once() {
    // A cancelled job stops a draw by unwinding out of its progress callback: the unwind comes
    // out of `draw` with its own payload, no stage reports after it, and the shading left is
    // skipped (counted by a shader that counts its calls). Stopped at each stage in turn.
    use hairbake::bake::Attributes;
    use hairbake::render::{Geometry, Stage, draw};
    use hairbake::shading::{HairSample, Shader};
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicU64, Ordering};
    struct Stop;
    #[derive(Default)]
    struct Counting {
        hair: AtomicU64,
        skin: AtomicU64,
    }
    impl Shader for Counting {
        fn hair(&self, _: &HairSample) -> Vec3 {
            self.hair.fetch_add(1, Ordering::Relaxed);
            Vec3::splat(0.5)
        }
        fn skin(&self, _: usize, _: Vec3, _: Vec3) -> Vec3 {
            self.skin.fetch_add(1, Ordering::Relaxed);
            Vec3::splat(0.25)
        }
    }
    let scene = small_default(4000);
    let n = scene.hair.n_points();
    let attributes = Attributes { n_o: vec![Vec3::Z; n], h_o: vec![0.5; n] };
    let geometry = Geometry { hair: &scene.hair, skin: &scene.skin, opacity: scene.hair_opacity, environment: &scene.environment };
    let whole = Counting::default();
    let (frame, stats) = draw(&geometry, &attributes, &scene.view, &whole, &|_, _, _| {});
    let (all_hair, all_skin) = (whole.hair.load(Ordering::Relaxed), whole.skin.load(Ordering::Relaxed));
    assert_eq!((all_hair, all_skin), (stats.shaded_vertices, stats.shaded_skin_vertices));
    // Only the skin vertices a fragment that shows reads are shaded: fewer than all of them
    // (the torus's far side and its underside face away), but many at 4,000 strands.
    assert!(all_hair > 1000 && all_skin > 1000 && all_skin < scene.skin.positions.len() as u64, "{all_hair} {all_skin}");
    // On one thread the work done before the stop is a property of the code alone; on two, the
    // other thread shades on until it sees the stop, however long the machine's scheduler keeps
    // the reporting thread from setting it (a loaded host once let 9,102 of 24,576 skin
    // vertices through), so there only what follows from the stages' order is asserted.
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        for stop_at in [Stage::Skin, Stage::Raster, Stage::Shade] {
            let reports = Mutex::new(Vec::new());
            let progress = |stage: Stage, done: u64, total: u64| {
                reports.lock().unwrap().push((stage, done, total));
                if stage == stop_at {
                    std::panic::resume_unwind(Box::new(Stop));
                }
            };
            let counting = Counting::default();
            let out = pool.install(|| std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| draw(&geometry, &attributes, &scene.view, &counting, &progress))));
            let payload = out.err().unwrap_or_else(|| panic!("a draw stopped at {stop_at:?} came back"));
            assert!(payload.is::<Stop>(), "stopped at {stop_at:?}: another panic came out");
            let reports = reports.into_inner().unwrap();
            let first = reports.iter().position(|r| r.0 == stop_at).unwrap();
            assert_eq!(first, reports.len() - 1, "stopped at {stop_at:?}, reports went on: {reports:?}");
            let (hair, skin) = (counting.hair.load(Ordering::Relaxed), counting.skin.load(Ordering::Relaxed));
            let at_once = threads == 1;
            // The stages run in order: raster (cover), skin, shade (the hair).
            match stop_at {
                Stage::Raster => assert!(hair == 0 && skin == 0, "{threads} threads: {hair} {skin}"),
                Stage::Skin => assert!(hair == 0 && (!at_once || skin < all_skin / 4), "{threads} threads: {hair} {skin} of {all_skin}"),
                Stage::Shade => assert!((!at_once || hair < all_hair / 4) && skin == all_skin, "{threads} threads: {hair} of {all_hair}, {skin}"),
            }
        }
    }
    // And a draw not stopped shades and draws all of it again, the same.
    let again = Counting::default();
    assert_eq!(draw(&geometry, &attributes, &scene.view, &again, &|_, _, _| {}).0, frame);
    assert_eq!(again.hair.load(Ordering::Relaxed), all_hair);
}
