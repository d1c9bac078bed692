//! Tells the tests whether the shared test data (`../shared/data`, never copied into the
//! repository) is on this machine: with it, `cfg(shared_data)` is set; without it, the tests that
//! read it are marked ignored, so `cargo test` lists them by name as skipped instead of passing
//! them silently.
//!
//! Cargo re-runs this script when `../shared/data` (or `../shared`) changes; on a machine without
//! `../shared` at all, only when this file does (`cargo clean -p hairbake` after adding the data).

use std::path::Path;

fn main() {
    println!("cargo::rustc-check-cfg=cfg(shared_data)");
    println!("cargo::rerun-if-changed=build.rs");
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
