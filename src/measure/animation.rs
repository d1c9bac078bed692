//! `hairbake bench animation`: for each built-in deformer at growing amplitude, the last frame of
//! a 24-frame shot made by the seed's rule (bake at rest, rotate N_O, keep h_O) against a full
//! re-bake of that frame: attribute errors, image error, and the time of each way.

use super::attribute_errors;
use crate::environment::luminance_f64 as luminance;
use crate::pipeline::{BakeOptions, Planning, Session};
use crate::render::Frame;
use crate::scene::Scene;
use crate::skin::deform::{Deformer, SkinMotion};
use std::fmt::Write;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

/// RMSE of the luminance of two frames over the pixels either covers with hair or skin, relative
/// to the mean luminance there.
fn image_error(a: &Frame, b: &Frame) -> f64 {
    let (mut sq, mut sum, mut n) = (0.0, 0.0, 0usize);
    for (&p, &q) in a.pixels.iter().zip(&b.pixels) {
        if p[3] > 0.5 || q[3] > 0.5 {
            sq += (luminance(p) - luminance(q)).powi(2);
            sum += luminance(q);
            n += 1;
        }
    }
    if n == 0 || sum == 0.0 { 0.0 } else { (sq / n as f64).sqrt() / (sum / n as f64) }
}

/// Runs the ladder on `scene` (its motion replaced by each case) with the bakes of `options`;
/// returns the report as Markdown. `log` receives progress lines.
pub fn animation_ladder(scene: &Scene, options: &BakeOptions, log: &dyn Fn(&str)) -> String {
    let mut md = String::new();
    let never = AtomicBool::new(false);
    let still = Session::new(scene.clone(), &Planning::AsWritten);
    let t = Instant::now();
    let (rest_bake, report) = still.bake(options, None, &|_, _| {}, &never).expect("not cancelled");
    let rest_time = t.elapsed().as_secs_f64();
    let env = still.environment();
    let view = still.view();
    let _ = writeln!(
        md,
        "Scene: {} strands, {} CPs, {}x{}; source {:?} ({}); bake at rest {:.2} s.\n",
        scene.hair.n_strands(),
        scene.hair.n_points(),
        view.width,
        view.height,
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
    let quiet = |_, _, _| {};
    for (deformer, amplitudes) in cases {
        for amplitude in amplitudes {
            log(&format!("{} {amplitude}", deformer.name()));
            let animated = Scene { motion: Some(SkinMotion::Deform { deformer, amplitude, frames: 24 }), ..scene.clone() };
            let mut shot = Session::with_environment(animated, env.clone());
            let frame = Some(23);
            // The seed's rule (binding the strands included, which a sequence does once).
            let t = Instant::now();
            shot.use_bake(rest_bake.attributes.clone(), None);
            let (image_rotated, _) = shot.frame(frame, &view, &quiet);
            let rotate_time = t.elapsed().as_secs_f64();
            let rotated = shot.pose(frame).0.attributes.into_owned();
            // A full re-bake of the frame, timed as the bake and the frame (handing the bake to
            // the session poses the frame once more, which a re-baked shot would not do).
            let t = Instant::now();
            let (rebaked, _) = shot.bake(options, frame, &|_, _| {}, &never).expect("not cancelled");
            let bake_time = t.elapsed().as_secs_f64();
            let rebaked = rebaked.attributes;
            shot.use_bake(rebaked.clone(), frame);
            let t = Instant::now();
            let (image_rebaked, _) = shot.frame(frame, &view, &quiet);
            let rebake_time = bake_time + t.elapsed().as_secs_f64();
            let (angle, dh) = attribute_errors(&rotated, &rebaked);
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
