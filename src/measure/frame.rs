//! What a re-shade costs, stage by stage, and what the plan cache and the parallel output buy
//! (`bench frame`): each measured `runs` times, the variants alternating within the run, so
//! that their ratio means something on a shared machine.
//!
//! - plan: afresh (`Session::new`) against its environment half from a warm `plan::cache::Memory`
//!   (`Session::new_with`), the occlusion half redone in both;
//! - frame: tessellate + shade and rasterise of the planned scene from one skin-source bake, with
//!   the points shaded (the ones visible fragments read) against all the points drawn;
//! - output: the EXR and PNG encoded one after the other on one thread against side by side with
//!   the EXR's tiles in parallel (bytes only; the files' writes are the disk's).

use crate::pipeline::{BakeOptions, Planning, Session};
use crate::plan::cache::Memory;
use crate::render::output;
use crate::scene::Scene;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

/// Median, least and most of some durations, in milliseconds.
fn spread(times: &[Duration]) -> (f64, f64, f64) {
    let mut ms: Vec<f64> = times.iter().map(|t| t.as_secs_f64() * 1e3).collect();
    ms.sort_by(f64::total_cmp);
    let median = if ms.is_empty() { 0.0 } else if ms.len() % 2 == 1 { ms[ms.len() / 2] } else { 0.5 * (ms[ms.len() / 2 - 1] + ms[ms.len() / 2]) };
    (median, ms.first().copied().unwrap_or(0.0), ms.last().copied().unwrap_or(0.0))
}

fn cell(times: &[Duration]) -> String {
    let (median, lo, hi) = spread(times);
    format!("{median:.1} ms ({lo:.1}-{hi:.1})")
}

/// Runs the comparisons on `scene` (`runs` >= 1 each) and returns a Markdown report.
pub fn frame_ladder(scene: &Scene, runs: usize, log: &dyn Fn(&str)) -> String {
    let runs = runs.max(1);
    let planning = Planning::Plan(crate::plan::Request::default());
    let cache = Memory::new(1);
    // Fills the cache (and warms the allocator); not counted.
    let mut session = Session::new_with(scene.clone(), &planning, &cache);
    log("bake (skin source)");
    let options = BakeOptions { source: crate::bake::Source::Skin, ..Default::default() };
    let (bake, _) = session.bake(&options, None, &|_, _| {}, &AtomicBool::new(false)).expect("never cancelled");
    session.adopt(bake, None);
    let view = session.view();
    let exposure = session.scene().exposure;

    let (mut fresh, mut cached) = (Vec::new(), Vec::new());
    let (mut shade, mut raster) = (Vec::new(), Vec::new());
    let (mut sequential, mut parallel) = (Vec::new(), Vec::new());
    let mut counts = (0, 0);
    let mut same_bytes = true;
    for run in 0..runs {
        log(&format!("run {} of {runs}", run + 1));
        let t = Instant::now();
        let a = Session::new(scene.clone(), &planning);
        fresh.push(t.elapsed());
        let t = Instant::now();
        let b = Session::new_with(scene.clone(), &planning, &cache);
        cached.push(t.elapsed());
        assert!(b.plan().is_some_and(|p| p.cached), "the warm cache holds this scene's plan");
        drop((a, b));

        let (frame, timings) = session.frame(None, &view, &|_, _, _| {});
        shade.push(timings.render.shade);
        raster.push(timings.render.raster);
        counts = (timings.render.shaded_vertices, timings.render.hair_vertices);

        let t = Instant::now();
        let one = (output::encode_exr(&frame, None), output::encode_png(&frame, exposure));
        sequential.push(t.elapsed());
        let t = Instant::now();
        let two = rayon::join(|| output::encode_exr_with(&frame, true, None), || output::encode_png(&frame, exposure));
        parallel.push(t.elapsed());
        same_bytes &= matches!((&one, &two), ((Ok(a), Ok(b)), (Ok(c), Ok(d))) if a == c && b == d);
    }
    let ratio = |a: &[Duration], b: &[Duration]| {
        let (x, y) = (spread(a).0, spread(b).0);
        if y > 0.0 { format!("{:.1}x", x / y) } else { "-".into() }
    };
    let s = session.scene();
    let mut out = format!(
        "Re-shade of {} strands ({} CPs) at {}x{}, {runs} runs, variants alternating (median, range):\n\n",
        s.hair.n_strands(),
        s.hair.n_points(),
        view.width,
        view.height
    );
    out.push_str("| stage | variant | time | ratio |\n|---|---|---|---|\n");
    out.push_str(&format!("| plan | afresh (probes, prefilter) | {} | |\n", cell(&fresh)));
    out.push_str(&format!("| plan | environment half from the plan cache | {} | {} faster |\n", cell(&cached), ratio(&fresh, &cached)));
    out.push_str(&format!("| tessellate + shade | {} of {} points shaded (the ones that show) | {} | |\n", counts.0, counts.1, cell(&shade)));
    out.push_str(&format!("| rasterise | cover, then resolve | {} | |\n", cell(&raster)));
    out.push_str(&format!("| EXR + PNG encode | one after the other, one thread | {} | |\n", cell(&sequential)));
    out.push_str(&format!("| EXR + PNG encode | side by side, EXR tiles in parallel | {} | {} faster |\n", cell(&parallel), ratio(&sequential, &parallel)));
    out.push_str(&format!("\nThe parallel encoding's bytes {} the sequential ones.\n", if same_bytes { "equal" } else { "DIFFER FROM" }));
    out
}
