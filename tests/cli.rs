//! The `hairbake` binary end to end: small renders, exports, and bad input.

mod common;

use common::hairbake;
use std::path::Path;

fn read_exr(path: &Path) -> (usize, usize, Vec<[f32; 4]>) {
    let img = exr::prelude::read_first_rgba_layer_from_file(
        path,
        |r, _| (r.width(), vec![[0f32; 4]; r.width() * r.height()]),
        |(w, px): &mut (usize, Vec<[f32; 4]>), pos, (r, g, b, a): (f32, f32, f32, f32)| {
            px[pos.y() * *w + pos.x()] = [r, g, b, a]
        },
    )
    .unwrap();
    let (w, px) = img.layer_data.channel_data.pixels;
    (w, px.len() / w, px)
}

#[test]
fn render_writes_a_deterministic_exr_and_png() {
    let dir = tempfile::tempdir().unwrap();
    let args = ["render", "--strands", "2000", "--width", "96", "--height", "72", "--out", "a/frame"];
    let out = hairbake(&args, dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("2000 strands") && stdout.contains("rasterise"), "{stdout}");
    let (w, h, px) = read_exr(&dir.path().join("a/frame.exr"));
    assert_eq!((w, h), (96, 72));
    assert!(px.iter().flatten().all(|v| v.is_finite()), "NaN or inf in the frame");
    assert!(px.iter().all(|p| (0.0..=1.0).contains(&p[3])));
    let covered = px.iter().filter(|p| p[3] > 0.5).count();
    assert!(covered > w * h / 10, "the torus covers only {covered} pixels");
    let png = image::open(dir.path().join("a/frame.png")).unwrap();
    assert_eq!((png.width(), png.height()), (96, 72));
    // Same inputs, same file, whatever the thread count (the calibrated default path included).
    let first = std::fs::read(dir.path().join("a/frame.exr")).unwrap();
    for threads in ["1", "2", "8"] {
        let out = format!("t{threads}/frame");
        let args = ["render", "--strands", "2000", "--width", "96", "--height", "72", "--out", &out];
        let run = std::process::Command::new(env!("CARGO_BIN_EXE_hairbake")).args(args).current_dir(dir.path()).env("RAYON_NUM_THREADS", threads).output().unwrap();
        assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
        let again = std::fs::read(dir.path().join(format!("{out}.exr"))).unwrap();
        assert!(again == first, "RAYON_NUM_THREADS={threads}: the EXR differs");
    }
}

#[test]
fn export_round_trips_through_the_hair_and_obj_readers() {
    let dir = tempfile::tempdir().unwrap();
    let out = hairbake(&["export", "--strands", "300", "--hair", "g.hair", "--skin", "s.obj"], dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let bytes = std::fs::read(dir.path().join("g.hair")).unwrap();
    let file = hairbake::strands::cyhair::parse(&bytes, 0.01, u64::MAX).unwrap();
    let (desc, base) = hairbake::scene::load("furry-torus").unwrap();
    let mut desc = desc;
    if let hairbake::scene::desc::HairDesc::Groom(g) = &mut desc.hair {
        g.strands = 300;
    }
    let scene = hairbake::scene::build(&desc, &base, "t").unwrap();
    assert_eq!(file.hair, scene.hair);
    let skin = hairbake::skin::obj::parse(&std::fs::read(dir.path().join("s.obj")).unwrap()).unwrap();
    assert_eq!(skin.triangles.len(), scene.skin.triangles.len());
    // The exported groom renders as a scene of its own.
    std::fs::write(
        dir.path().join("scene.json"),
        r#"{"hair": {"file": {"path": "g.hair"}}, "skin": {"obj": {"path": "s.obj"}}, "image": {"width": 48, "height": 36}}"#,
    )
    .unwrap();
    let out = hairbake(&["render", "--scene", "scene.json", "--out", "f"], dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

fn fails_with(args: &[&str], dir: &Path, needle: &str) {
    let out = hairbake(args, dir);
    assert!(!out.status.success(), "{args:?} succeeded");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains(needle), "{args:?}: stderr {stderr:?} lacks {needle:?}");
    assert!(!stderr.contains("panicked"), "{args:?} panicked: {stderr}");
}

#[test]
fn bad_input_gets_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    fails_with(&["render", "--scene", "missing.json"], d, "missing.json");
    std::fs::write(d.join("typo.json"), r#"{"image": {"widht": 10}}"#).unwrap();
    fails_with(&["render", "--scene", "typo.json"], d, "image.widht: unknown field");
    std::fs::write(d.join("range.json"), r#"{"occlusion": {"inner_radius": 1.5}}"#).unwrap();
    fails_with(&["render", "--scene", "range.json"], d, "occlusion.inner_radius: must be in [0, 1)");
    fails_with(&["render", "--width", "0"], d, "image.width: must be in [1, 16384], got 0");
    fails_with(&["render", "--strands", "4000000"], d, "hair.groom.strands");
    fails_with(&["render", "--environment", "nope.hdr", "--strands", "10"], d, "nope.hdr");
    std::fs::write(d.join("bad.hair"), b"HAIR but far too short").unwrap();
    std::fs::write(d.join("h.json"), r#"{"hair": {"file": {"path": "bad.hair"}}}"#).unwrap();
    fails_with(&["render", "--scene", "h.json"], d, "shorter than the 128-byte header");
    fails_with(&["render", "--scene", "h.json", "--strands", "5"], d, "--strands applies to a built-in groom");
    std::fs::write(d.join("o.json"), r#"{"skin": {"obj": {"path": "bad.obj"}}}"#).unwrap();
    std::fs::write(d.join("bad.obj"), "v 0 0 0\nf 1 2 3\n").unwrap();
    fails_with(&["render", "--scene", "o.json"], d, "skin.obj.path");
    std::fs::write(d.join("e.json"), r#"{"environment": {"file": {"path": "e.exr"}}}"#).unwrap();
    std::fs::write(d.join("e.exr"), b"garbage").unwrap();
    fails_with(&["render", "--scene", "e.json"], d, "environment.file.path");
    // An output directory that cannot be created (its parent is a file).
    std::fs::write(d.join("blocker"), b"").unwrap();
    fails_with(&["render", "--out", "blocker/x/frame", "--strands", "10", "--width", "8", "--height", "8"], d, "blocker/x");
    // Outputs that name a directory, and an export whose two files are one.
    std::fs::create_dir(d.join("dir")).unwrap();
    fails_with(&["render", "--out", "dir/", "--strands", "10", "--width", "8", "--height", "8"], d, "--out dir/: names a directory; give a file name in it, e.g. dir/frame");
    fails_with(&["bake", "--out", "dir", "--strands", "10"], d, "--out dir: names a directory");
    fails_with(&["export", "--strands", "10", "--hair", "same", "--skin", "same"], d, "--hair and --skin are both same");
}

#[test]
fn schema_command_prints_the_committed_schema() {
    let dir = tempfile::tempdir().unwrap();
    let out = hairbake(&["schema"], dir.path());
    assert!(out.status.success());
    let committed = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("proto/scene.schema.json")).unwrap();
    assert_eq!(String::from_utf8(out.stdout).unwrap(), committed);
}

#[test]
fn bake_inspect_and_render_with_the_bake() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let out = hairbake(&["bake", "--strands", "300", "--rays", "16", "--source", "raytrace", "--out", "b/fur.hbake"], d);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("48000 (16 per CP)") && stdout.contains("M rays/s"), "{stdout}");

    let out = hairbake(&["inspect", "b/fur.hbake"], d);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && stdout.contains("Raytrace, 16 rays per CP") && stdout.contains("CPs           3000"), "{stdout}");
    let out = hairbake(&["inspect", "b/fur.hbake", "--json"], d);
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).expect("inspect --json prints JSON");
    assert_eq!(json["rays"], 16);
    assert_eq!(json["scene_hash"].as_str().unwrap().len(), 64);
    let cps = json["control_points"].as_array().unwrap();
    assert_eq!(cps.len(), 3000);
    assert_eq!(cps[11]["strand"], 1);
    assert_eq!(cps[11]["index"], 1);
    let n: Vec<f64> = cps[11]["n_o"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert!((n.iter().map(|c| c * c).sum::<f64>() - 1.0).abs() < 1e-4);

    let out = hairbake(&["render", "--strands", "300", "--width", "64", "--height", "48", "--bake", "b/fur.hbake", "--out", "f"], d);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("N_O, h_O from bake b/fur.hbake (Raytrace source)"));
    // The environment half of the plan is kept beside the bake and reused, with the same frame;
    // a corrupt cache is said so, planned afresh and replaced.
    let first = std::fs::read(d.join("f.exr")).unwrap();
    let render = |out: &str| hairbake(&["render", "--strands", "300", "--width", "64", "--height", "48", "--bake", "b/fur.hbake", "--out", out], d);
    let plan_file = d.join("b/fur.hbake.plan");
    assert!(plan_file.is_file(), "no plan cache beside the bake");
    let out = render("g");
    assert!(out.status.success() && String::from_utf8_lossy(&out.stdout).contains("environment half from the plan cache"), "{}", String::from_utf8_lossy(&out.stdout));
    assert!(std::fs::read(d.join("g.exr")).unwrap() == first, "the frame from a cached plan differs");
    let mut cache = std::fs::read(&plan_file).unwrap();
    let mid = cache.len() / 2;
    cache[mid] ^= 4;
    std::fs::write(&plan_file, &cache).unwrap();
    let out = render("h");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && stderr.contains("fur.hbake.plan ignored (checksum mismatch (corrupt)): planning afresh"), "{stderr}");
    assert!(!String::from_utf8_lossy(&out.stdout).contains("from the plan cache"));
    assert!(std::fs::read(d.join("h.exr")).unwrap() == first);
    assert!(render("i").status.success() && std::fs::read(d.join("i.exr")).unwrap() == first);
    assert!(String::from_utf8_lossy(&render("j").stdout).contains("from the plan cache"), "the corrupt cache was not replaced");
    // A bake that is not there is refused before any plan file is written beside it.
    fails_with(&["render", "--strands", "300", "--bake", "b/typo.hbake"], d, "reading bake b/typo.hbake");
    assert!(!d.join("b/typo.hbake.plan").exists(), "a plan cache was left beside a missing bake");
    // Another target is another plan: the file is replaced, not misread.
    let out = hairbake(&["render", "--strands", "300", "--width", "64", "--height", "48", "--bake", "b/fur.hbake", "--target-error", "0.1", "--out", "k"], d);
    assert!(out.status.success() && !String::from_utf8_lossy(&out.stdout).contains("from the plan cache") && out.stderr.is_empty(), "{}", String::from_utf8_lossy(&out.stderr));
    // A bake of another groom is refused.
    fails_with(&["render", "--strands", "301", "--bake", "b/fur.hbake"], d, "re-bake");
    // Corruptions are refused, each with its reason.
    let good = std::fs::read(d.join("b/fur.hbake")).unwrap();
    let mut flipped = good.clone();
    flipped[1000] ^= 1;
    std::fs::write(d.join("flipped.hbake"), &flipped).unwrap();
    fails_with(&["render", "--strands", "300", "--bake", "flipped.hbake"], d, "checksum mismatch");
    std::fs::write(d.join("short.hbake"), &good[..good.len() / 2]).unwrap();
    fails_with(&["inspect", "short.hbake"], d, "truncated");
    fails_with(&["bake", "--rays", "0", "--out", "x.hbake"], d, "--rays");
    fails_with(&["bake", "--ao-radius=-1", "--out", "x.hbake", "--strands", "10"], d, "--ao-radius must be a positive distance");
}

#[test]
fn a_sequence_renders_every_frame_from_one_bake() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let out = hairbake(&["bake", "--strands", "200", "--source", "skin", "--out", "fur.hbake"], d);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let args = ["render", "--strands", "200", "--width", "48", "--height", "36", "--bake", "fur.hbake",
        "--animation", "bend:0.5", "--frames", "2..4", "--out", "seq/shot"];
    let out = hairbake(&args, d);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("frame 0003: deform") && stdout.contains("rotate") && stdout.contains("rasterise"), "{stdout}");
    for f in 2..=4 {
        assert!(d.join(format!("seq/shot.{f:04}.exr")).exists() && d.join(format!("seq/shot.{f:04}.png")).exists(), "frame {f}");
    }
    assert!(!d.join("seq/shot.0001.exr").exists() && !d.join("seq/shot.0005.exr").exists());
    // Frames of a bent torus differ from each other.
    let a = std::fs::read(d.join("seq/shot.0002.png")).unwrap();
    let b = std::fs::read(d.join("seq/shot.0004.png")).unwrap();
    assert_ne!(a, b);
    fails_with(&["render", "--strands", "10", "--frames", "0..1"], d, "need an animation");
    fails_with(&["render", "--strands", "10", "--animation", "twist", "--frames", "0..99"], d, "beyond the animation's 24 frames");
    fails_with(&["render", "--strands", "10", "--animation", "twist", "--frames=-3..1"], d, "is not a frame number");
    fails_with(&["render", "--strands", "10", "--animation", "spin"], d, "unknown deformer");
}

#[test]
fn serve_refuses_to_listen_beyond_loopback_without_a_token() {
    let dir = tempfile::tempdir().unwrap();
    fails_with(&["serve", "--addr", "0.0.0.0:0", "--data", "d"], dir.path(), "needs a bearer token");
    std::fs::write(dir.path().join("short"), "abc\n").unwrap();
    fails_with(&["serve", "--token-file", "short", "--data", "d"], dir.path(), "at least 16 characters");
    fails_with(&["serve", "--token-file", "missing", "--data", "d"], dir.path(), "reading --token-file missing");
}

#[test]
fn plan_prints_a_table_and_json_and_render_follows_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = hairbake(&["plan", "--strands", "500"], dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let table = String::from_utf8_lossy(&out.stdout);
    for effect in ["occlusion source", "inner sphere (skin)", "calibration", "specular", "environment prefilter", "shading normals", "lights", "light near the fur's horizon", "rotation step", "reference"] {
        assert!(table.contains(&format!("| {effect} |")), "{effect} missing:\n{table}");
    }
    let out = hairbake(&["plan", "--strands", "500", "--json"], dir.path());
    let plan: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let k = plan["normals"].as_u64().unwrap();
    assert_eq!(plan["choices"].as_array().unwrap().len(), 10);
    // render follows the plan and says so; --normals overrides it; --no-plan plans nothing.
    let out = hairbake(&["render", "--strands", "500", "--width", "64", "--height", "48", "--out", "f"], dir.path());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && text.contains(&format!("shading normals K = {k}")), "{text}");
    let out = hairbake(&["render", "--strands", "500", "--width", "64", "--height", "48", "--normals", "3", "--maps", "12/24", "--out", "f"], dir.path());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("shading normals K = 3") && text.contains("maps 12/24"), "{text}");
    let out = hairbake(&["render", "--strands", "500", "--width", "64", "--height", "48", "--no-plan", "--out", "f"], dir.path());
    assert!(out.status.success() && !String::from_utf8_lossy(&out.stdout).contains("plan ("));
    fails_with(&["plan", "--maps", "16"], dir.path(), "expected DIFFUSE/SPECULAR");
    fails_with(&["plan", "--maps", "16/1000"], dir.path(), "face sizes must be in [2, 128]");
    fails_with(&["plan", "--target-error", "0"], dir.path(), "--target-error must be in (0, 10)");
}

#[test]
fn the_reference_render_and_the_accuracy_bench_write_their_files() {
    let dir = tempfile::tempdir().unwrap();
    let out = hairbake(&["render", "--reference", "--samples", "4", "--strands", "300", "--width", "48", "--height", "36", "--out", "r"], dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (w, h, px) = read_exr(&dir.path().join("r.exr"));
    assert_eq!((w, h), (48, 36));
    assert!(px.iter().all(|p| p.iter().all(|c| c.is_finite())));
    fails_with(&["render", "--reference", "--source", "skin"], dir.path(), "cannot be used with");
    fails_with(&["bench", "accuracy", "--quick", "--strands", "10", "--width", "16", "--height", "12"], dir.path(), "no hair pixels");
    let args = ["bench", "accuracy", "--quick", "--no-animation", "--strands", "3000", "--width", "64", "--height", "48", "--truth-samples", "16", "--out", "acc"];
    let out = hairbake(&args, dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let md = std::fs::read_to_string(dir.path().join("acc/accuracy.md")).unwrap();
    for rung in ["reference-4", "exact-env-bake16", "seed-k2", "seed-k8", "seed-maps8-16", "seed-skin-source"] {
        assert!(md.contains(&format!("| {rung}")), "{rung} missing:\n{md}");
        assert!(dir.path().join(format!("acc/heat/{rung}.png")).exists(), "no heat map for {rung}");
    }
    // And what the figures say: the reference at 4 samples is unbiased, the calibrated default
    // path within 5 % in the mean (README: within 2.1 % at 200 x 150), the uncalibrated skin
    // source far darker (README: -42 % and worse).
    let mean_of = |rung: &str| -> f64 {
        let row = md.lines().find(|l| l.starts_with(&format!("| {rung} ")) ).unwrap_or_else(|| panic!("no row {rung}"));
        let cell = row.split('|').nth(8).unwrap().trim();
        cell.trim_end_matches('%').trim().parse::<f64>().unwrap_or_else(|_| panic!("{rung}: rel. mean {cell:?}"))
    };
    assert!(mean_of("reference-4").abs() < 5.0, "{md}");
    assert!(mean_of("default-path").abs() < 5.0, "{md}");
    assert!(mean_of("seed-skin-source") < -20.0, "{md}");
    let svg = std::fs::read_to_string(dir.path().join("acc/accuracy-still.svg")).unwrap();
    assert!(svg.contains("<svg") && svg.contains("Pareto front"));
    assert!(image::open(dir.path().join("acc/accuracy-still.png")).unwrap().width() == 1000);
}

#[test]
fn serve_reads_its_token_from_hairbake_token() {
    let dir = tempfile::tempdir().unwrap();
    let run = |token: &str, args: &[&str]| {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_hairbake"));
        c.args(args).current_dir(dir.path()).env("HAIRBAKE_TOKEN", token);
        c
    };
    // A short token from the environment is refused like one from a file.
    let out = run("abc", &["serve", "--data", "d"]).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("at least 16 characters"));
    // A good one lets the server listen beyond loopback, and guards changes.
    let token = "a-token-of-twenty-one";
    let mut child = run(token, &["serve", "--addr", "0.0.0.0:0", "--data", "d"]).stdout(std::process::Stdio::piped()).spawn().unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(child.stdout.take().unwrap()), &mut line).unwrap();
    let port: u16 = line.split("0.0.0.0:").nth(1).and_then(|r| r.split_whitespace().next()).and_then(|p| p.parse().ok()).unwrap_or_else(|| panic!("no port in {line:?}"));
    let post = |auth: Option<&str>| {
        let mut headers = vec![("Content-Type", "application/json")];
        headers.extend(auth.map(|a| ("Authorization", a)));
        hairbake::service::client::request(&format!("127.0.0.1:{port}"), "POST", "/v1/bakes", &headers, b"{}").unwrap().status
    };
    let without = post(None);
    let with = post(Some(&format!("Bearer {token}")));
    let _ = child.kill();
    let _ = child.wait();
    assert_eq!(without, 401, "without the token");
    assert_ne!(with, 401, "with the token");
}

#[test]
fn render_lights_with_an_environment_file() {
    // A uniform grey EXR written here: the frame lit by it differs from the built-in sky's, and
    // under uniform light the left and right halves of the symmetric torus match closely.
    let dir = tempfile::tempdir().unwrap();
    exr::prelude::write_rgb_file(dir.path().join("grey.exr"), 32, 16, |_, _| (0.5f32, 0.5f32, 0.5f32)).unwrap();
    let base = ["render", "--strands", "1500", "--width", "64", "--height", "48"];
    let run = |extra: &[&str], out: &str| {
        let mut args: Vec<&str> = base.to_vec();
        args.extend_from_slice(extra);
        args.extend_from_slice(&["--out", out]);
        let o = hairbake(&args, dir.path());
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        read_exr(&dir.path().join(format!("{out}.exr"))).2
    };
    let sky = run(&[], "sky");
    let grey = run(&["--environment", "grey.exr"], "grey");
    assert!(grey.iter().flatten().all(|v| v.is_finite()));
    assert!(grey != sky, "the environment file changed nothing");
    let lum = |p: &[f32; 4]| p[0] + p[1] + p[2];
    let (w, h) = (64usize, 48usize);
    let half = |range: std::ops::Range<usize>| (0..h).flat_map(|y| range.clone().map(move |x| y * w + x)).map(|i| lum(&grey[i])).sum::<f32>();
    let (left, right) = (half(0..w / 2), half(w / 2..w));
    assert!((left / right - 1.0).abs() < 0.1, "uniform light, yet left {left} and right {right}");
    fails_with(&["render", "--environment", "missing.exr"], dir.path(), "missing.exr");
}

/// The numbers in a Markdown table row, in order (cells that do not start with one are skipped).
fn numbers(row: &str) -> Vec<f64> {
    row.split('|').filter_map(|c| c.trim().split(|ch: char| !(ch.is_ascii_digit() || ch == '.' || ch == '-')).next()?.parse().ok()).collect()
}

#[test]
fn the_bake_animation_and_service_benches_run_and_say_what_they_measure() {
    let dir = tempfile::tempdir().unwrap();
    let run = |args: &[&str]| {
        let o = hairbake(args, dir.path());
        assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8(o.stdout).unwrap()
    };
    // The bake: N_O error against the K = 256 reference falls with K and is zero at 256.
    let bake = run(&["bench", "bake", "--strands", "300", "--sample", "100", "--reference-rays", "256"]);
    let k_rows: Vec<Vec<f64>> = bake.lines().filter(|l| l.starts_with("| ") && l.contains(" deg |") && l.contains(" M |")).map(numbers).collect();
    assert_eq!(k_rows.iter().map(|r| r[0]).collect::<Vec<_>>(), vec![8.0, 16.0, 32.0, 64.0, 128.0, 256.0], "{bake}");
    let n_o: Vec<f64> = k_rows.iter().map(|r| r[r.len() - 2]).collect();
    assert!(n_o.windows(2).all(|w| w[1] < w[0]) && n_o[5] == 0.0, "N_O error by K: {n_o:?}\n{bake}");
    assert!(bake.contains("Traversal of the same") && bake.contains("Sources on the whole scene"), "{bake}");
    // Animation: per deformer, the rotated N_O's error grows with the amplitude.
    let anim = run(&["bench", "animation", "--strands", "300", "--width", "48", "--height", "36"]);
    for deformer in ["twist", "bend", "wave"] {
        let errors: Vec<f64> = anim.lines().filter(|l| l.starts_with(&format!("| {deformer} |"))).map(|l| numbers(l)[1]).collect();
        assert!(errors.len() >= 3 && errors.windows(2).all(|w| w[1] > w[0]), "{deformer}: {errors:?}\n{anim}");
    }
    // A re-shade's stages: every variant measured, the shaded points no more than those drawn,
    // the parallel output's bytes the sequential ones.
    let frame = run(&["bench", "frame", "--strands", "300", "--runs", "2", "--width", "64", "--height", "48"]);
    for row in ["| plan | afresh", "| plan | environment half from the plan cache", "| tessellate + shade |", "| rasterise |", "| EXR + PNG encode | one after", "| EXR + PNG encode | side by side"] {
        let line = frame.lines().find(|l| l.starts_with(row)).unwrap_or_else(|| panic!("no {row:?} in\n{frame}"));
        assert!(numbers(line).iter().all(|v| v.is_finite()) && line.contains(" ms ("), "{line}");
    }
    let shade = frame.lines().find(|l| l.starts_with("| tessellate + shade |")).unwrap();
    let counts: Vec<f64> = shade.split('|').nth(2).unwrap().split_whitespace().filter_map(|w| w.parse().ok()).collect();
    let (shaded, drawn) = (counts[0], counts[1]);
    assert!(shaded > 0.0 && shaded <= drawn && drawn == 300.0 * 9.0 * 2.0 + 300.0, "{shade}");
    assert!(frame.contains("bytes equal the sequential ones"), "{frame}");
    // The service: the three paths and the loads, every figure a finite number.
    let service = run(&["bench", "service", "--strands", "300"]);
    for row in ["| warm bake: shade + encode |", "| frame cache |", "| cached frame | 64 |", "| re-shade (128 x 96) | 8 |"] {
        let line = service.lines().find(|l| l.contains(row)).unwrap_or_else(|| panic!("no {row:?} in\n{service}"));
        assert!(!numbers(line).is_empty() && numbers(line).iter().all(|v| v.is_finite()), "{line}");
    }
}

#[test]
fn serve_refuses_timeouts_and_caps_it_cannot_honour() {
    let dir = tempfile::tempdir().unwrap();
    for (args, says) in [
        (&["serve", "--header-timeout", "0"][..], "must be above 0"),
        (&["serve", "--body-timeout", "nan"][..], "must be above 0"),
        (&["serve", "--shutdown-deadline", "soon"][..], "is not a number of seconds"),
        (&["serve", "--max-connections", "0"][..], "--max-connections"),
        (&["serve", "--retain-days=-1"][..], "must be in [0, 36500] days"),
    ] {
        let out = common::hairbake(args, dir.path());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(says), "{args:?}: {err}");
    }
}

/// A `width` x `height` Radiance probe: a dim sky with one bright texel.
fn write_probe(path: &Path, width: u32, height: u32, bright: f32) {
    let pixels: Vec<image::Rgb<f32>> = (0..width * height).map(|i| if i == width + 3 { image::Rgb([bright; 3]) } else { image::Rgb([0.5, 0.6, 0.8]) }).collect();
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    image::codecs::hdr::HdrEncoder::new(file).encode(&pixels, width as usize, height as usize).unwrap();
}

#[test]
fn bench_docs_rewrites_every_block_and_its_docs_and_checks_its_inputs_first() {
    let dir = tempfile::tempdir().unwrap();
    let probes = dir.path().join("probes");
    std::fs::create_dir(&probes).unwrap();
    write_probe(&probes.join("grace.hdr"), 32, 16, 400.0);
    write_probe(&probes.join("pisa.hdr"), 32, 16, 40.0);
    let block = |name: &str| format!("<!-- {name}:begin -->\nold\n<!-- {name}:end -->\n");
    let readme = format!("intro\n{}middle\n{}{}end\n", block("accuracy-default"), block("accuracy-grace"), block("split"));
    let args = ["bench", "docs", "--quick", "--probes", "probes", "--readme", "R.md", "--docs", "d", "--work", "w"];
    // A missing block or probe is refused before any work, and nothing is written.
    let missing = readme.replace("<!-- accuracy-grace:end -->\n", "");
    std::fs::write(dir.path().join("R.md"), &missing).unwrap();
    fails_with(&args, dir.path(), "no <!-- accuracy-grace:begin --> ... <!-- accuracy-grace:end --> block");
    std::fs::write(dir.path().join("R.md"), &readme).unwrap();
    let mut no_probes = args;
    no_probes[4] = "nowhere";
    fails_with(&no_probes, dir.path(), "--probes nowhere: no grace.hdr there");
    assert!(!dir.path().join("d").exists() && !dir.path().join("w").exists());
    assert_eq!(std::fs::read_to_string(dir.path().join("R.md")).unwrap(), readme);

    let out = hairbake(&args, dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = std::fs::read_to_string(dir.path().join("R.md")).unwrap();
    assert!(!text.contains("old") && text.starts_with("intro\n") && text.contains("middle\n") && text.ends_with("end\n"), "{text}");
    let inside = |name: &str| {
        let (b, e) = (format!("<!-- {name}:begin -->"), format!("<!-- {name}:end -->"));
        text[text.find(&b).unwrap() + b.len()..text.find(&e).unwrap()].to_string()
    };
    let default = inside("accuracy-default");
    assert!(default.contains("Still frame:") && default.contains("Animated frame") && default.contains("| **the default path: planned source, calibrated, lights + residual**"), "{default}");
    let grace = inside("accuracy-grace");
    assert!(grace.contains("Still frame:") && !grace.contains("Animated frame") && grace.contains("| reference"), "{grace}");
    let split = inside("split");
    for lighting in ["scene's", "sky, no sun", "grace", "pisa"] {
        assert!(split.contains(&format!("| 3000 | {lighting} |")), "{lighting} missing:\n{split}");
    }
    for file in [
        "accuracy-default.md",
        "accuracy-default-still.png",
        "accuracy-default-still.svg",
        "accuracy-default-animated.svg",
        "accuracy-default-reference.png",
        "accuracy-default-default-path.png",
        "accuracy-default-heat-seed-planned.png",
        "accuracy-default-heat-seed-skin-source.png",
        "accuracy-grace.md",
        "accuracy-grace-still.png",
        "accuracy-split.md",
    ] {
        assert!(dir.path().join("d").join(file).is_file(), "docs/{file} missing");
    }
    assert!(!dir.path().join("d/accuracy-grace-animated.png").exists());
}

#[test]
fn bench_speed_times_every_command_and_says_what_it_left_out() {
    let dir = tempfile::tempdir().unwrap();
    let small = ["--runs", "1", "--strands", "300", "--width", "32", "--height", "24"];
    let speed = |extra: &[&str]| {
        let args: Vec<&str> = ["bench", "speed"].iter().copied().chain(small).chain(extra.iter().copied()).collect();
        let out = hairbake(&args, dir.path());
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).to_string()
    };
    let rows = |report: &str| report.lines().filter(|l| l.starts_with("| ") && l.ends_with(" s |")).count();
    // No probe: the four hairbake commands, and the lit frame and Cycles named as left out.
    let report = speed(&["--probe", "missing.hdr"]);
    assert_eq!(rows(&report), 4, "{report}");
    assert!(report.contains("re-shade") && report.contains("50 strands") && report.contains("300 strands"), "{report}");
    assert!(report.contains("left out: no probe at missing.hdr") && report.contains(" cores; 1 alternating rounds"), "{report}");
    // A probe (a small frame of our own, 2:1) but no Blender: the lit frame runs, Cycles is named.
    let out = hairbake(&["render", "--strands", "300", "--width", "64", "--height", "32", "--out", "probe"], dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report = speed(&["--probe", "probe.exr", "--blender", "no/such/blender"]);
    assert_eq!(rows(&report), 5, "{report}");
    assert!(report.contains("lit by probe.exr") && report.contains("Cycles left out: `no/such/blender` does not run here"), "{report}");
    // With Blender installed, Cycles renders the same scene and the ratio is printed.
    if hairbake::measure::speed::blender_version(Path::new("blender")).is_none() {
        eprintln!("skipped: Blender is not installed (apt-get install blender), so Cycles was not run");
        return;
    }
    let report = speed(&["--probe", "probe.exr", "--cycles-samples", "1", "--work", "with-cycles"]);
    assert_eq!(rows(&report), 6, "{report}");
    assert!(report.contains("Cycles (CPU), 1 samples") && report.contains("Cycles / hairbake"), "{report}");
    let png = image::open(dir.path().join("with-cycles/cycles.png")).unwrap();
    assert_eq!((png.width(), png.height()), (32, 24));
}

#[test]
fn strands_without_length_and_repeated_faces_are_left_out_and_said_so() {
    // 3,000 strands of ten CPs at one point, and 50,000 copies of one skin face: each made every
    // ray or closest-point search near them test all of them (a render that never ended).
    let dir = tempfile::tempdir().unwrap();
    let o = hairbake::glam::Vec3::new(0.0, 0.0, 0.0);
    let mut strands = vec![vec![o; 10]; 3000];
    strands.push(vec![o, hairbake::glam::Vec3::new(0.0, 0.0, 0.5)]);
    let file = hairbake::strands::cyhair::HairFile { hair: hairbake::strands::Hair::from_strands(&strands, 0.01), transparency: None, colors: None, info: String::new() };
    std::fs::write(dir.path().join("point.hair"), hairbake::strands::cyhair::encode(&file).unwrap()).unwrap();
    let mut obj = String::from("v -1 -1 0\nv 1 -1 0\nv 0 1 0\n");
    obj += &"f 1 2 3\n".repeat(50_000);
    std::fs::write(dir.path().join("one.obj"), obj).unwrap();
    std::fs::write(dir.path().join("scene.json"), r#"{"hair": {"file": {"path": "point.hair"}}, "skin": {"obj": {"path": "one.obj"}}, "image": {"width": 48, "height": 36}}"#).unwrap();
    for source in ["skin", "raytrace"] {
        let out = hairbake(&["render", "--scene", "scene.json", "--source", source, "--out", "f"], dir.path());
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(stdout.contains("1 strands, 2 control points") && stdout.contains("left out 3000 strands without length"), "{stdout}");
        assert!(stdout.contains("skin 1 triangles") && stdout.contains("left out 49999 skin faces"), "{stdout}");
    }
}
