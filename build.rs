//! Tells the tests whether the shared test data (`../shared/data`, never copied into the
//! repository) is on this machine: with it, `cfg(shared_data)` is set; without it, the tests that
//! read it are marked ignored, so `cargo test` lists them by name as skipped instead of passing
//! them silently.
//!
//! Cargo re-runs this script when `../shared/data` (or `../shared`) changes; on a machine without
//! `../shared` at all, only when this file does (`cargo clean -p hairbake` after adding the data).

use std::hash::{Hash, Hasher};
use std::path::Path;

/// The sources the environment half of a plan is computed by: a plan cache made by a build of
/// other sources is not reused (`plan::cache`), so a change to the planner, the prefilter or the
/// shading never meets a stale cached plan.
const PLANNER_SOURCES: [&str; 8] = [
    "src/plan/mod.rs",
    "src/plan/cache.rs",
    "src/environment/mod.rs",
    "src/environment/prefilter.rs",
    "src/environment/cube.rs",
    "src/shading/mod.rs",
    "src/occlusion.rs",
    "src/sampling.rs",
];

fn main() {
    println!("cargo::rustc-check-cfg=cfg(shared_data)");
    println!("cargo::rerun-if-changed=build.rs");
    let mut hasher = std::hash::DefaultHasher::new();
    for path in PLANNER_SOURCES {
        println!("cargo::rerun-if-changed={path}");
        std::fs::read(path).unwrap_or_default().hash(&mut hasher);
    }
    println!("cargo::rustc-env=HAIRBAKE_PLANNER_SOURCES={:016x}", hasher.finish());
    let data = Path::new("../shared/data");
    for watched in [data, Path::new("../shared")] {
        if watched.exists() {
            println!("cargo::rerun-if-changed={}", watched.display());
            break;
        }
    }
    if data.join("probes/grace.hdr").exists() {
        println!("cargo::rustc-cfg=shared_data");
    }
}
