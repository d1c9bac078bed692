//! `hairbake bench bake`: what accuracy costs in time for the ray-traced bake, measured side by
//! side in one run (the machines are shared and noisy, so only ratios within a run mean much).
//!
//! Errors are against a high-K reference on a sample of CPs (spread over the scene and along the
//! strands by a golden-ratio sequence, all of the hair and skin as occluders): mean angle of N_O and mean |dh_O|. Times are for the sample
//! and projected to the whole scene by the CP count.

use crate::accel::{HairBvh, SkinBvh};
use crate::bake::raytrace::{self, Output, Params};
use crate::sampling::{fibonacci_directions, rotation_for};
use crate::scene::Scene;
use glam::{Quat, Vec3};
use rayon::prelude::*;
use std::fmt::Write;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

fn errors(out: &Output, reference: &Output) -> (f64, f64) {
    super::attribute_errors(&out.attributes, &reference.attributes)
}

/// Runs the bake ladder on `scene` with about `sample` CPs and a reference of `reference_k`
/// rays; returns the report as Markdown. `log` receives progress lines.
pub fn bake_ladder(scene: &Scene, sample: usize, reference_k: u32, log: &dyn Fn(&str)) -> String {
    let mut md = String::new();
    let n_points = scene.hair.n_points();
    let t = Instant::now();
    let skin_bvh = SkinBvh::new(&scene.skin);
    let hair_bvh = HairBvh::new(&scene.hair);
    let build = t.elapsed().as_secs_f64();
    // A golden-ratio (Weyl) sample of the CPs: spread over the scene and over the positions along
    // strands (a plain stride that divides the CPs per strand would sample only roots).
    let points = crate::bake::calibrate::sample_points(n_points, sample);
    let scale = n_points as f64 / points.len().max(1) as f64;
    let base = Params {
        rays: reference_k,
        ao_radius: f32::INFINITY,
        opacity: scene.hair_opacity,
        occlusion: scene.occlusion,
        direction_frame: Quat::IDENTITY,
    };
    let never = AtomicBool::new(false);
    let bake_these = |p: &Params, pts: &[u32]| {
        raytrace::bake_points(&scene.hair, &scene.skin, &skin_bvh, &hair_bvh, p, pts, &|_, _| {}, &never).expect("not cancelled")
    };
    // The fastest of three runs: the machine is shared, and the minimum is the least disturbed.
    let timed = |p: &Params, pts: &[u32]| {
        let mut best = f64::INFINITY;
        let mut out = None;
        for _ in 0..3 {
            let t = Instant::now();
            out = Some(bake_these(p, pts));
            best = best.min(t.elapsed().as_secs_f64());
        }
        (out.unwrap(), best)
    };
    let run = |p: &Params| timed(p, &points);
    log(&format!("reference: K = {reference_k} on {} CPs", points.len()));
    let t = Instant::now();
    let reference = bake_these(&base, &points);
    let ref_time = t.elapsed().as_secs_f64();
    let _ = writeln!(
        md,
        "Scene: {} strands, {} CPs; BVH build {:.2} s ({} hair segments). Sample: {} CPs spread by a golden-ratio sequence; \
         reference K = {reference_k} ({:.1} s on the sample).\n",
        scene.hair.n_strands(),
        n_points,
        build,
        hair_bvh.n_segments(),
        points.len(),
        ref_time
    );

    let _ = writeln!(md, "| K | time (sample) | projected bake of the scene | rays/s | mean N_O error | mean abs h_O error |");
    let _ = writeln!(md, "|---|---|---|---|---|---|");
    for k in [8u32, 16, 32, 64, 128, 256] {
        log(&format!("K = {k}"));
        let (out, secs) = run(&Params { rays: k, ..base });
        let (angle, dh) = errors(&out, &reference);
        let _ = writeln!(
            md,
            "| {k} | {secs:.3} s | {:.1} s | {:.2} M | {angle:.2} deg | {dh:.4} |",
            secs * scale,
            out.rays as f64 / secs / 1e6
        );
    }

    // Reuse along strands, on every 20th strand (all hair as occluders): trace every s-th CP and
    // interpolate; the error is the extra error against tracing every CP of those strands.
    let sub: Vec<usize> = (0..scene.hair.n_strands()).step_by(20).collect();
    let all_sub: Vec<u32> = sub.iter().flat_map(|&s| scene.hair.range(s).map(|i| i as u32)).collect();
    let k64 = Params { rays: 64, ..base };
    log("stride reference");
    let full_sub = bake_these(&k64, &all_sub);
    let _ = writeln!(
        md,
        "\nReusing work along strands (K = 64, on every 20th strand, {} CPs): trace every s-th CP of a strand \
         (and its tip), interpolate the rest; error against tracing every CP:\n",
        all_sub.len()
    );
    let _ = writeln!(md, "| stride | CPs traced | time | speed-up | extra mean N_O error | extra mean abs h_O error |");
    let _ = writeln!(md, "|---|---|---|---|---|---|");
    let mut stride_one = 0.0;
    for stride in [1usize, 2, 3, 4] {
        log(&format!("stride {stride}"));
        let traced: Vec<u32> = sub
            .iter()
            .flat_map(|&s| {
                let r = scene.hair.range(s);
                r.clone().filter(move |&i| (i - r.start) % stride == 0 || i + 1 == r.end).map(|i| i as u32)
            })
            .collect();
        let (out, secs) = timed(&k64, &traced);
        if stride == 1 {
            stride_one = secs;
        }
        // Interpolate each strand's untraced CPs between its traced neighbours.
        let value: std::collections::HashMap<u32, (Vec3, f32)> =
            traced.iter().enumerate().map(|(k, &i)| (i, (out.attributes.n_o[k], out.attributes.h_o[k]))).collect();
        let (mut angle, mut dh) = (0.0f64, 0.0f64);
        let mut k = 0;
        for &s in &sub {
            let r = scene.hair.range(s);
            for i in r.clone() {
                let j = i - r.start;
                let a = r.start + (j / stride) * stride;
                let b = (a + stride).min(r.end - 1);
                let (na, ha) = value[&(a as u32)];
                let (nb, hb) = value[&(b as u32)];
                let t = if b > a { (i - a) as f32 / (b - a) as f32 } else { 0.0 };
                let n = crate::strands::lerp_normal(na, nb, t);
                let h = ha + (hb - ha) * t;
                angle += f64::from(n.angle_between(full_sub.attributes.n_o[k])).to_degrees();
                dh += f64::from((h - full_sub.attributes.h_o[k]).abs());
                k += 1;
            }
        }
        let n = all_sub.len() as f64;
        let _ = writeln!(
            md,
            "| {stride} | {} | {secs:.2} s | {:.2}x | {:.2} deg | {:.4} |",
            traced.len(),
            stride_one / secs,
            angle / n,
            dh / n
        );
    }

    // Filtering along strands (the bake's estimator unchanged, then each CP's bent vector and
    // fraction averaged with its neighbours'), against a high-K reference on the same strands.
    let fsub: Vec<usize> = (0..scene.hair.n_strands()).step_by(40).collect();
    let fcps: Vec<u32> = fsub.iter().flat_map(|&s| scene.hair.range(s).map(|i| i as u32)).collect();
    let fstarts: Vec<u32> = std::iter::once(0).chain(fsub.iter().scan(0u32, |end, &s| {
        *end += scene.hair.range(s).len() as u32;
        Some(*end)
    })).collect();
    log(&format!("filter reference: K = 1024 on {} CPs", fcps.len()));
    let fref = bake_these(&Params { rays: 1024, ..base }, &fcps);
    let _ = writeln!(
        md,
        "\nFiltering along strands (every 40th strand, {} CPs; errors against K = 1024 on them): each CP's bent vector and \
         fraction averaged with its strand neighbours' (weights 1 2 1, or 1 2 3 2 1; cut at the ends), N_O and h_O from \
         the averages (the time includes the filter's):\n",
        fcps.len()
    );
    let _ = writeln!(md, "| K | filter | time | mean N_O error | mean abs h_O error |");
    let _ = writeln!(md, "|---|---|---|---|---|");
    let fit = crate::bake::fit::HeightFit::shared(base.occlusion.rho, base.occlusion.inner_radius);
    for k in [32u32, 64, 128] {
        log(&format!("filter, K = {k}"));
        let (out, secs) = timed(&Params { rays: k, ..base }, &fcps);
        for radius in [0usize, 1, 2] {
            let mut filtered = out.clone();
            let t = Instant::now();
            raytrace::filter_along_strands(&fstarts, &mut filtered, radius, &fit);
            let filter_secs = t.elapsed().as_secs_f64();
            let (angle, dh) = super::attribute_errors(&filtered.attributes, &fref.attributes);
            let label = ["none", "1 2 1", "1 2 3 2 1"][radius];
            let _ = writeln!(md, "| {k} | {label} | {:.3} s | {angle:.2} deg | {dh:.4} |", secs + filter_secs);
        }
    }

    let _ = writeln!(md, "\nAO radius (K = 64; hair beyond the radius is not traced, the skin always is):\n");
    let _ = writeln!(md, "| AO radius | time (sample) | speed-up | mean N_O error | mean abs h_O error |");
    let _ = writeln!(md, "|---|---|---|---|---|");
    let (_, unbounded) = run(&k64);
    for radius in [f32::INFINITY, 0.4, 0.2, 0.1, 0.05] {
        log(&format!("AO radius {radius}"));
        let (out, secs) = run(&Params { rays: 64, ao_radius: radius, ..base });
        let (angle, dh) = errors(&out, &reference);
        let label = if radius.is_finite() { format!("{radius}") } else { "none".into() };
        let _ = writeln!(md, "| {label} | {secs:.3} s | {:.2}x | {angle:.2} deg | {dh:.4} |", unbounded / secs);
    }

    // The same rays through the same BVH: every crossing (the bake) against the nearest hit.
    let directions = fibonacci_directions(64);
    let rays: Vec<(Vec3, Vec3, f32)> = points
        .iter()
        .flat_map(|&i| {
            let p = scene.hair.points[i as usize];
            let r = rotation_for(u64::from(i));
            let tmin = scene.hair.widths[i as usize].max(1e-6);
            directions.iter().map(move |&d| (p, r * d, tmin))
        })
        .collect();
    let all_hits = || {
        rays.par_iter()
            .map(|&(o, d, tmin)| {
                let mut n = 0u32;
                hair_bvh.for_each_crossing(o, d, tmin, f32::INFINITY, |_, _| {
                    n += 1;
                    true
                });
                n
            })
            .sum::<u32>()
    };
    let nearest = || {
        rays.par_iter()
            .map(|&(o, d, tmin)| u32::from(hair_bvh.first_crossing(o, d, tmin, f32::INFINITY, |_| false).is_some()))
            .sum::<u32>()
    };
    let time = |f: &(dyn Fn() -> u32 + Sync), threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("thread pool");
        let t = Instant::now();
        let n = pool.install(f);
        (n, rays.len() as f64 / t.elapsed().as_secs_f64() / 1e6)
    };
    log("traversal rays/s");
    let (crossings, all_2) = time(&all_hits, 2);
    let (_, all_1) = time(&all_hits, 1);
    let (hits, near_2) = time(&nearest, 2);
    let (_, near_1) = time(&nearest, 1);
    let _ = writeln!(
        md,
        "\nTraversal of the same {} rays (K = 64 from the sample CPs, no AO radius, no early exit, hair only):\n",
        rays.len()
    );
    let _ = writeln!(md, "| traversal | 1 thread | 2 threads | 2 / 1 |");
    let _ = writeln!(md, "|---|---|---|---|");
    let _ = writeln!(md, "| every crossing (the bake's), {crossings} crossings | {all_1:.2} M rays/s | {all_2:.2} M rays/s | {:.2}x |", all_2 / all_1);
    let _ = writeln!(md, "| nearest hit, {hits} rays hit | {near_1:.2} M rays/s | {near_2:.2} M rays/s | {:.2}x |", near_2 / near_1);
    let _ = writeln!(md, "| every crossing / nearest hit | {:.2} | {:.2} | |", all_1 / near_1, all_2 / near_2);

    log("skin source");
    let t = Instant::now();
    let _ = crate::pipeline::skin_source(scene);
    let skin_secs = t.elapsed().as_secs_f64();
    let (_, k64_secs) = run(&k64);
    let _ = writeln!(
        md,
        "\nSources on the whole scene: nearest skin point {skin_secs:.2} s (measured); ray traced, K = 64, {:.1} s \
         (projected from the sample; {:.0}x).",
        k64_secs * scale,
        k64_secs * scale / skin_secs
    );
    md
}

