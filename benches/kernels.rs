//! Kernels and the whole frame, measured with divan: `cargo bench --bench kernels`.
//!
//! - `visibility`: one evaluation of the occlusion model (free function and prepared occluder);
//! - `lookup`: one bilinear lookup in a prefiltered map;
//! - `shade_hair`: one Kajiya-Kay hair sample for K = 4, 8, 16 shading normals;
//! - `prefilter`: the kernels for a 256x128 and a 2048x1024 environment;
//! - `hair_rays`: rays/s of the all-crossings traversal through a 10k-strand groom;
//! - `reference_sample`: one Monte Carlo sample of the reference (without its rays);
//! - `skin_source` and `frame`: the default scene at a reduced strand count (the full frame is
//!   measured by `hairbake render`, which prints each stage).
//!
//! Compare figures within one run only: the machines are shared and noisy.

use divan::{Bencher, black_box};
use hairbake::environment::LatLong;
use hairbake::environment::prefilter::{self, Params, Prefiltered};
use hairbake::glam::Vec3;
use hairbake::occlusion::{Occluder, visibility};
use hairbake::scene;
use hairbake::shading::{HairPoint, Material, shade_hair};

fn main() {
    divan::main();
}

/// A deterministic spread of unit directions (a spherical Fibonacci set).
fn directions(n: u32) -> Vec<Vec3> {
    hairbake::sampling::fibonacci_directions(n)
}

fn sky_env(height: usize) -> LatLong {
    let sky = scene::sky(&scene::desc::SkyDesc::default());
    sky.render(2 * height, height)
}

fn prefiltered() -> Prefiltered {
    prefilter::prefilter(&sky_env(128), Params::default())
}

#[divan::bench]
fn visibility_free_function(b: Bencher) {
    let dirs = directions(1024);
    b.counter(dirs.len()).bench(|| {
        dirs.iter().map(|&l| visibility(black_box(Vec3::Z), black_box(0.6), l, 2.0, 0.4)).sum::<f32>()
    });
}

#[divan::bench]
fn visibility_prepared(b: Bencher) {
    let dirs = directions(1024);
    let o = Occluder::new(Vec3::Z, 0.6, 2.0, 0.4);
    b.counter(dirs.len()).bench(|| dirs.iter().map(|&l| black_box(&o).visibility(l)).sum::<f32>());
}

#[divan::bench]
fn lookup(b: Bencher) {
    let pre = prefiltered();
    let dirs = directions(1024);
    b.counter(dirs.len()).bench(|| dirs.iter().map(|&d| black_box(&pre).specular(d)).sum::<Vec3>());
}

#[divan::bench(args = [4, 8, 16])]
fn shade_hair_sample(b: Bencher, k: u32) {
    let pre = prefiltered();
    let material = Material { diffuse: Vec3::splat(0.6), specular: Vec3::splat(0.3), normals: k };
    let occlusion = hairbake::occlusion::Params { rho: 2.0, inner_radius: 0.4 };
    let dirs = directions(256);
    b.counter(dirs.len()).bench(|| {
        dirs.iter()
            .map(|&t| {
                let p = HairPoint { tangent: t, view: Vec3::new(0.0, -0.9, 0.43), n_o: Vec3::Z, h_o: 0.7, phase: 0.1 };
                shade_hair(&pre, &material, &occlusion, &p).total()
            })
            .sum::<Vec3>()
    });
}

#[divan::bench(args = [128, 1024], sample_count = 3, sample_size = 1)]
fn prefilter_environment(b: Bencher, height: usize) {
    let env = sky_env(height);
    b.bench(|| prefilter::prefilter(&env, Params::default()));
}

fn small_scene(strands: u32) -> scene::Scene {
    let (mut desc, base) = scene::load(scene::DEFAULT_SCENE).unwrap();
    if let scene::desc::HairDesc::Groom(g) = &mut desc.hair {
        g.strands = strands;
    }
    scene::build(&desc, &base, "bench").unwrap()
}

#[divan::bench(sample_count = 5, sample_size = 1)]
fn skin_source_10k_strands(b: Bencher) {
    let scene = small_scene(10_000);
    b.bench(|| hairbake::pipeline::skin_source(&scene));
}

#[divan::bench(sample_count = 5, sample_size = 1)]
fn frame_10k_strands_1024x768(b: Bencher) {
    let scene = small_scene(10_000);
    let (attributes, _, _, _) = hairbake::pipeline::skin_source(&scene);
    let mut session = hairbake::pipeline::Session::new(scene, &hairbake::pipeline::Planning::AsWritten);
    session.use_bake(attributes, None);
    session.environment();
    let view = session.view();
    b.bench(|| session.frame(None, &view, &|_, _, _| {}));
}

/// Hair rays: all-crossings traversal from CPs of a 10k-strand groom (transmittance as in the
/// bake); the counter is rays, so divan reports rays/s.
#[divan::bench(sample_count = 5)]
fn hair_rays_10k_strands(b: Bencher) {
    let scene = small_scene(10_000);
    let bvh = hairbake::accel::HairBvh::new(&scene.hair);
    let dirs = directions(64);
    let origins: Vec<Vec3> = (0..256).map(|i| scene.hair.points[(i * 7919) % scene.hair.n_points()]).collect();
    b.counter(origins.len() * dirs.len()).bench(|| {
        let mut sum = 0.0f32;
        for &o in &origins {
            for &d in &dirs {
                let ray = hairbake::bake::transmittance::Ray { origin: o, dir: d, tmin: 0.01, tmax: f32::INFINITY };
                sum += hairbake::bake::transmittance::through_hair(black_box(&bvh), ray, 0.85, |_, _| false).0;
            }
        }
        sum
    });
}

/// One reference sample of a hair point: the Monte Carlo estimator with a constant visibility
/// (the ray-traced cost is `hair_rays` x 3 on top).
#[divan::bench]
fn reference_sample(b: Bencher) {
    let env = sky_env(256);
    let sampler = hairbake::shading::reference::EnvSampler::new(&env);
    let light = hairbake::shading::reference::Lighting { env: &env, sampler: &sampler, exponent: 60.0 };
    let material = Material { diffuse: Vec3::splat(0.7), specular: Vec3::splat(0.3), normals: 8 };
    let p = HairPoint { tangent: Vec3::X, view: Vec3::new(0.2, 0.9, 0.4).normalize(), n_o: Vec3::Z, h_o: 0.5, phase: 0.0 };
    b.counter(64u32).bench(|| hairbake::shading::reference::integrate_hair(&light, &material, black_box(&p), 64, 7, |_| 1.0));
}
