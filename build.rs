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

/// The sources outside these make no bake and no frame: the service's bake ids and frame keys
/// carry a hash of all the others (`service::CODE`), so a stored bake or frame made by other
/// code is never served for a new request.
const NOT_CORE: [&str; 4] = ["src/service", "src/measure", "src/main.rs", "src/cli.rs"];

/// Every `.rs` file under `dir`, sorted.
fn sources(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    let mut paths: Vec<_> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    paths.sort();
    for p in paths {
        if p.is_dir() {
            sources(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

fn main() {
    println!("cargo::rustc-check-cfg=cfg(shared_data)");
    println!("cargo::rerun-if-changed=build.rs");
    let mut all = Vec::new();
    sources(Path::new("src"), &mut all);
    let core: Vec<_> = all.into_iter().filter(|p| !NOT_CORE.iter().any(|n| p.starts_with(n))).collect();
    let mut hasher = std::hash::DefaultHasher::new();
    // The locked versions of the dependencies make bakes and frames too (obvhs's traversal,
    // exr's encoder).
    for path in core.iter().map(|p| p.as_path()).chain([Path::new("Cargo.lock")]) {
        println!("cargo::rerun-if-changed={}", path.display());
        path.to_string_lossy().replace('\\', "/").hash(&mut hasher);
        std::fs::read(path).unwrap_or_default().hash(&mut hasher);
    }
    // A new file in a core directory (its listing changes; the binary's and the service's own
    // files do not rebuild the library).
    let mut dirs: Vec<_> = core.iter().filter_map(|p| p.parent()).collect();
    dirs.sort();
    dirs.dedup();
    for dir in dirs {
        println!("cargo::rerun-if-changed={}", dir.display());
    }
    println!("cargo::rustc-env=HAIRBAKE_CORE_SOURCES={:016x}", hasher.finish());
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
