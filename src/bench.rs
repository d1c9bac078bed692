//! `hairbake bench bake`: what accuracy costs in time for the ray-traced bake, measured side by
//! side in one run (the machines are shared and noisy, so only ratios within a run mean much).
//!
//! Errors are against a high-K reference on a sample of CPs (spread over the scene and along the
//! strands by a golden-ratio sequence, all of the hair and skin as occluders): mean angle of N_O and mean |dh_O|. Times are for the sample
//! and projected to the whole scene by the CP count.

use crate::accel::{HairBvh, SkinBvh};
use crate::bake::raytrace::{self, Output, Params};
use crate::scene::Scene;
use glam::{Quat, Vec3};
use rayon::prelude::*;
use std::fmt::Write;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

fn errors(out: &Output, reference: &Output) -> (f64, f64) {
    let n = out.attributes.len().max(1) as f64;
    let angle = (0..out.attributes.len())
        .map(|i| f64::from(out.attributes.n_o[i].angle_between(reference.attributes.n_o[i])))
        .sum::<f64>()
        / n;
    let dh = (0..out.attributes.len())
        .map(|i| f64::from((out.attributes.h_o[i] - reference.attributes.h_o[i]).abs()))
        .sum::<f64>()
        / n;
    (angle.to_degrees(), dh)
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
    let mut points: Vec<u32> = (0..sample.min(n_points))
        .map(|k| (((k as f64 + 0.5) * 0.618_033_988_749_894_9).fract() * n_points as f64) as u32)
        .collect();
    points.sort_unstable();
    points.dedup();
    let scale = n_points as f64 / points.len().max(1) as f64;
    let base = Params {
        rays: reference_k,
        ao_radius: f32::INFINITY,
        opacity: scene.hair_opacity,
        min_transmittance: 1e-3,
        rho: scene.occlusion.rho,
        inner_radius: scene.occlusion.inner_radius,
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
    let directions = raytrace::fibonacci_directions(64);
    let rays: Vec<(Vec3, Vec3, f32)> = points
        .iter()
        .flat_map(|&i| {
            let p = scene.hair.points[i as usize];
            let r = raytrace::rotation_for(u64::from(i));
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

/// Mean N_O angle (degrees) and mean |dh_O| between two attribute sets.
fn attribute_errors(a: &crate::bake::Attributes, b: &crate::bake::Attributes) -> (f64, f64) {
    let n = a.len().max(1) as f64;
    let angle = (0..a.len()).map(|i| f64::from(a.n_o[i].angle_between(b.n_o[i]))).sum::<f64>() / n;
    let dh = (0..a.len()).map(|i| f64::from((a.h_o[i] - b.h_o[i]).abs())).sum::<f64>() / n;
    (angle.to_degrees(), dh)
}

/// RMSE of the luminance of two frames over the pixels either covers with hair or skin, relative
/// to the mean luminance there.
fn image_error(a: &crate::render::Frame, b: &crate::render::Frame) -> f64 {
    let lum = |p: &[f32; 4]| 0.2126 * f64::from(p[0]) + 0.7152 * f64::from(p[1]) + 0.0722 * f64::from(p[2]);
    let (mut sq, mut sum, mut n) = (0.0, 0.0, 0usize);
    for (p, q) in a.pixels.iter().zip(&b.pixels) {
        if p[3] > 0.5 || q[3] > 0.5 {
            sq += (lum(p) - lum(q)).powi(2);
            sum += lum(q);
            n += 1;
        }
    }
    if n == 0 || sum == 0.0 { 0.0 } else { (sq / n as f64).sqrt() / (sum / n as f64) }
}

/// `hairbake bench animation`: for each built-in deformer at growing amplitude, the last frame of
/// a 24-frame shot made by the seed's rule (bake at rest, rotate N_O, keep h_O) against a full
/// re-bake of that frame: attribute errors, image error, and the time of each way.
pub fn animation_ladder(scene: &Scene, options: &crate::pipeline::BakeOptions, log: &dyn Fn(&str)) -> String {
    use crate::pipeline::{Shot, bake, prefilter};
    use crate::skin::deform::{Deformer, SkinMotion};
    let mut md = String::new();
    let never = AtomicBool::new(false);
    let t = Instant::now();
    let (rest_bake, report) = bake(scene, options, &|_, _| {}, &never).expect("not cancelled");
    let rest_time = t.elapsed().as_secs_f64();
    let env = prefilter(scene);
    let _ = writeln!(
        md,
        "Scene: {} strands, {} CPs, {}x{}; source {:?} ({}); bake at rest {:.2} s.\n",
        scene.hair.n_strands(),
        scene.hair.n_points(),
        scene.width,
        scene.height,
        rest_bake.info.source,
        report.choice.reason,
        rest_time
    );
    let _ = writeln!(
        md,
        "| deformer | amplitude | N_O error (rotated vs re-baked) | h_O error (kept vs re-baked) | image error (relative RMSE) | rotate + shade | re-bake + shade | speed-up |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|");
    let cases = [
        (Deformer::Twist, [0.25f32, 0.5, 1.0, 2.0]),
        (Deformer::Bend, [0.25, 0.5, 1.0, 2.0]),
        (Deformer::Wave, [0.02, 0.05, 0.1, 0.2]),
    ];
    for (deformer, amplitudes) in cases {
        for amplitude in amplitudes {
            log(&format!("{} {amplitude}", deformer.name()));
            let animated = Scene { motion: Some(SkinMotion::Deform { deformer, amplitude, frames: 24 }), ..scene.clone() };
            let frame = Some(23);
            // The seed's rule.
            let t = Instant::now();
            let shot = Shot::new(&animated, &rest_bake.attributes, None);
            let (posed, rotated, _) = shot.frame(frame);
            let (image_rotated, _) = crate::render::render(&posed, &rotated, &env, &|_, _, _| {});
            let rotate_time = t.elapsed().as_secs_f64();
            // A full re-bake of the frame.
            let t = Instant::now();
            let (rebaked, _) = bake(&posed, options, &|_, _| {}, &never).expect("not cancelled");
            let (image_rebaked, _) = crate::render::render(&posed, &rebaked.attributes, &env, &|_, _, _| {});
            let rebake_time = t.elapsed().as_secs_f64();
            let (angle, dh) = attribute_errors(&rotated, &rebaked.attributes);
            let _ = writeln!(
                md,
                "| {} | {amplitude} | {angle:.2} deg | {dh:.4} | {:.2} % | {:.2} s | {:.2} s | {:.1}x |",
                deformer.name(),
                100.0 * image_error(&image_rotated, &image_rebaked),
                rotate_time,
                rebake_time,
                rebake_time / rotate_time
            );
        }
    }
    md
}

/// `hairbake bench service`: the cache-reuse benchmark, over loopback HTTP against a server in
/// this process (a fresh data directory): time to a shaded frame cold (bake + shade), from a
/// warm bake (shade only) and from the frame cache, then requests per second and latency
/// percentiles for cached frames and for re-shading with 1, 8 and 64 concurrent clients.
pub fn service_ladder(strands: u32, log: &dyn Fn(&str)) -> Result<String, String> {
    use crate::service::client;
    let dir = std::env::temp_dir().join(format!("hairbake-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let config = crate::service::Config::new(dir.clone());
    let server = std::thread::spawn(move || {
        let rt = tokio::runtime::Runtime::new().expect("runtime");
        rt.block_on(async move {
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.expect("bind");
            let _ = addr_tx.send(listener.local_addr().expect("address"));
            let _ = crate::service::run(listener, config, async {
                let _ = stop_rx.await;
            })
            .await;
        });
    });
    let addr = addr_rx.recv().map_err(|e| e.to_string())?.to_string();
    let get = |path: &str| -> Result<(u16, f64), String> {
        let t = Instant::now();
        let r = client::request(&addr, "GET", path, &[], b"")?;
        Ok((r.status, t.elapsed().as_secs_f64()))
    };
    let body = format!(r#"{{"scene": "furry-torus", "strands": {strands}, "source": "skin"}}"#);
    let mut md = String::new();

    log("cold frame");
    let t = Instant::now();
    let v = client::request(&addr, "POST", "/v1/bakes", &[("Content-Type", "application/json")], body.as_bytes())?.json()?;
    let id = v["id"].as_str().unwrap_or_default().to_string();
    loop {
        let v = client::request(&addr, "GET", &format!("/v1/bakes/{id}"), &[], b"")?.json()?;
        match v["state"].as_str() {
            Some("succeeded") => break,
            Some("queued" | "running") => std::thread::sleep(std::time::Duration::from_millis(5)),
            other => return Err(format!("bake ended {other:?}")),
        }
    }
    let frame = |w: u32| format!("/v1/bakes/{id}/frames/0?width={w}&height={}", w * 3 / 4);
    let (status, _) = get(&frame(512))?;
    let cold = t.elapsed().as_secs_f64();
    if status != 200 {
        return Err(format!("frame: HTTP {status}"));
    }
    log("warm bake, new frame");
    let (_, warm) = get(&frame(511))?;
    log("cached frame");
    let cached = (0..5).map(|_| get(&frame(512)).map(|r| r.1)).collect::<Result<Vec<_>, _>>()?.into_iter().fold(f64::INFINITY, f64::min);
    let _ = writeln!(md, "Default groom at {strands} strands, skin source, 512 x 384 PNG frames, server and clients on one 2-core machine.\n");
    let _ = writeln!(md, "| path to a shaded frame | time | against the frame cache |");
    let _ = writeln!(md, "|---|---|---|");
    let _ = writeln!(md, "| cold: bake + shade + encode | {:.3} s | {:.0}x |", cold, cold / cached);
    let _ = writeln!(md, "| warm bake: shade + encode | {:.3} s | {:.0}x |", warm, warm / cached);
    let _ = writeln!(md, "| frame cache | {:.2} ms | 1x |", cached * 1e3);

    let load = |clients: usize, per_client: usize, path_of: &(dyn Fn(usize, usize) -> String + Sync)| -> Result<(f64, f64, f64), String> {
        let t = Instant::now();
        let lat: Vec<f64> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..clients)
                .map(|c| s.spawn(move || (0..per_client).map(|k| get(&path_of(c, k)).map(|r| r.1)).collect::<Result<Vec<f64>, String>>()))
                .collect();
            handles.into_iter().map(|h| h.join().unwrap_or_else(|_| Err("client panicked".into()))).collect::<Result<Vec<_>, _>>()
        })?
        .into_iter()
        .flatten()
        .collect();
        let wall = t.elapsed().as_secs_f64();
        let mut sorted = lat.clone();
        sorted.sort_by(f64::total_cmp);
        let pct = |p: f64| sorted[((sorted.len() as f64 - 1.0) * p).round() as usize];
        Ok((lat.len() as f64 / wall, pct(0.5), pct(0.99)))
    };
    let _ = writeln!(md, "\n| load | clients | requests/s | p50 | p99 |");
    let _ = writeln!(md, "|---|---|---|---|---|");
    for clients in [1usize, 8, 64] {
        log(&format!("cached frames, {clients} clients"));
        let per = (640 / clients).max(10);
        let (rps, p50, p99) = load(clients, per, &|_, _| frame(512))?;
        let _ = writeln!(md, "| cached frame | {clients} | {rps:.0} | {:.2} ms | {:.2} ms |", p50 * 1e3, p99 * 1e3);
    }
    // Re-shading: every request a frame size not seen before (the bake is warm).
    let counter = std::sync::atomic::AtomicUsize::new(0);
    for clients in [1usize, 8, 64] {
        log(&format!("re-shading, {clients} clients"));
        let per = (64 / clients).max(1);
        let next = |_: usize, _: usize| {
            let k = counter.fetch_add(1, std::sync::atomic::Ordering::Relaxed) as u32;
            format!("/v1/bakes/{id}/frames/0?width={}&height=96", 128 + k)
        };
        let (rps, p50, p99) = load(clients, per, &next)?;
        let _ = writeln!(md, "| re-shade (128 x 96) | {clients} | {rps:.1} | {:.0} ms | {:.0} ms |", p50 * 1e3, p99 * 1e3);
    }
    let _ = stop_tx.send(());
    let _ = server.join();
    let _ = std::fs::remove_dir_all(&dir);
    Ok(md)
}
