//! The measuring stick and the ladder: the reference converges to its own answer and is
//! deterministic; it returns the furnace value; the seed's method approaches it as K and the
//! prefilter resolution grow.

mod common;

use common::scene_from;
use hairbake::bake::Attributes;
use hairbake::glam::Vec3;
use hairbake::measure::accuracy::{compare, hair_mask};
use hairbake::pipeline::{Planning, Session};
use hairbake::render::Frame;
use hairbake::scene::Scene;
use hairbake::shading::reference::{Options, Visibility};

/// The reference image of `scene`, shading with `attributes` if given (for `Visibility::Model`).
fn reference(scene: &Scene, attributes: Option<&Attributes>, options: &Options) -> Frame {
    let mut session = Session::new(scene.clone(), &Planning::AsWritten);
    if let Some(a) = attributes {
        session.use_bake(a.clone(), None);
    }
    session.reference(None, &session.view(), options, &|_, _, _| {}).0
}

/// The seed's method on `scene` as written, with `attributes`.
fn seed(scene: &Scene, attributes: &Attributes) -> Frame {
    let mut session = Session::new(scene.clone(), &Planning::AsWritten);
    session.use_bake(attributes.clone(), None);
    session.frame(None, &session.view(), &|_, _, _| {}).0
}

fn small() -> Scene {
    // A coarse torus: the reference shades skin vertices by Monte Carlo too.
    scene_from(r#"{"skin": {"torus": {"segments_u": 96, "segments_v": 32}}, "hair": {"groom": {"strands": 2000}}, "image": {"width": 128, "height": 96, "tessellation": 1}}"#)
}

fn traced(scene: &Scene, samples: u32, seed: u64) -> Frame {
    reference(scene, None, &Options { samples, seed, visibility: Visibility::Traced })
}

#[test]
fn the_reference_converges_to_its_own_answer_and_is_deterministic() {
    let scene = small();
    let mask = hair_mask(&scene);
    assert!(mask.iter().filter(|&&m| m).count() > 150);
    let truth = traced(&scene, 128, 1);
    let errors: Vec<f64> = [4, 16].iter().map(|&n| compare(&traced(&scene, n, 2), &truth, &mask).rmse).collect();
    eprintln!("reference errors at 4 and 16 samples against 128: {errors:?}");
    // Error^2 = s^2 (1/N + 1/128) for independent samples (the quasi-random sequence can only do
    // better): 4x the samples should take the error to at most 0.52 of itself; allow 25 %.
    let expect = ((1.0f64 / 16.0 + 1.0 / 128.0) / (1.0 / 4.0 + 1.0 / 128.0)).sqrt();
    assert!(errors[1] / errors[0] < 1.25 * expect, "errors {errors:?}: fell by {:.2}, expected about {expect:.2}", errors[1] / errors[0]);
    assert!(errors[1] < 0.15, "{errors:?}");
    // The same seed gives the same image; another seed another one.
    assert_eq!(traced(&scene, 4, 9).pixels, traced(&scene, 4, 9).pixels);
    assert_ne!(traced(&scene, 4, 9).pixels, traced(&scene, 4, 10).pixels);
}

#[test]
fn the_reference_returns_the_furnace_value() {
    // A white environment, rho = 0 and no inner sphere (nothing occludes in the model), the skin
    // of the same albedo as the hair's two terms together: every covered pixel is that albedo.
    let scene = scene_from(
        r#"{"hair": {"groom": {"strands": 800}}, "image": {"width": 64, "height": 48, "tessellation": 1, "background": "black"},
            "environment": {"sky": {"zenith": [1, 1, 1], "horizon": [1, 1, 1], "ground": [1, 1, 1], "sun_radius_deg": 0}},
            "occlusion": {"rho": 0, "inner_radius": 0},
            "shading": {"diffuse": [0.5, 0.3, 0.2], "specular": [0.2, 0.2, 0.2], "skin": [0.7, 0.5, 0.4]}}"#,
    );
    let n = scene.hair.n_points();
    let attributes = hairbake::bake::Attributes { n_o: vec![Vec3::Z; n], h_o: vec![0.5; n] };
    let options = Options { samples: 2048, seed: 1, visibility: Visibility::Model };
    let frame = reference(&scene, Some(&attributes), &options);
    let albedo = [0.7f32, 0.5, 0.4];
    let mut covered = 0;
    for p in frame.pixels.iter().filter(|p| p[3] > 0.99) {
        covered += 1;
        for c in 0..3 {
            assert!((p[c] - albedo[c]).abs() < 0.01 * albedo[c] + 1e-3, "pixel {p:?} against {albedo:?}");
        }
    }
    assert!(covered > 500, "{covered} covered pixels");
}

#[test]
fn the_seed_approaches_the_reference_as_k_and_the_maps_grow() {
    let scene = small();
    let mask = hair_mask(&scene);
    let truth = traced(&scene, 64, 1);
    // The reference's own noise, from a lower-sample render: err^2 = s^2 (1/16 + 1/64).
    let noise = compare(&traced(&scene, 16, 2), &truth, &mask).rmse / (1.0f64 + 64.0 / 16.0).sqrt();
    let options = hairbake::pipeline::BakeOptions { source: hairbake::bake::Source::Raytrace, rays: 64, ..Default::default() };
    let (bake, _) = hairbake::pipeline::bake(&scene, &options, &|_, _| {}, &std::sync::atomic::AtomicBool::new(false)).unwrap();
    // The same model integrated exactly: the limit the seed's discretisation converges to.
    let exact = reference(&scene, Some(&bake.attributes), &Options { samples: 128, seed: 3, visibility: Visibility::Model });
    let mut against_reference = Vec::new();
    let mut against_exact = Vec::new();
    for (k, sizes) in [(1, (8, 16)), (2, (8, 16)), (4, (16, 32)), (8, (16, 32)), (16, (32, 64)), (32, (32, 64))] {
        let mut s = scene.clone();
        s.material.normals = k;
        s.prefilter.diffuse_size = sizes.0;
        s.prefilter.specular_size = sizes.1;
        let image = seed(&s, &bake.attributes);
        against_reference.push(compare(&image, &truth, &mask).rmse);
        against_exact.push(compare(&image, &exact, &mask).rmse);
    }
    eprintln!("noise {noise:.4}; against the reference {against_reference:?}; against the exact model {against_exact:?}");
    // Non-increasing along the ladder within the reference's noise (twice its estimate).
    for w in against_reference.windows(2) {
        assert!(w[1] <= w[0] + 2.0 * noise, "against the reference {against_reference:?} (noise {noise:.4})");
    }
    assert!(against_reference[5] < 0.8 * against_reference[0], "{against_reference:?}");
    // Against the exact integral of the same model the discretisation error vanishes.
    for w in against_exact.windows(2) {
        assert!(w[1] <= w[0] * 1.05 + 0.005, "against the exact model {against_exact:?}");
    }
    assert!(against_exact[5] < 0.25 * against_exact[0] && against_exact[5] < 0.06, "{against_exact:?}");
}

#[test]
fn a_cancelled_ladder_stops_inside_its_reference_render() {
    // A reference of a million samples per point would run for hours: the ladder, cancelled as
    // its first step begins, must stop inside that render (at its first progress report), not
    // after it. (A failure here is a hang, which the harness's timeout reports.)
    use hairbake::measure::accuracy::{Config, LadderError, ladder_with};
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    let scene = small();
    let (sender, answer) = std::sync::mpsc::channel();
    let cancelled = scene.clone();
    // On a thread of its own, so that a ladder that does not stop fails the test (in ten
    // minutes, where it would otherwise run for hours) rather than hanging it.
    std::thread::spawn(move || {
        let config = Config { truth_samples: 1_000_000, twist: None, ..Default::default() };
        let cancel = AtomicBool::new(false);
        let steps = AtomicUsize::new(0);
        let log = |line: &str| {
            assert!(line.starts_with("reference"), "{line}");
            steps.fetch_add(1, Ordering::SeqCst);
            cancel.store(true, Ordering::SeqCst);
        };
        let result = ladder_with(&cancelled, &config, &log, &cancel).err();
        let _ = sender.send((result, steps.load(Ordering::SeqCst)));
    });
    let (result, steps) = answer.recv_timeout(std::time::Duration::from_secs(600)).expect("a cancelled ladder stops");
    assert_eq!(result, Some(LadderError::Cancelled));
    assert_eq!(steps, 1);
    // Not cancelled, the same call runs (a short ladder, to its end).
    let quick = Config { truth_samples: 4, reference_samples: vec![2], twist: None, ..Default::default() }.quick();
    let ladder = ladder_with(&scene, &quick, &|_| {}, &AtomicBool::new(false)).expect("runs");
    assert!(ladder.rungs.iter().any(|r| r.name == "default-path"));
}
