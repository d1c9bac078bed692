//! The ray-traced bake on scenes whose answer is known: a slab, a ball, a rotated scene, growing
//! K against a high-K reference, and agreement with the skin source on short dense fur.

mod common;

use hairbake::accel::{HairBvh, SkinBvh};
use hairbake::bake::raytrace::{Output, Params, bake};
use hairbake::glam::{Quat, Vec3};
use hairbake::skin::Mesh;
use hairbake::strands::Hair;
use std::sync::atomic::AtomicBool;

fn params(rays: u32) -> Params {
    Params {
        rays,
        ao_radius: f32::INFINITY,
        opacity: 0.5,
        occlusion: hairbake::occlusion::Params { rho: 2.0, inner_radius: 0.0 },
        direction_frame: Quat::IDENTITY,
    }
}

/// A skin far away from everything (the tests below want hair only).
fn no_skin() -> Mesh {
    Mesh::new(vec![Vec3::new(100.0, 100.0, 100.0), Vec3::new(101.0, 100.0, 100.0), Vec3::new(100.0, 101.0, 100.0)], vec![[0, 1, 2]])
        .unwrap()
}

fn run(hair: &Hair, skin: &Mesh, p: &Params) -> Output {
    bake(hair, skin, &SkinBvh::new(skin), &HairBvh::new(hair), p, &|_, _| {}, &AtomicBool::new(false)).unwrap()
}

/// A slab of straight strands along x: 21 x 11 strands over y in [-1, 1], z in [0, 0.5].
fn slab() -> Hair {
    let mut strands = Vec::new();
    for iz in 0..=10 {
        for iy in 0..=20 {
            let (y, z) = (-1.0 + 0.1 * iy as f32, 0.05 * iz as f32);
            strands.push((0..=20).map(|ix| Vec3::new(-1.0 + 0.1 * ix as f32, y, z)).collect());
        }
    }
    Hair::from_strands(&strands, 0.03)
}

fn cp(hair: &Hair, p: Vec3) -> usize {
    (0..hair.n_points()).min_by(|&a, &b| hair.points[a].distance(p).total_cmp(&hair.points[b].distance(p))).unwrap()
}

#[test]
fn slab_top_faces_out_and_sits_higher_than_its_middle() {
    let hair = slab();
    let out = run(&hair, &no_skin(), &params(256));
    let top = cp(&hair, Vec3::new(0.0, 0.0, 0.5));
    let middle = cp(&hair, Vec3::new(0.0, 0.0, 0.25));
    let n = out.attributes.n_o[top];
    assert!(n.angle_between(Vec3::Z) < 0.35, "top N_O {n}");
    assert!(out.attributes.h_o[top] > out.attributes.h_o[middle] + 0.1, "{} vs {}", out.attributes.h_o[top], out.attributes.h_o[middle]);
    assert!(out.fraction[top] > out.fraction[middle]);
    // The bottom faces down.
    let bottom = cp(&hair, Vec3::new(0.0, 0.0, 0.0));
    assert!(out.attributes.n_o[bottom].angle_between(Vec3::NEG_Z) < 0.35, "{}", out.attributes.n_o[bottom]);
}

#[test]
fn centre_of_a_dense_ball_is_dark_and_an_isolated_strand_is_open() {
    // Strands through a ball of radius 0.5: random chords, a few thousand of them.
    let mut strands = Vec::new();
    let mut seed = 99u64;
    let mut next = || {
        seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (seed >> 40) as f32 / (1u64 << 24) as f32
    };
    for _ in 0..3000 {
        let a = Vec3::new(next(), next(), next()) * 2.0 - Vec3::ONE;
        let b = Vec3::new(next(), next(), next()) * 2.0 - Vec3::ONE;
        if a.length() < 1.0 && b.length() < 1.0 {
            strands.push((0..6).map(|i| (a + (b - a) * (i as f32 / 5.0)) * 0.5).collect());
        }
    }
    // A lone strand far away, and a one-CP strand and coincident CPs next to it.
    strands.push(vec![Vec3::new(10.0, 0.0, 0.0), Vec3::new(10.0, 0.0, 0.2), Vec3::new(10.0, 0.0, 0.4)]);
    strands.push(vec![Vec3::new(12.0, 0.0, 0.0)]);
    strands.push(vec![Vec3::new(14.0, 0.0, 0.0); 3]);
    let hair = Hair::from_strands(&strands, 0.01);
    let out = run(&hair, &no_skin(), &params(128));
    let centre = cp(&hair, Vec3::ZERO);
    assert!(out.fraction[centre] < 0.1, "fraction at the centre {}", out.fraction[centre]);
    let lone = hair.range(hair.n_strands() - 3).start + 1;
    assert!(out.fraction[lone] > 0.99, "isolated strand {}", out.fraction[lone]);
    assert_eq!(out.attributes.h_o[lone], 1.0);
    // Open all round: no preferred direction, so N_O falls back to the (far) skin's normal
    // rather than the direction set's leftover imbalance.
    assert!(out.fallback_normals >= 1);
    // An AO radius inside the strand's width sees no hair at all (and must not panic).
    let tiny = run(&hair, &no_skin(), &Params { ao_radius: 1e-4, ..params(16) });
    assert!(tiny.fraction.iter().all(|&f| f == 1.0));
    for i in 0..hair.n_points() {
        assert!(out.attributes.n_o[i].is_finite() && (out.attributes.n_o[i].length() - 1.0).abs() < 1e-4);
        assert!((0.0..=1.0).contains(&out.attributes.h_o[i]));
    }
}

#[test]
fn rotating_the_scene_rotates_n_o_and_keeps_h_o() {
    // A patch of fur on a sphere, baked, then the same patch rotated and baked with the direction
    // set rotated alike. The two bakes sample the same relative directions, so they agree up to
    // rounding of the geometry (stated: mean angle < 0.5 degrees, mean |dh| < 1e-3).
    let skin = Mesh::sphere(1.0, 48, 24);
    let mut strands = Vec::new();
    for i in 0..400 {
        let z = 1.0 - 0.6 * (i as f32 + 0.5) / 400.0;
        let a = i as f32 * 2.399_963;
        let n = Vec3::new((1.0 - z * z).sqrt() * a.cos(), (1.0 - z * z).sqrt() * a.sin(), z);
        strands.push((0..6).map(|j| n * (1.0 + 0.04 * j as f32)).collect::<Vec<_>>());
    }
    let hair = Hair::from_strands(&strands, 0.01);
    let q = Quat::from_euler(hairbake::glam::EulerRot::XYZ, 0.7, -0.4, 1.9);
    let rotated_skin = Mesh::new(skin.positions.iter().map(|&p| q * p).collect(), skin.triangles.clone()).unwrap();
    let rotated_hair = Hair { points: hair.points.iter().map(|&p| q * p).collect(), ..hair.clone() };
    let p = Params { occlusion: hairbake::occlusion::Params { rho: 2.0, inner_radius: 0.4 }, ..params(64) };
    let a = run(&hair, &skin, &p);
    let b = run(&rotated_hair, &rotated_skin, &Params { direction_frame: q, ..p });
    let n = hair.n_points() as f32;
    let mean_angle: f32 = (0..hair.n_points()).map(|i| (q * a.attributes.n_o[i]).angle_between(b.attributes.n_o[i])).sum::<f32>() / n;
    let mean_dh: f32 = (0..hair.n_points()).map(|i| (a.attributes.h_o[i] - b.attributes.h_o[i]).abs()).sum::<f32>() / n;
    assert!(mean_angle < 0.5f32.to_radians(), "mean angle {} degrees", mean_angle.to_degrees());
    assert!(mean_dh < 1e-3, "mean |dh| {mean_dh}");
}

/// Mean N_O angle (radians) and mean |dh_O| of `out` against `reference`.
fn errors(out: &Output, reference: &Output) -> (f32, f32) {
    let n = out.attributes.len() as f32;
    let angle = (0..out.attributes.len()).map(|i| out.attributes.n_o[i].angle_between(reference.attributes.n_o[i])).sum::<f32>() / n;
    let dh = (0..out.attributes.len()).map(|i| (out.attributes.h_o[i] - reference.attributes.h_o[i]).abs()).sum::<f32>() / n;
    (angle, dh)
}

fn small_torus_fur(strands: u32) -> hairbake::scene::Scene {
    torus_fur(strands, 0.3, 10)
}

/// The built-in torus with `strands` strands of `length` and `cps` CPs each.
fn torus_fur(strands: u32, length: f32, cps: u32) -> hairbake::scene::Scene {
    let mut desc = common::default_desc(strands, 1024, 768, None);
    if let hairbake::scene::desc::HairDesc::Groom(g) = &mut desc.hair {
        g.length = length;
        g.cps_per_strand = cps;
    }
    hairbake::scene::build(&desc, std::path::Path::new("."), "test").unwrap()
}

#[test]
fn error_against_a_high_k_reference_falls_as_k_grows() {
    // Long fur (0.3) of 500 strands; reference K = 2048. Measured: K = 8, 32, 128 give mean
    // N_O errors of about 23, 8 and 3 degrees. Independent random rays would fall like
    // 1/sqrt(K), a factor 0.5 per 4x rays; the spiral's stratified rays do a little better. So
    // each 4x must at least cut both errors to 0.6x (a bake whose rays were correlated, or
    // whose noise did not average, stalls), and K = 128 must be under 5 degrees.
    let scene = small_torus_fur(500);
    let p = Params { occlusion: scene.occlusion, opacity: scene.hair_opacity, ..params(2048) };
    let reference = run(&scene.hair, &scene.skin, &p);
    let mut last = (f32::INFINITY, f32::INFINITY);
    for k in [8u32, 32, 128] {
        let e = errors(&run(&scene.hair, &scene.skin, &Params { rays: k, ..p }), &reference);
        eprintln!("K = {k}: mean N_O angle {:.2} degrees, mean |dh_O| {:.4}", e.0.to_degrees(), e.1);
        assert!(e.0 < 0.6 * last.0 && e.1 < 0.6 * last.1, "K = {k}: {e:?} not below 0.6 x {last:?}");
        last = e;
    }
    assert!(last.0 < 5f32.to_radians(), "K = 128: {} degrees", last.0.to_degrees());
}

#[test]
fn skin_and_ray_traced_sources_agree_on_short_dense_fur() {
    // Short dense fur: 0.08 long, 30,000 strands. Where both sources are valid they agree on the
    // occlusion normal (stated tolerance: mean angle under 25 degrees) and order heights alike
    // (the ray-traced h_O rises from root to tip on at least 90 % of strands).
    let scene = torus_fur(30_000, 0.08, 5);
    let (skin_attrs, _, _, _) = hairbake::pipeline::skin_source(&scene);
    let p = Params { occlusion: scene.occlusion, opacity: scene.hair_opacity, ..params(64) };
    let rt = run(&scene.hair, &scene.skin, &p);
    let n = scene.hair.n_points() as f32;
    let mean_angle = (0..scene.hair.n_points()).map(|i| skin_attrs.n_o[i].angle_between(rt.attributes.n_o[i])).sum::<f32>() / n;
    eprintln!("mean N_O angle between sources {:.1} degrees", mean_angle.to_degrees());
    assert!(mean_angle < 25f32.to_radians(), "mean angle {} degrees", mean_angle.to_degrees());
    let rising = (0..scene.hair.n_strands())
        .filter(|&s| {
            let r = scene.hair.range(s);
            rt.attributes.h_o[r.end - 1] > rt.attributes.h_o[r.start]
        })
        .count();
    assert!(rising as f32 >= 0.9 * scene.hair.n_strands() as f32, "{rising} of {} strands", scene.hair.n_strands());
}

#[test]
fn strided_bake_equals_the_full_bake_where_it_traces() {
    let scene = small_torus_fur(200);
    let p = Params { occlusion: scene.occlusion, ..params(16) };
    let (sb, hb) = (SkinBvh::new(&scene.skin), HairBvh::new(&scene.hair));
    let never = AtomicBool::new(false);
    let full = bake(&scene.hair, &scene.skin, &sb, &hb, &p, &|_, _| {}, &never).unwrap();
    let strided = hairbake::bake::raytrace::bake_strided(&scene.hair, &scene.skin, &sb, &hb, &p, 3, &|_, _| {}, &never).unwrap();
    let traced = hairbake::bake::raytrace::strided_points(&scene.hair, 3);
    assert!(traced.len() < scene.hair.n_points() / 2);
    for &i in &traced {
        let i = i as usize;
        assert_eq!(strided.attributes.n_o[i], full.attributes.n_o[i]);
        assert_eq!(strided.attributes.h_o[i], full.attributes.h_o[i]);
    }
    assert!(strided.attributes.n_o.iter().all(|n| (n.length() - 1.0).abs() < 1e-4));
    assert_eq!(strided.rays, traced.len() as u64 * 16);
    // Between traced CPs of a strand: the interpolation of the two.
    for w in traced.windows(2) {
        let (a, b) = (w[0] as usize, w[1] as usize);
        if scene.hair.strand_of_points_at(a) != scene.hair.strand_of_points_at(b) {
            continue;
        }
        for i in a + 1..b {
            let t = (i - a) as f32 / (b - a) as f32;
            let h = full.attributes.h_o[a] + (full.attributes.h_o[b] - full.attributes.h_o[a]) * t;
            assert!((strided.attributes.h_o[i] - h).abs() < 1e-6, "CP {i}");
            let n = (full.attributes.n_o[a].lerp(full.attributes.n_o[b], t)).normalize();
            assert!(strided.attributes.n_o[i].angle_between(n) < 1e-3, "CP {i}");
        }
    }
}

#[test]
fn cancelling_stops_the_bake() {
    // The flag is raised from the progress callback, in the middle of the bake.
    let hair = slab();
    let skin = no_skin();
    let cancel = AtomicBool::new(false);
    let calls = std::sync::atomic::AtomicU32::new(0);
    let r = bake(&hair, &skin, &SkinBvh::new(&skin), &HairBvh::new(&hair), &params(8), &|done, total| {
        calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        assert!(done < total, "the bake ran to the end");
        cancel.store(true, std::sync::atomic::Ordering::Relaxed);
    }, &cancel);
    assert_eq!(r.unwrap_err(), hairbake::bake::raytrace::Cancelled);
    assert!(calls.load(std::sync::atomic::Ordering::Relaxed) >= 1);
}

#[test]
fn where_every_ray_is_blocked_n_o_falls_back_to_the_nearest_skin_normal() {
    // A strand sealed inside a skin sphere of radius 1: the skin blocks every ray, the bent
    // vector vanishes, and N_O is the sphere's normal at the nearest point, (1, 0, 0) for CPs
    // on the x axis (to the mesh's facets: under 2 degrees at 64 x 32 segments).
    let skin = Mesh::sphere(1.0, 64, 32);
    let hair = Hair::from_strands(&[vec![Vec3::new(0.55, 0.0, 0.0), Vec3::new(0.6, 0.0, 0.0), Vec3::new(0.65, 0.0, 0.0)]], 0.01);
    let out = run(&hair, &skin, &params(64));
    assert_eq!(out.fallback_normals, 3);
    assert_eq!(out.skin_blocked, 3 * 64);
    for (i, n) in out.attributes.n_o.iter().enumerate() {
        assert!(n.angle_between(Vec3::X) < 2f32.to_radians(), "CP {i}: N_O {n}");
        assert_eq!(out.fraction[i], 0.0);
    }
}
