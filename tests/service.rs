//! The bake service over real HTTP on loopback (port 0), through the library's own client.

mod common;

use common::{ResponseExt, Server};
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

const SMALL: &str = r#"{"scene": "furry-torus", "strands": 300, "source": "skin"}"#;

/// Submits `SMALL` to `server` and waits until it has succeeded; its id.
fn baked(server: &Server) -> String {
    let id = server.post_json("/v1/bakes", SMALL).body_json()["id"].as_str().unwrap().to_string();
    assert_eq!(server.wait(&id)["state"], "succeeded");
    id
}

#[test]
fn submit_poll_and_fetch_frames_with_etags() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    assert_eq!(server.get("/healthz").status, 200);
    assert_eq!(server.get("/readyz").status, 200);
    let doc = server.get("/openapi.yaml");
    assert_eq!(doc.status, 200);
    assert!(String::from_utf8_lossy(&doc.body).starts_with("openapi: 3.1.0"));

    let r = server.post_json("/v1/bakes", SMALL);
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.body_json()["id"].as_str().unwrap().to_string();
    assert_eq!(r.header("location"), Some(format!("/v1/bakes/{id}").as_str()));
    // Progress as Server-Sent Events, to the end of the bake.
    let events = server.get(&format!("/v1/bakes/{id}/events"));
    // The bake records the plan it followed.
    let status = server.wait(&id);
    let plan = status["plan"].as_array().unwrap_or_else(|| panic!("no plan in {status}"));
    assert_eq!(plan[0]["effect"], "occlusion source");
    assert_eq!(plan[0]["decision"], "nearest skin point");
    assert_eq!(events.status, 200);
    assert_eq!(events.header("content-type"), Some("text/event-stream"));
    let text = String::from_utf8(events.body).unwrap();
    let data: Vec<serde_json::Value> =
        text.lines().filter_map(|l| l.strip_prefix("data: ")).map(|d| serde_json::from_str(d).unwrap()).collect();
    assert!(text.contains("event: progress"));
    assert_eq!(data.last().unwrap()["state"], "succeeded");
    assert!(data.windows(2).all(|w| w[0]["progress"].as_f64() <= w[1]["progress"].as_f64()));
    server.get(&format!("/v1/bakes/{}/events", "0".repeat(64))).problem(404);
    let done = server.wait(&id);
    assert_eq!(done["state"], "succeeded", "{done}");
    assert_eq!(done["progress"], 1.0);

    // An Idempotency-Key binds to one request.
    let json = ("Content-Type", "application/json");
    let keyed = server.request("POST", "/v1/bakes", &[json, ("Idempotency-Key", "k-1")], SMALL.as_bytes());
    assert_eq!(keyed.body_json()["id"], id.as_str());
    let other = r#"{"scene": "furry-torus", "strands": 301, "source": "skin"}"#;
    assert!(server.request("POST", "/v1/bakes", &[json, ("Idempotency-Key", "k-1")], other.as_bytes()).problem(422).contains("another request"));
    // The same request again is the same, finished bake.
    let again = server.post_json("/v1/bakes", SMALL);
    assert_eq!(again.status, 200);
    assert_eq!(again.body_json()["id"], id.as_str());

    let png = server.get(&format!("/v1/bakes/{id}/frames/0?format=png&width=64&height=48"));
    assert_eq!(png.status, 200);
    assert_eq!(png.header("content-type"), Some("image/png"));
    assert_eq!(&png.body[..8], b"\x89PNG\r\n\x1a\n");
    let img = image::load_from_memory(&png.body).unwrap();
    assert_eq!((img.width(), img.height()), (64, 48));
    let etag = png.header("etag").unwrap().to_string();
    let cached = server.request("GET", &format!("/v1/bakes/{id}/frames/0?format=png&width=64&height=48"), &[("If-None-Match", &etag)], b"");
    assert_eq!(cached.status, 304);
    let exr = server.get(&format!("/v1/bakes/{id}/frames/0?format=exr&width=32&height=24"));
    assert_eq!(exr.status, 200);
    assert_eq!(&exr.body[..4], &[0x76, 0x2f, 0x31, 0x01]);
    // The frame cache serves the same bytes.
    let png2 = server.get(&format!("/v1/bakes/{id}/frames/0?format=png&width=64&height=48"));
    assert_eq!(png2.body, png.body);
    let metrics = String::from_utf8(server.get("/metrics").body).unwrap();
    for line in ["hairbake_bakes{state=\"succeeded\"} 1", "hairbake_frame_cache_total{outcome=\"hit\"} 1", "hairbake_frame_cache_total{outcome=\"miss\"} 2", "hairbake_bake_seconds_count 1", "hairbake_queue_depth 0"] {
        assert!(metrics.lines().any(|l| l == line), "{line} missing from\n{metrics}");
    }
    server.stop();
}

#[test]
fn every_documented_route_is_served_and_only_with_its_methods() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    for (path, methods) in hairbake::service::api::ROUTES {
        let concrete = path.replace("{id}", &"0".repeat(64)).replace("{n}", "0");
        for method in ["GET", "POST", "DELETE", "PUT"] {
            let r = server.request(method, &concrete, &[("Content-Type", "application/json")], b"{}");
            let listed = methods.contains(&method.to_ascii_lowercase().as_str());
            let routed = r.status != 405 && !String::from_utf8_lossy(&r.body).contains("no such route");
            assert_eq!(routed, listed, "{method} {path}: {}", r.status);
        }
    }
    server.stop();
}

const TOKEN: &str = "correct-horse-battery-staple";

/// A server on `dir` that wants `TOKEN` for changes.
fn with_token(dir: &std::path::Path) -> Server {
    Server::start_with(hairbake::service::Config { token: Some(TOKEN.into()), ..hairbake::service::Config::new(dir.to_path_buf()) })
}

#[test]
fn with_a_token_changes_need_it_and_reads_do_not() {
    let dir = tempfile::tempdir().unwrap();
    let server = with_token(dir.path());
    let json = ("Content-Type", "application/json");
    let r = server.request("POST", "/v1/bakes", &[json], SMALL.as_bytes());
    assert!(r.problem(401).contains("bearer token"));
    assert_eq!(r.header("www-authenticate"), Some("Bearer"));
    server.request("POST", "/v1/bakes", &[json, ("Authorization", "Bearer wrong-token-wrong-token!")], SMALL.as_bytes()).problem(401);
    server.request("POST", "/v1/bakes", &[json, ("Authorization", TOKEN)], SMALL.as_bytes()).problem(401);
    let bearer = format!("Bearer {TOKEN}");
    let r = server.request("POST", "/v1/bakes", &[json, ("Authorization", &bearer)], SMALL.as_bytes());
    assert_eq!(r.status, 202);
    let id = r.body_json()["id"].as_str().unwrap().to_string();
    assert_eq!(server.get(&format!("/v1/bakes/{id}")).status, 200);
    server.request("DELETE", &format!("/v1/bakes/{id}"), &[], b"").problem(401);
    assert_eq!(server.wait(&id)["state"], "succeeded");
    server.stop();
}

#[test]
fn identical_concurrent_submissions_share_one_bake() {
    let dir = tempfile::tempdir().unwrap();
    let server = std::sync::Arc::new(Server::start(dir.path()));
    let body = r#"{"scene": "furry-torus", "strands": 500, "source": "skin"}"#;
    let ids: Vec<String> = (0..200)
        .map(|_| {
            let s = server.clone();
            std::thread::spawn(move || {
                let r = s.post_json("/v1/bakes", body);
                assert!(r.status == 202 || r.status == 200, "{}", r.status);
                r.body_json()["id"].as_str().unwrap().to_string()
            })
        })
        .collect::<Vec<_>>()
        .into_iter()
        .map(|t| t.join().unwrap())
        .collect();
    assert!(ids.iter().all(|i| i == &ids[0]));
    assert_eq!(server.wait(&ids[0])["state"], "succeeded");
    // One record, one bake file, and the bake ran once.
    assert_eq!(std::fs::read_dir(dir.path().join("bakes")).unwrap().count(), 1);
    let metrics = String::from_utf8(server.get("/metrics").body).unwrap();
    assert!(metrics.lines().any(|l| l == "hairbake_bake_seconds_count 1"), "{metrics}");
    std::sync::Arc::try_unwrap(server).ok().unwrap().stop();
}

#[test]
fn the_frame_cache_keeps_to_its_cap_least_recently_used_first() {
    let dir = tempfile::tempdir().unwrap();
    let frame_bytes = || -> u64 { std::fs::read_dir(dir.path().join("frames")).unwrap().flatten().map(|e| e.metadata().unwrap().len()).sum() };
    // First learn how big one frame is (with its checksum); then restart with room for two and
    // a half, so that every third frame evicts one.
    let server = Server::start(dir.path());
    let id = baked(&server);
    let frame = |w: u32| format!("/v1/bakes/{id}/frames/0?width={w}&height=24");
    let first = server.get(&frame(30));
    assert_eq!(first.status, 200);
    let one = frame_bytes();
    server.stop();
    let cap = one * 5 / 2;
    // No frames in memory: every hit goes to disk.
    let config = hairbake::service::Config { frame_cache_bytes: cap, hot_frame_bytes: 0, ..hairbake::service::Config::new(dir.path().to_path_buf()) };
    let server = Server::start_with(config);
    // Which sizes are on disk (each frame's file is named by its key).
    let stored = |w: u32| dir.path().join("frames").join(format!("{}.png", hairbake::service::store::frame_key(&id, 0, "png", w, 24))).exists();
    std::thread::sleep(std::time::Duration::from_millis(20));
    for w in [31, 32, 33, 34, 35] {
        assert_eq!(server.get(&frame(w)).status, 200);
        // Keep 31 in use: it must outlive frames written after it.
        assert_eq!(server.get(&frame(31)).status, 200);
        assert!(frame_bytes() <= cap, "frames take {} bytes, the cap is {cap}", frame_bytes());
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    assert!(!stored(30), "the least recently used frame is still stored");
    assert!(stored(31) && stored(35), "the frame in use and the newest were evicted");
    // Evicted frames are rendered again, identically.
    let again = server.get(&frame(30));
    assert_eq!(again.status, 200);
    assert!(again.body == first.body, "the re-rendered frame differs");
    // The bake itself is never evicted.
    assert!(dir.path().join(format!("bakes/{id}.hbake")).exists());
    server.stop();
}

#[test]
fn hostile_input_gets_the_right_problem() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    assert!(server.post_json("/v1/bakes", "{not json").problem(400).contains("malformed JSON"));
    assert!(server.post_json("/v1/bakes", r#"{"scene": "furry-torus", "strands": "many"}"#).problem(422).contains("strands"));
    assert!(server.post_json("/v1/bakes", r#"{"scene": "furry-torus", "colour": 1}"#).problem(422).contains("unknown field"));
    assert!(server.post_json("/v1/bakes", r#"{"scene": "elsewhere"}"#).problem(422).contains("unknown built-in scene"));
    assert!(server.post_json("/v1/bakes", r#"{"scene": "furry-torus", "strands": 4000000000}"#).problem(422).contains("strands"));
    assert!(server.post_json("/v1/bakes", r#"{"scene": "furry-torus", "rays": 0}"#).problem(422).contains("rays"));
    let traversal = r#"{"scene": {"environment": {"file": {"path": "../../etc/passwd"}}}}"#;
    assert!(server.post_json("/v1/bakes", traversal).problem(422).contains("environment.file.path"));
    let cps = r#"{"scene": {"hair": {"groom": {"strands": 400000, "cps_per_strand": 200}}}}"#;
    assert!(server.post_json("/v1/bakes", cps).problem(422).contains("strands x cps_per_strand"));
    let wide = r#"{"scene": {"image": {"width": 8000, "height": 10}}}"#;
    assert!(server.post_json("/v1/bakes", wide).problem(422).contains("image: width and height at most 4096"));
    let frames = r#"{"scene": {"animation": {"deform": {"frames": 1000000}}}}"#;
    assert!(server.post_json("/v1/bakes", frames).problem(422).contains("animation.deform.frames"));
    assert!(server.post_json("/v1/bakes", traversal).problem(422).contains("file references"));
    let bad_scene = r#"{"scene": {"occlusion": {"inner_radius": 2}}}"#;
    assert!(server.post_json("/v1/bakes", bad_scene).problem(422).contains("occlusion.inner_radius"));
    // Over the limit, declared: the server reads it to the end before its 413, so the client,
    // still sending, gets the answer and not a reset (once a flaky broken pipe here).
    for size in [2 << 20, 6 << 20, 2 << 20] {
        let huge = vec![b' '; size];
        assert!(server.request("POST", "/v1/bakes", &[("Content-Type", "application/json")], &huge).problem(413).contains("limit"));
    }
    let unknown = "0".repeat(64);
    server.get(&format!("/v1/bakes/{unknown}")).problem(404);
    server.get("/v1/bakes/not-an-id").problem(404);
    server.request("DELETE", &format!("/v1/bakes/{unknown}"), &[], b"").problem(404);
    server.get(&format!("/v1/bakes/{unknown}/frames/0")).problem(404);
    server.get("/v1/nothing-here").problem(404);

    // Frames of a real bake: negative, huge, out-of-range numbers and bad formats.
    let id = baked(&server);
    assert!(server.get(&format!("/v1/bakes/{id}/frames/-1")).problem(400).contains("not a frame number"));
    assert!(server.get(&format!("/v1/bakes/{id}/frames/99999999999")).problem(400).contains("not a frame number"));
    assert!(server.get(&format!("/v1/bakes/{id}/frames/1")).problem(404).contains("1 frame"));
    assert!(server.get(&format!("/v1/bakes/{id}/frames/0?format=gif")).problem(400).contains("png or exr"));
    assert!(server.get(&format!("/v1/bakes/{id}/frames/0?width=100000")).problem(400).contains("width and height"));
    // The server is still up and still serves.
    assert_eq!(server.get(&format!("/v1/bakes/{id}/frames/0?width=16&height=12")).status, 200);
    server.stop();
}

#[test]
fn a_bake_accepted_before_a_restart_finishes_after_it() {
    let dir = tempfile::tempdir().unwrap();
    // A ray-traced bake long enough to be running when the server stops.
    let server = Server::start(dir.path());
    let r = server.post_json("/v1/bakes", SLOW);
    assert_eq!(r.status, 202);
    let id = r.body_json()["id"].as_str().unwrap().to_string();
    let queued_too = server.post_json("/v1/bakes", SMALL).body_json()["id"].as_str().unwrap().to_string();
    std::thread::sleep(Duration::from_millis(300));
    server.stop();
    // Nothing half-written is in the store: no bake file, no temporary file.
    assert_eq!(std::fs::read_dir(dir.path().join("bakes")).unwrap().count(), 0);
    // Both are still recorded and unfinished.
    let server = Server::start(dir.path());
    let state = server.get(&format!("/v1/bakes/{id}")).body_json()["state"].as_str().unwrap().to_string();
    assert!(state == "queued" || state == "running", "{state}");
    // Cancel the slow one to keep the test short; the small one must finish.
    assert_eq!(server.request("DELETE", &format!("/v1/bakes/{id}"), &[], b"").status, 202);
    assert_eq!(server.wait(&id)["state"], "canceled");
    assert_eq!(server.wait(&queued_too)["state"], "succeeded");
    assert!(!dir.path().join(format!("bakes/{id}.hbake")).exists());
    server.stop();
}

#[test]
fn a_job_renders_its_frames_after_its_bake_and_pages_list_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    let bake = r#"{"scene": {"hair": {"groom": {"strands": 300}}, "animation": {"deform": {"deformer": "bend", "amplitude": 0.5, "frames": 6}}}, "source": "skin"}"#;
    let body = format!(r#"{{"bake": {bake}, "first": 1, "last": 3, "priority": 5, "width": 40, "height": 30}}"#);
    let r = server.post_json("/v1/jobs", &body);
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.body_json()["id"].as_str().unwrap().to_string();
    assert_eq!(r.header("location"), Some(format!("/v1/jobs/{id}").as_str()));
    let start = Instant::now();
    let job = loop {
        let v = server.get(&format!("/v1/jobs/{id}")).body_json();
        if v["state"] == "succeeded" || v["state"] == "failed" {
            break v;
        }
        assert!(start.elapsed() < Duration::from_secs(60), "{v}");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(job["state"], "succeeded", "{job}");
    let frames = job["frames"].as_array().unwrap();
    assert_eq!(frames.iter().map(|f| f["frame"].as_u64().unwrap()).collect::<Vec<_>>(), vec![1, 2, 3]);
    // Each frame is served from the cache the job filled.
    let before = String::from_utf8(server.get("/metrics").body).unwrap();
    for f in frames {
        let png = server.get(f["url"].as_str().unwrap());
        assert_eq!(png.status, 200);
        assert_eq!(image::load_from_memory(&png.body).unwrap().width(), 40);
    }
    let after = String::from_utf8(server.get("/metrics").body).unwrap();
    let misses = |m: &str| m.lines().find(|l| l.starts_with("hairbake_frame_cache_total{outcome=\"miss\"}")).unwrap().to_string();
    assert_eq!(misses(&before), misses(&after), "serving a job's frames rendered nothing new");
    // The same job again is the same job; a second job pages after it.
    assert_eq!(server.post_json("/v1/jobs", &body).body_json()["id"], id.as_str());
    let other = format!(r#"{{"bake": {bake}, "first": 0, "last": 0}}"#);
    let other_id = server.post_json("/v1/jobs", &other).body_json()["id"].as_str().unwrap().to_string();
    let page = server.get("/v1/jobs?limit=1").body_json();
    assert_eq!(page["jobs"][0]["id"], id.as_str());
    let next = page["next"].as_str().unwrap();
    let page2 = server.get(&format!("/v1/jobs?limit=1&after={next}")).body_json();
    assert_eq!(page2["jobs"][0]["id"], other_id.as_str());
    // Bad jobs.
    let beyond = format!(r#"{{"bake": {bake}, "first": 2, "last": 6}}"#);
    assert!(server.post_json("/v1/jobs", &beyond).problem(422).contains("the shot's frames"));
    assert!(server.post_json("/v1/jobs", r#"{"bake": {"scene": "furry-torus"}, "first": 0}"#).problem(422).contains("last"));
    assert!(server.post_json("/v1/jobs", r#"{"bake": {"scene": "nowhere"}, "first": 0, "last": 0}"#).problem(422).contains("bake.scene"));
    server.get(&format!("/v1/jobs/{}", "0".repeat(64))).problem(404);
    server.get("/v1/jobs?limit=0").problem(400);
    server.get("/v1/jobs?after=nope").problem(400);
    server.stop();
}

#[test]
fn an_accepted_job_survives_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let body = r#"{"bake": {"scene": "furry-torus", "strands": 2000, "source": "raytrace", "rays": 64}, "first": 0, "last": 0, "width": 24, "height": 18}"#;
    let server = Server::start(dir.path());
    let r = server.post_json("/v1/jobs", body);
    assert_eq!(r.status, 202);
    let id = r.body_json()["id"].as_str().unwrap().to_string();
    server.stop();
    let server = Server::start(dir.path());
    let start = Instant::now();
    loop {
        let v = server.get(&format!("/v1/jobs/{id}")).body_json();
        if v["state"] == "succeeded" {
            break;
        }
        assert!(v["state"] != "failed", "{v}");
        assert!(start.elapsed() < Duration::from_secs(120), "{v}");
        std::thread::sleep(Duration::from_millis(50));
    }
    server.stop();
}

/// A unit cube as OBJ text, `size` on a side.
fn cube_obj(size: f32) -> String {
    let h = size / 2.0;
    let mut s = String::new();
    for i in 0..8 {
        let c = |b: usize| if i & b != 0 { h } else { -h };
        s.push_str(&format!("v {} {} {}\n", c(1), c(2), c(4)));
    }
    // Outward-facing quads as triangle pairs (1-based).
    for f in [[1, 3, 4, 2], [5, 6, 8, 7], [1, 2, 6, 5], [3, 7, 8, 4], [1, 5, 7, 3], [2, 4, 8, 6]] {
        s.push_str(&format!("f {} {} {}\nf {} {} {}\n", f[0], f[1], f[2], f[0], f[2], f[3]));
    }
    s
}

#[test]
fn file_references_stay_inside_the_files_directory() {
    let dir = tempfile::tempdir().unwrap();
    let files = tempfile::tempdir().unwrap();
    let outside = tempfile::tempdir().unwrap();
    std::fs::write(files.path().join("cube.obj"), cube_obj(1.2)).unwrap();
    std::fs::create_dir(files.path().join("sub")).unwrap();
    std::fs::write(files.path().join("sub/cube.obj"), cube_obj(1.2)).unwrap();
    std::fs::write(outside.path().join("secret.obj"), cube_obj(1.0)).unwrap();
    std::os::unix::fs::symlink(outside.path().join("secret.obj"), files.path().join("link.obj")).unwrap();
    let config = hairbake::service::Config { files: Some(files.path().to_path_buf()), ..hairbake::service::Config::new(dir.path().to_path_buf()) };
    let server = Server::start_with(config);
    let request = |path: &str| {
        let path = serde_json::to_string(path).unwrap();
        format!(r#"{{"scene": {{"skin": {{"obj": {{"path": {path}}}}}, "hair": {{"groom": {{"strands": 300}}}}}}, "source": "skin"}}"#)
    };
    // Inside: accepted, baked from the file, and rendered.
    let r = server.post_json("/v1/bakes", &request("cube.obj"));
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.body_json()["id"].as_str().unwrap().to_string();
    assert_eq!(server.wait(&id)["state"], "succeeded");
    assert_eq!(server.get(&format!("/v1/bakes/{id}/frames/0?width=40&height=30")).status, 200);
    // The same file by another name inside is the same bake; the same name with other content
    // is a new one.
    let abs = files.path().join("cube.obj").to_string_lossy().into_owned();
    assert_eq!(server.post_json("/v1/bakes", &request(&abs)).body_json()["id"], id.as_str());
    // Bakes read the store's copy of a file, named by its content: the same content by another
    // name is the same bake.
    let copy = server.post_json("/v1/bakes", &request("sub/cube.obj")).body_json()["id"].as_str().unwrap().to_string();
    assert_eq!(copy, id, "the same content under another name");
    std::fs::write(files.path().join("cube.obj"), cube_obj(1.3)).unwrap();
    assert_ne!(server.post_json("/v1/bakes", &request("cube.obj")).body_json()["id"], id.as_str(), "changed content, same id");
    // Outside, by every route: refused with the field named.
    let detail = server.post_json("/v1/bakes", &request("../x/secret.obj")).problem(422);
    assert!(detail.contains("skin.obj.path") && detail.contains(".."), "{detail}");
    // One refusal for every path that is not a file inside: nothing tells whether something
    // exists outside.
    let secret = outside.path().join("secret.obj").to_string_lossy().into_owned();
    let nothing = outside.path().join("nothing.obj").to_string_lossy().into_owned();
    let refusal = |path: &str| server.post_json("/v1/bakes", &request(path)).problem(422).replace(&format!("{path:?}"), "PATH");
    let uniform = refusal(&secret);
    assert!(uniform.contains("skin.obj.path: PATH is not a file inside the server's files directory"), "{uniform}");
    for path in [nothing.as_str(), "link.obj", "missing.obj", "sub", "/etc/passwd", "/nonexistent/x.obj"] {
        assert_eq!(refusal(path), uniform, "{path}");
    }
    server.stop();
}

#[test]
fn a_file_changed_after_its_submission_is_baked_as_submitted_and_errors_show_no_server_paths() {
    let dir = tempfile::tempdir().unwrap();
    let files = tempfile::tempdir().unwrap();
    std::fs::write(files.path().join("cube.obj"), cube_obj(1.2)).unwrap();
    std::fs::write(files.path().join("broken.obj"), "v 0 0 0\nf 1 2 3\n").unwrap();
    let config = hairbake::service::Config { files: Some(files.path().to_path_buf()), ..hairbake::service::Config::new(dir.path().to_path_buf()) };
    let server = Server::start_with(config);
    let request = |path: &str| format!(r#"{{"scene": {{"skin": {{"obj": {{"path": "{path}"}}}}, "hair": {{"groom": {{"strands": 300}}}}}}, "source": "skin"}}"#);
    // The worker is busy, so this one waits in the queue while its file is replaced by garbage.
    let slow = server.post_json("/v1/bakes", SLOW).body_json()["id"].as_str().unwrap().to_string();
    wait_running(&server, &slow);
    let id = server.post_json("/v1/bakes", &request("cube.obj")).body_json()["id"].as_str().unwrap().to_string();
    std::fs::write(files.path().join("cube.obj"), "not an OBJ").unwrap();
    assert_eq!(server.request("DELETE", &format!("/v1/bakes/{slow}"), &[], b"").status, 202);
    assert_eq!(server.wait(&id)["state"], "succeeded");
    // A file that fails only when baked: its error names the field and the file, never where
    // the server keeps its data or reads its files.
    let broken = server.post_json("/v1/bakes", &request("broken.obj")).body_json()["id"].as_str().unwrap().to_string();
    let v = server.wait(&broken);
    assert_eq!(v["state"], "failed", "{v}");
    let error = v["error"].as_str().unwrap();
    assert!(error.contains("skin.obj.path"), "{error}");
    for private in [dir.path(), files.path()] {
        let p = private.to_string_lossy();
        assert!(!error.contains(p.as_ref()), "{error} shows {p}");
    }
    server.stop();
}

#[test]
fn event_streams_are_capped_and_free_their_place_when_done() {
    let dir = tempfile::tempdir().unwrap();
    let config = hairbake::service::Config { max_streams: 1, ..hairbake::service::Config::new(dir.path().to_path_buf()) };
    let server = Server::start_with(config);
    // Long enough to still run while the second stream is asked for; canceled after.
    let id = server.post_json("/v1/bakes", r#"{"scene": "furry-torus", "strands": 20000, "rays": 512, "source": "raytrace"}"#).body_json()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let mut first = TcpStream::connect(&server.addr).unwrap();
    write!(first, "GET /v1/bakes/{id}/events HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n").unwrap();
    let mut head = [0u8; 12];
    first.read_exact(&mut head).unwrap();
    assert_eq!(&head, b"HTTP/1.1 200");
    let refused = server.get(&format!("/v1/bakes/{id}/events"));
    assert!(refused.problem(503).contains("event streams are open"));
    assert!(refused.header("retry-after").is_some());
    // Canceling ends the first stream with the final state, and frees its place.
    assert_eq!(server.request("DELETE", &format!("/v1/bakes/{id}"), &[], b"").status, 202);
    let mut rest = Vec::new();
    first.read_to_end(&mut rest).unwrap();
    assert!(String::from_utf8_lossy(&rest).contains(r#""state":"canceled""#));
    let again = server.get(&format!("/v1/bakes/{id}/events"));
    assert_eq!(again.status, 200);
    assert!(String::from_utf8(again.body).unwrap().contains(r#""state":"canceled""#));
    server.stop();
}

#[test]
fn a_stored_bake_without_the_calibration_is_made_again_not_served() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    let id = baked(&server);
    // What a server from before the calibration stored: the same bake, uncalibrated.
    let scene = common::default_scene(300, 1024, 768);
    let session = hairbake::pipeline::Session::new(scene, &hairbake::pipeline::Planning::AsWritten);
    let options = hairbake::pipeline::BakeOptions { source: hairbake::bake::Source::Skin, ..Default::default() };
    let (old, _) = session.bake(&options, None, &|_, _| {}, &std::sync::atomic::AtomicBool::new(false)).unwrap();
    let path = dir.path().join(format!("bakes/{id}.hbake"));
    std::fs::write(&path, hairbake::bake::file::encode(&old)).unwrap();
    let frame = format!("/v1/bakes/{id}/frames/0?width=32&height=24");
    assert!(server.get(&frame).problem(409).contains("not calibrated"));
    assert_eq!(server.wait(&id)["state"], "succeeded");
    assert_eq!(server.get(&frame).status, 200);
    let rebaked = hairbake::bake::file::decode(&std::fs::read(&path).unwrap(), None).unwrap();
    assert!(rebaked.info.calibration.skin().is_some(), "{:?}", rebaked.info.calibration);
    server.stop();
}

#[test]
fn an_idle_job_worker_waits_for_a_change_instead_of_polling() {
    // The job worker looks for work once per change to the store (and once per 5 s safety
    // timeout). Idle for 1.5 s it looks at most twice (its first look, and one for a change the
    // start-up may make); a worker polling every 100 ms would look 15 times. Then a write wakes it.
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    let looks = |server: &Server| -> u64 {
        let m = String::from_utf8(server.get("/metrics").body).unwrap();
        m.lines().find_map(|l| l.strip_prefix("hairbake_job_worker_looks_total ")).expect("the counter is exported").trim().parse().unwrap()
    };
    std::thread::sleep(Duration::from_millis(1500));
    let idle = looks(&server);
    assert!((1..=2).contains(&idle), "an idle worker looked {idle} times in 1.5 s");
    baked(&server);
    let start = Instant::now();
    while looks(&server) == idle {
        assert!(start.elapsed() < Duration::from_secs(4), "a finished bake did not wake the job worker");
        std::thread::sleep(Duration::from_millis(20));
    }
    server.stop();
}

#[test]
fn service_frames_follow_the_plan_as_the_cli_render_does() {
    // The same scene, source and size through the service and through `hairbake render`
    // (which follows the plan, calibration included): the same pixels; `--no-plan` differs.
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(&dir.path().join("data"));
    let id = baked(&server);
    let served = server.get(&format!("/v1/bakes/{id}/frames/0?format=png&width=40&height=30"));
    assert_eq!(served.status, 200);
    server.stop();
    let served = image::load_from_memory(&served.body).unwrap().to_rgba8();
    let cli = |extra: &[&str], out: &str| {
        let mut args = vec!["render", "--strands", "300", "--source", "skin", "--width", "40", "--height", "30", "--out", out];
        args.extend_from_slice(extra);
        let o = common::hairbake(&args, dir.path());
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        image::open(dir.path().join(format!("{out}.png"))).unwrap().to_rgba8()
    };
    assert!(cli(&[], "planned") == served, "the service's frame is not the planned render");
    assert!(cli(&["--no-plan"], "as-written") != served, "planning changed nothing: the comparison says nothing");
}

#[test]
fn delete_on_a_finished_bake_is_409_and_leaves_it_as_it_is() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    let id = baked(&server);
    let r = server.request("DELETE", &format!("/v1/bakes/{id}"), &[], b"");
    assert!(r.problem(409).contains("has succeeded"));
    assert_eq!(server.get(&format!("/v1/bakes/{id}")).body_json()["state"], "succeeded");
    assert!(dir.path().join(format!("bakes/{id}.hbake")).exists());
    assert_eq!(server.get(&format!("/v1/bakes/{id}/frames/0?width=32&height=24")).status, 200);
    server.stop();
}

#[test]
fn the_bearer_scheme_is_case_insensitive() {
    let dir = tempfile::tempdir().unwrap();
    let server = with_token(dir.path());
    let json = ("Content-Type", "application/json");
    for (k, scheme) in ["bearer", "BEARER", "bEaReR"].into_iter().enumerate() {
        let body = small_with(200 + k as u32);
        let auth = format!("{scheme} {TOKEN}");
        let r = server.request("POST", "/v1/bakes", &[json, ("Authorization", &auth)], body.as_bytes());
        assert_eq!(r.status, 202, "{scheme}: {}", String::from_utf8_lossy(&r.body));
    }
    // Still no token, or another scheme: refused.
    for auth in ["Basic correct-horse-battery-staple", "bearer", "bearer  ", "Bearerx correct-horse-battery-staple"] {
        server.request("POST", "/v1/bakes", &[json, ("Authorization", auth)], SMALL.as_bytes()).problem(401);
    }
    server.stop();
}

/// A ray-traced bake long enough to keep the worker busy for seconds.
const SLOW: &str = r#"{"scene": "furry-torus", "strands": 20000, "rays": 256, "source": "raytrace"}"#;

/// Waits until bake `id` is running.
fn wait_running(server: &Server, id: &str) {
    let start = Instant::now();
    while server.get(&format!("/v1/bakes/{id}")).body_json()["state"] != "running" {
        assert!(start.elapsed() < Duration::from_secs(30), "bake {id} never ran");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn small_with(strands: u32) -> String {
    format!(r#"{{"scene": "furry-torus", "strands": {strands}, "source": "skin"}}"#)
}

#[test]
fn canceled_bakes_do_not_count_as_queued() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start_with(hairbake::service::Config { queue_capacity: 2, ..hairbake::service::Config::new(dir.path().to_path_buf()) });
    let slow = server.post_json("/v1/bakes", SLOW).body_json()["id"].as_str().unwrap().to_string();
    wait_running(&server, &slow);
    // Fill the queue, cancel both, and fill it again: the canceled ones hold no place.
    for round in 0..3u32 {
        let ids: Vec<String> = (0..2).map(|k| {
            let r = server.post_json("/v1/bakes", &small_with(100 + 10 * round + k));
            assert_eq!(r.status, 202, "round {round}: {}", String::from_utf8_lossy(&r.body));
            r.body_json()["id"].as_str().unwrap().to_string()
        }).collect();
        server.post_json("/v1/bakes", &small_with(999)).problem(429);
        for id in &ids {
            assert_eq!(server.request("DELETE", &format!("/v1/bakes/{id}"), &[], b"").status, 202);
        }
        let metrics = String::from_utf8(server.get("/metrics").body).unwrap();
        assert!(metrics.contains("hairbake_queue_depth 0\n"), "round {round}:\n{metrics}");
        // The running bake is this server's, under a lease.
        assert!(metrics.contains("hairbake_leases{kind=\"bake\"} 1\n"), "round {round}:\n{metrics}");
    }
    server.request("DELETE", &format!("/v1/bakes/{slow}"), &[], b"");
    common::eventually(Duration::from_secs(30), "the canceled bake's lease was never given back", || {
        String::from_utf8(server.get("/metrics").body).unwrap().contains("hairbake_leases{kind=\"bake\"} 0\n")
    });
    server.stop();
}

#[test]
fn concurrent_distinct_submissions_never_overfill_the_queue() {
    let dir = tempfile::tempdir().unwrap();
    let server = std::sync::Arc::new(Server::start_with(hairbake::service::Config { queue_capacity: 4, ..hairbake::service::Config::new(dir.path().to_path_buf()) }));
    let slow = server.post_json("/v1/bakes", SLOW).body_json()["id"].as_str().unwrap().to_string();
    wait_running(&server, &slow);
    let threads: Vec<_> = (0..24u32)
        .map(|k| {
            let server = server.clone();
            std::thread::spawn(move || server.post_json("/v1/bakes", &small_with(500 + k)).status)
        })
        .collect();
    let statuses: Vec<u16> = threads.into_iter().map(|t| t.join().unwrap()).collect();
    assert_eq!(statuses.iter().filter(|&&s| s == 202).count(), 4, "{statuses:?}");
    assert!(statuses.iter().all(|&s| s == 202 || s == 429), "{statuses:?}");
    let metrics = String::from_utf8(server.get("/metrics").body).unwrap();
    assert!(metrics.contains("hairbake_queue_depth 4\n"), "{metrics}");
    server.request("DELETE", &format!("/v1/bakes/{slow}"), &[], b"");
    std::sync::Arc::try_unwrap(server).ok().unwrap().stop();
}

#[test]
fn a_bake_deleted_while_running_and_resubmitted_at_once_runs_to_succeeded() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    // Small enough to finish, long enough to be caught running; three distinct bakes.
    for attempt in 0..3 {
        let body = format!(r#"{{"scene": "furry-torus", "strands": {}, "rays": 64, "source": "raytrace"}}"#, 3000 + attempt);
        let id = server.post_json("/v1/bakes", &body).body_json()["id"].as_str().unwrap().to_string();
        wait_running(&server, &id);
        assert_eq!(server.request("DELETE", &format!("/v1/bakes/{id}"), &[], b"").status, 202);
        let again = server.post_json("/v1/bakes", &body);
        assert!(again.status == 202 || again.status == 200, "attempt {attempt}: {}", again.status);
        assert_eq!(again.body_json()["id"], id.as_str());
        assert_eq!(server.wait(&id)["state"], "succeeded", "attempt {attempt}");
        assert!(dir.path().join(format!("bakes/{id}.hbake")).exists());
    }
    server.stop();
}

#[test]
fn a_second_server_on_the_same_data_directory_is_refused_naming_the_first() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    // Serving, so holding the directory (the lock is taken on the server's thread).
    assert_eq!(server.get("/healthz").status, 200);
    let holder = format!("pid {}", std::process::id());
    // In process: the second one ends at once with the reason.
    let second = hairbake::service::Spawned::start(hairbake::service::Config::new(dir.path().to_path_buf())).unwrap();
    let e = second.stop().unwrap_err().to_string();
    assert!(e.contains("is in use by another hairbake") && e.contains(&holder), "{e}");
    // From the command line: refused before it listens, naming the holder.
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_hairbake"))
        .args(["serve", "--addr", "127.0.0.1:0", "--data"])
        .arg(dir.path())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > Duration::from_secs(20) {
            let _ = child.kill();
            panic!("a second server started on the same directory");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("in use by another hairbake") && stderr.contains(&holder), "{stderr}");
    assert!(!String::from_utf8_lossy(&out.stdout).contains("serving on"), "it listened first");
    // The first is unharmed; once it stops, the directory is free again.
    assert_eq!(server.get("/healthz").status, 200);
    server.stop();
    let again = Server::start(dir.path());
    assert_eq!(again.get("/healthz").status, 200);
    again.stop();
}

#[test]
fn a_405_is_a_problem_document_naming_the_allowed_methods() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    let r = server.request("PUT", "/v1/jobs", &[("Content-Type", "application/json")], b"{}");
    assert_eq!(r.header("content-type"), Some("application/problem+json"));
    let detail = r.problem(405);
    assert!(detail.contains("PUT /v1/jobs") && detail.contains("GET") && detail.contains("POST"), "{detail}");
    assert!(r.header("allow").is_some_and(|a| a.contains("GET") && a.contains("POST")), "{:?}", r.header("allow"));
    server.stop();
}

/// A server on `dir` with these connection limits.
fn with_limits(dir: &std::path::Path, limits: hairbake::service::listen::Limits) -> Server {
    let server = Server::start_with(hairbake::service::Config { limits, ..hairbake::service::Config::new(dir.to_path_buf()) });
    assert_eq!(server.get("/healthz").status, 200);
    server
}

/// Reads from `stream` until the server closes it (or `give_up` passes); returns what came.
fn read_until_closed(stream: &mut std::net::TcpStream, give_up: Duration) -> (Vec<u8>, bool) {
    use std::io::Read;
    stream.set_read_timeout(Some(give_up)).unwrap();
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match stream.read(&mut buf) {
            Ok(0) => return (got, true),
            Ok(n) => got.extend_from_slice(&buf[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => return (got, true),
            Err(_) => return (got, false),
        }
    }
}

#[test]
fn a_client_that_sends_half_a_request_head_is_dropped_after_the_header_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let limits = hairbake::service::listen::Limits { header_timeout: Duration::from_millis(300), ..Default::default() };
    let server = with_limits(dir.path(), limits);
    let mut half = std::net::TcpStream::connect(&server.addr).unwrap();
    half.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n").unwrap();
    let mut idle = std::net::TcpStream::connect(&server.addr).unwrap();
    // Both are closed by the server (well before the 60 s the test would wait).
    assert!(read_until_closed(&mut half, Duration::from_secs(60)).1, "a half-sent head kept its socket");
    assert!(read_until_closed(&mut idle, Duration::from_secs(60)).1, "an idle connection kept its socket");
    // The server still answers.
    assert_eq!(server.get("/healthz").status, 200);
    server.stop();
}

#[test]
fn a_body_that_never_arrives_gets_408() {
    let dir = tempfile::tempdir().unwrap();
    let limits = hairbake::service::listen::Limits { body_timeout: Duration::from_millis(300), ..Default::default() };
    let server = with_limits(dir.path(), limits);
    let mut slow = std::net::TcpStream::connect(&server.addr).unwrap();
    slow.write_all(b"POST /v1/bakes HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{\"scene\"").unwrap();
    let (answer, closed) = read_until_closed(&mut slow, Duration::from_secs(60));
    let answer = String::from_utf8_lossy(&answer);
    assert!(answer.starts_with("HTTP/1.1 408"), "{answer}");
    assert!(answer.contains("application/problem+json") && answer.contains("did not arrive"), "{answer}");
    assert!(closed || !answer.is_empty());
    server.stop();
}

#[test]
fn connections_over_the_cap_get_503_with_retry_after_and_free_their_place() {
    let dir = tempfile::tempdir().unwrap();
    let limits = hairbake::service::listen::Limits { max_connections: 4, ..Default::default() };
    let server = with_limits(dir.path(), limits);
    // The cap's worth of idle connections, each seen by the server (a request answered on it).
    let mut held: Vec<std::net::TcpStream> = (0..4)
        .map(|_| {
            let mut s = std::net::TcpStream::connect(&server.addr).unwrap();
            s.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n").unwrap();
            let mut buf = [0u8; 256];
            s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
            let n = s.read(&mut buf).unwrap();
            assert!(buf[..n].starts_with(b"HTTP/1.1 200"));
            s
        })
        .collect();
    let mut over = std::net::TcpStream::connect(&server.addr).unwrap();
    let (answer, closed) = read_until_closed(&mut over, Duration::from_secs(30));
    let answer = String::from_utf8_lossy(&answer).to_string();
    assert!(closed && answer.starts_with("HTTP/1.1 503"), "{answer}");
    assert!(answer.contains("retry-after: 1") && answer.contains("limit of 4 connections"), "{answer}");
    // Closing one frees its place.
    drop(held.pop());
    common::eventually(Duration::from_secs(30), "the freed place was never reused", || {
        let r = server.get("/healthz");
        assert!(r.status == 200 || r.status == 503, "{}", r.status);
        r.status == 200
    });
    server.stop();
}

#[test]
fn shutdown_does_not_wait_past_its_deadline_for_a_slow_client() {
    let dir = tempfile::tempdir().unwrap();
    // Heads may take ten minutes, the drain one second: stopping must not wait for the head.
    let limits = hairbake::service::listen::Limits { header_timeout: Duration::from_secs(600), shutdown_deadline: Duration::from_secs(1), ..Default::default() };
    let server = with_limits(dir.path(), limits);
    let mut slow = std::net::TcpStream::connect(&server.addr).unwrap();
    slow.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n").unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        server.stop();
        tx.send(true).unwrap();
    });
    // Far less than the header timeout: the deadline, not the client, ended the wait.
    assert_eq!(rx.recv_timeout(Duration::from_secs(120)), Ok(true), "stop waited for the slow client");
    drop(slow);
}

#[test]
fn a_post_body_that_is_not_json_gets_415() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    for (headers, shown) in [(&[][..], "none"), (&[("Content-Type", "text/plain")][..], "\"text/plain\""), (&[("Content-Type", "application/x-www-form-urlencoded")][..], "urlencoded")] {
        for path in ["/v1/bakes", "/v1/jobs"] {
            let r = server.request("POST", path, headers, SMALL.as_bytes());
            assert!(r.problem(415).contains(shown), "{path} {shown}");
            assert_eq!(r.header("accept-post"), Some("application/json"));
        }
    }
    // JSON with parameters, or a +json type, is JSON.
    for ct in ["application/json; charset=utf-8", "Application/JSON", "application/merge-patch+json"] {
        assert_eq!(server.request("POST", "/v1/bakes", &[("Content-Type", ct)], SMALL.as_bytes()).status, 202, "{ct}");
    }
    server.stop();
}

#[test]
fn without_a_token_only_loopback_host_names_are_served() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    let raw = |host: &str| {
        let mut s = TcpStream::connect(&server.addr).unwrap();
        write!(s, "GET /healthz HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n").unwrap();
        let mut reply = String::new();
        s.read_to_string(&mut reply).unwrap();
        reply
    };
    for host in ["127.0.0.1", "127.0.0.1:8080", "localhost:9", "LOCALHOST", "app.localhost", "[::1]:80", "127.1.2.3"] {
        assert!(raw(host).starts_with("HTTP/1.1 200"), "{host}");
    }
    // A rebinding page's own name, a farm name, a public address, a malformed port.
    for host in ["evil.example:8080", "farm01", "10.0.0.7", "localhost.evil.example", "127.0.0.1:x"] {
        let reply = raw(host);
        assert!(reply.starts_with("HTTP/1.1 421") && reply.contains("not a loopback name"), "{host}: {reply}");
    }
    server.stop();
    // With a token, the token guards and any Host is served.
    let dir = tempfile::tempdir().unwrap();
    let server = with_token(dir.path());
    let mut s = TcpStream::connect(&server.addr).unwrap();
    write!(s, "GET /healthz HTTP/1.1\r\nHost: farm01:8080\r\nConnection: close\r\n\r\n").unwrap();
    let mut reply = String::new();
    s.read_to_string(&mut reply).unwrap();
    assert!(reply.starts_with("HTTP/1.1 200"), "{reply}");
    server.stop();
}

#[test]
fn with_a_token_an_uncached_frame_render_needs_it_and_a_cached_one_does_not() {
    let dir = tempfile::tempdir().unwrap();
    let server = with_token(dir.path());
    let bearer = format!("Bearer {TOKEN}");
    let auth = [("Content-Type", "application/json"), ("Authorization", bearer.as_str())];
    let id = server.request("POST", "/v1/bakes", &auth, SMALL.as_bytes()).body_json()["id"].as_str().unwrap().to_string();
    assert_eq!(server.wait(&id)["state"], "succeeded");
    let path = format!("/v1/bakes/{id}/frames/0?width=32&height=24");
    let r = server.get(&path);
    assert!(r.problem(401).contains("not cached"));
    assert_eq!(r.header("www-authenticate"), Some("Bearer"));
    let rendered = server.request("GET", &path, &auth[1..], b"");
    assert_eq!(rendered.status, 200);
    // Cached now: open to anyone, the same bytes.
    let open = server.get(&path);
    assert_eq!((open.status, &open.body), (200, &rendered.body));
    server.stop();
}

/// A tmpfs of `megabytes` mounted at `dir` for the life of the guard, or None (with the reason)
/// where mounting is not allowed (not root, no tmpfs).
struct Tmpfs(std::path::PathBuf);

impl Tmpfs {
    fn mount(dir: &std::path::Path, megabytes: u32) -> Result<Tmpfs, String> {
        std::fs::create_dir_all(dir).unwrap();
        let out = std::process::Command::new("mount").args(["-t", "tmpfs", "-o", &format!("size={megabytes}m"), "tmpfs"]).arg(dir).output();
        match out {
            Ok(o) if o.status.success() => Ok(Tmpfs(dir.to_path_buf())),
            Ok(o) => Err(String::from_utf8_lossy(&o.stderr).trim().to_string()),
            Err(e) => Err(e.to_string()),
        }
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// Fills the file system of `dir` with one file; returns its path.
fn fill(dir: &std::path::Path) -> std::path::PathBuf {
    let path = dir.join("filler");
    let mut f = std::fs::File::create(&path).unwrap();
    let chunk = vec![0u8; 64 << 10];
    while f.write_all(&chunk).is_ok() {}
    let _ = f.sync_all();
    path
}

#[test]
fn a_full_disk_serves_frames_uncached_says_not_ready_and_recovers_once_space_is_freed() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let _tmpfs = match Tmpfs::mount(&data, 16) {
        Ok(t) => t,
        Err(why) => {
            eprintln!("skipped: cannot mount a small tmpfs to fill ({why}); run as root to test a full disk");
            return;
        }
    };
    let server = Server::start(&data);
    let id = baked(&server);
    assert_eq!(server.get("/readyz").status, 200);
    let filler = fill(&data);
    // Not ready while nothing can be written.
    assert!(server.get("/readyz").problem(503).contains("disk is full"));
    // A render that cannot be cached is still served.
    let frame = server.get(&format!("/v1/bakes/{id}/frames/0?width=40&height=30"));
    assert_eq!(frame.status, 200);
    assert!(frame.body.starts_with(b"\x89PNG"));
    // A new bake is refused with 507, or accepted (the database may have room) and then waits
    // for space to store its result; either way nothing is lost.
    let other = small_with(301);
    let r = server.post_json("/v1/bakes", &other);
    assert!(r.status == 202 || r.status == 507, "{}", r.status);
    if r.status == 507 {
        assert!(r.header("retry-after").is_some());
        assert!(r.problem(507).contains("disk is full"));
    }
    std::fs::remove_file(filler).unwrap();
    common::eventually(Duration::from_secs(60), "never ready again", || server.get("/readyz").status == 200);
    let r = server.post_json("/v1/bakes", &other);
    assert!(r.status == 202 || r.status == 200, "{}", r.status);
    let other_id = r.body_json()["id"].as_str().unwrap().to_string();
    assert_eq!(server.wait(&other_id)["state"], "succeeded");
    assert_eq!(server.get(&format!("/v1/bakes/{other_id}/frames/0?width=40&height=30")).status, 200);
    server.stop();
}

#[test]
fn a_job_posted_again_after_its_bake_was_canceled_renders_and_takes_the_new_priority() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    // The bake of the job waits behind a slow one; it is canceled while queued, which fails the
    // job's frames.
    let slow = server.post_json("/v1/bakes", SLOW).body_json()["id"].as_str().unwrap().to_string();
    wait_running(&server, &slow);
    let bake = small_with(302);
    let body = |priority: i32| format!(r#"{{"bake": {bake}, "first": 0, "last": 0, "priority": {priority}, "width": 40, "height": 30}}"#);
    let job = server.post_json("/v1/jobs", &body(1)).body_json();
    let (id, bake_id) = (job["id"].as_str().unwrap().to_string(), job["bake"].as_str().unwrap().to_string());
    assert_eq!(server.request("DELETE", &format!("/v1/bakes/{bake_id}"), &[], b"").status, 202);
    assert_eq!(server.request("DELETE", &format!("/v1/bakes/{slow}"), &[], b"").status, 202);
    common::eventually(Duration::from_secs(60), "the frames never failed", || server.get(&format!("/v1/jobs/{id}")).body_json()["state"] == "failed");
    // Posted again with another priority: the same job, the new priority, its bake queued
    // again, and its frame rendered.
    let again = server.post_json("/v1/jobs", &body(7));
    assert_eq!(again.status, 202);
    let v = again.body_json();
    assert_eq!((v["id"].as_str(), v["priority"].as_i64()), (Some(id.as_str()), Some(7)), "{v}");
    assert_eq!(server.finish_job(&id)["priority"], 7);
    server.stop();
}

#[test]
fn every_error_is_a_problem_document_and_scene_errors_keep_their_field_path() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    // A URI over the limit: 414.
    let long = format!("/healthz?{}", "x".repeat(hairbake::service::api::MAX_URI));
    assert!(server.get(&long).problem(414).contains("at most 8192"));
    // A path segment that is not valid UTF-8 once decoded: the extractor's 400, as a problem.
    let bad = server.get("/v1/bakes/%FF%FE/frames/0");
    assert!(!bad.problem(400).is_empty());
    // An error deep inside a scene names its field.
    let detail = server.post_json("/v1/bakes", r#"{"scene": {"hair": {"groom": {"strands": "many"}}}}"#).problem(422);
    assert!(detail.starts_with("scene.hair.groom.strands: invalid type"), "{detail}");
    let detail = server.post_json("/v1/bakes", r#"{"scene": {"occlusion": {"rhoo": 2}}}"#).problem(422);
    assert!(detail.starts_with("scene.occlusion.rhoo: unknown field `rhoo`"), "{detail}");
    assert!(server.post_json("/v1/bakes", r#"{"scene": 7}"#).problem(422).contains("built-in scene's name"));
    server.stop();
}

/// The value of the metric line that starts with `name` (labels included), if any.
fn metric(text: &str, name: &str) -> Option<f64> {
    text.lines().find(|l| l.starts_with(name) && l[name.len()..].starts_with(' ')).and_then(|l| l.rsplit(' ').next()?.parse().ok())
}

#[test]
fn metrics_count_requests_by_route_and_status_with_latency_and_the_warm_sessions_by_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    for _ in 0..3 {
        assert_eq!(server.get("/healthz").status, 200);
    }
    server.get("/no/such/route").problem(404);
    let id = baked(&server);
    assert_eq!(server.get(&format!("/v1/bakes/{id}/frames/0?width=40&height=30")).status, 200);
    let text = String::from_utf8(server.get("/metrics").body).unwrap();
    assert_eq!(metric(&text, r#"hairbake_requests_total{route="/healthz",method="get",status="200"}"#), Some(3.0), "{text}");
    assert_eq!(metric(&text, r#"hairbake_requests_total{route="other",method="get",status="404"}"#), Some(1.0));
    assert_eq!(metric(&text, r#"hairbake_requests_total{route="/v1/bakes",method="post",status="202"}"#), Some(1.0));
    assert_eq!(metric(&text, r#"hairbake_request_seconds_count{route="/healthz"}"#), Some(3.0));
    assert_eq!(metric(&text, r#"hairbake_request_seconds_bucket{route="/healthz",le="+Inf"}"#), Some(3.0));
    assert_eq!(metric(&text, "hairbake_event_streams"), Some(0.0));
    // The session of the frame is kept, and its bytes counted.
    let warm = metric(&text, "hairbake_warm_session_bytes").unwrap();
    assert!(warm > 100_000.0, "{warm}");
    assert_eq!(metric(&text, r#"hairbake_plan_cache_total{outcome="hit"}"#), Some(0.0));
    server.stop();
    // With a budget smaller than one session, none is kept.
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start_with(hairbake::service::Config { warm_bytes: 1000, ..hairbake::service::Config::new(dir.path().to_path_buf()) });
    let id = baked(&server);
    assert_eq!(server.get(&format!("/v1/bakes/{id}/frames/0?width=40&height=30")).status, 200);
    let text = String::from_utf8(server.get("/metrics").body).unwrap();
    assert_eq!(metric(&text, "hairbake_warm_session_bytes"), Some(0.0));
    assert_eq!(metric(&text, r#"hairbake_plan_cache_total{outcome="miss"}"#), Some(1.0), "{text}");
    // The next frame builds its session again, but takes its environment plan from memory.
    assert_eq!(server.get(&format!("/v1/bakes/{id}/frames/0?width=41&height=30")).status, 200);
    let text = String::from_utf8(server.get("/metrics").body).unwrap();
    assert_eq!(metric(&text, r#"hairbake_plan_cache_total{outcome="hit"}"#), Some(1.0), "{text}");
    assert_eq!(metric(&text, r#"hairbake_plan_cache_total{outcome="miss"}"#), Some(1.0));
    server.stop();
}

/// The statuses `proto/openapi.yaml` lists per (path, method), read by its indentation (the
/// document is ours and keeps that layout), and the ones its description allows anywhere.
fn documented_statuses() -> (std::collections::HashSet<(String, String, u16)>, Vec<u16>) {
    let doc = hairbake::service::api::OPENAPI;
    let (mut path, mut method) = (String::new(), String::new());
    let mut listed = std::collections::HashSet::new();
    for line in doc.lines() {
        let indent = line.len() - line.trim_start().len();
        let t = line.trim();
        match indent {
            2 if t.starts_with('/') => path = t.trim_end_matches(':').to_string(),
            4 if t.ends_with(':') => method = t.trim_end_matches(':').to_string(),
            8 if t.starts_with('"') => {
                if let Ok(status) = t[1..4].parse::<u16>() {
                    listed.insert((path.clone(), method.clone(), status));
                }
            }
            _ => {}
        }
    }
    (listed, vec![405, 408, 414, 421])
}

#[test]
fn every_status_a_route_answered_is_in_the_openapi_document() {
    let json = ("Content-Type", "application/json");
    let mut seen = String::new();
    // A tour of every route, good and bad, on an open server and on one with a token.
    {
        let dir = tempfile::tempdir().unwrap();
        let server = Server::start(dir.path());
        for path in [
            "/healthz",
            "/readyz",
            "/metrics",
            "/openapi.yaml",
            "/",
            "/viewer.js",
            "/viewer.css",
            "/scene.schema.json",
            "/v1/bakes",
            "/v1/bakes?state=nope",
            "/v1/jobs",
            "/v1/jobs?limit=0",
            "/v1/jobs/0000",
            "/v1/bakes/0000",
            "/v1/bakes/0000/events",
            "/v1/bakes/0000/frames/0",
        ] {
            server.get(path);
        }
        let slow = server.post_json("/v1/bakes", SLOW).body_json()["id"].as_str().unwrap().to_string();
        wait_running(&server, &slow);
        let id = server.post_json("/v1/bakes", SMALL).body_json()["id"].as_str().unwrap().to_string();
        server.get(&format!("/v1/bakes/{id}/frames/0"));
        server.request("DELETE", &format!("/v1/bakes/{slow}"), &[], b"");
        server.wait(&id);
        server.post_json("/v1/bakes", SMALL);
        server.post_json("/v1/bakes", "{");
        server.post_json("/v1/bakes", r#"{"scene": {"nope": 1}}"#);
        server.request("POST", "/v1/bakes", &[json], &vec![b' '; (1 << 20) + 10]);
        server.request("POST", "/v1/bakes", &[], SMALL.as_bytes());
        server.request("DELETE", &format!("/v1/bakes/{id}"), &[], b"");
        server.request("DELETE", "/v1/bakes/0000", &[], b"");
        server.get(&format!("/v1/bakes/{id}"));
        server.get(&format!("/v1/bakes/{id}/events"));
        for q in ["?width=40&height=30", "?format=gif", "?width=0"] {
            server.get(&format!("/v1/bakes/{id}/frames/0{q}"));
        }
        let etag = server.get(&format!("/v1/bakes/{id}/frames/0?width=40&height=30")).header("etag").unwrap().to_string();
        server.request("GET", &format!("/v1/bakes/{id}/frames/0?width=40&height=30"), &[("If-None-Match", &etag)], b"");
        server.get(&format!("/v1/bakes/{id}/frames/9"));
        server.get(&format!("/v1/bakes/{id}/plan"));
        server.get("/v1/bakes/0000/plan");
        server.get(&format!("/v1/bakes/{id}/ladder"));
        server.get(&format!("/v1/bakes/{id}/ladder?truth_samples=1"));
        server.post_json(&format!("/v1/bakes/{id}/ladder"), r#"{"truth_samples": 1}"#);
        server.post_json(&format!("/v1/bakes/{id}/ladder"), "{");
        server.request("POST", &format!("/v1/bakes/{id}/ladder"), &[], b"");
        server.post_json("/v1/bakes/0000/ladder", "{}");
        server.get("/v1/jobs?state=nope");
        let job = server.post_json("/v1/jobs", &format!(r#"{{"bake": {SMALL}, "first": 0, "last": 0, "width": 40, "height": 30}}"#)).body_json();
        server.get(&format!("/v1/jobs/{}", job["id"].as_str().unwrap()));
        server.post_json("/v1/jobs", "{");
        server.post_json("/v1/jobs", r#"{"bake": {}, "first": 2, "last": 1}"#);
        server.request("PUT", "/v1/jobs", &[json], b"{}");
        seen += &String::from_utf8(server.get("/metrics").body).unwrap();
        server.stop();
    }
    {
        let dir = tempfile::tempdir().unwrap();
        let server = with_token(dir.path());
        server.post_json("/v1/bakes", SMALL);
        server.post_json("/v1/jobs", "{}");
        server.request("DELETE", "/v1/bakes/0000", &[], b"");
        let bearer = format!("Bearer {TOKEN}");
        let id = server.request("POST", "/v1/bakes", &[json, ("Authorization", &bearer)], SMALL.as_bytes()).body_json()["id"].as_str().unwrap().to_string();
        server.wait(&id);
        server.get(&format!("/v1/bakes/{id}/frames/0"));
        server.get(&format!("/v1/bakes/{id}/plan"));
        server.post_json(&format!("/v1/bakes/{id}/ladder"), "{}");
        seen += &String::from_utf8(server.get("/metrics").body).unwrap();
        server.stop();
    }
    let (listed, anywhere) = documented_statuses();
    let mut answered = std::collections::BTreeSet::new();
    for line in seen.lines().filter(|l| l.starts_with("hairbake_requests_total{")) {
        let label = |name: &str| line.split(&format!("{name}=\"")).nth(1).and_then(|r| r.split('"').next()).unwrap().to_string();
        let (route, method, status) = (label("route"), label("method"), label("status").parse::<u16>().unwrap());
        if route != "other" {
            answered.insert((route, method, status));
        }
    }
    let missing: Vec<_> = answered.iter().filter(|(r, m, s)| !anywhere.contains(s) && !listed.contains(&(r.clone(), m.clone(), *s))).collect();
    assert!(missing.is_empty(), "answered but not documented: {missing:?}");
    // The tour covered every documented route and method.
    let toured: std::collections::BTreeSet<(String, String)> = answered.iter().map(|(r, m, _)| (r.clone(), m.clone())).collect();
    for (path, methods) in hairbake::service::api::ROUTES {
        for m in *methods {
            assert!(toured.contains(&(path.to_string(), m.to_string())), "the tour missed {m} {path}");
        }
    }
}

#[test]
fn cached_frames_are_served_within_a_byte_budget_even_one_smaller_than_a_frame() {
    let dir = tempfile::tempdir().unwrap();
    let config = hairbake::service::Config { max_hit_kib: 1, max_render_pixels: 100, ..hairbake::service::Config::new(dir.path().to_path_buf()) };
    let server = Server::start_with(config);
    let id = baked(&server);
    // A render larger than the pixel budget runs alone; its cached copy is larger than the
    // byte budget and is still served, one at a time.
    let path = format!("/v1/bakes/{id}/frames/0?width=40&height=30");
    let first = server.get(&path);
    assert_eq!(first.status, 200);
    assert!(first.body.len() > 1024);
    for _ in 0..3 {
        assert_eq!(server.get(&path).body, first.body);
    }
    server.stop();
}

#[test]
fn a_cached_frame_replaced_by_a_directory_is_rendered_and_served_again() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start_with(hairbake::service::Config { hot_frame_bytes: 0, ..hairbake::service::Config::new(dir.path().to_path_buf()) });
    let id = baked(&server);
    let path = format!("/v1/bakes/{id}/frames/0?width=40&height=30");
    let first = server.get(&path);
    assert_eq!(first.status, 200);
    // Every cached frame's file becomes a directory of the same name.
    for entry in std::fs::read_dir(dir.path().join("frames")).unwrap().flatten() {
        let p = entry.path();
        if p.extension().is_some_and(|e| e == "png") {
            std::fs::remove_file(&p).unwrap();
            std::fs::create_dir(&p).unwrap();
        }
    }
    // Not a 500: a miss, rendered again (it cannot be cached over the directory) and served.
    let again = server.get(&path);
    assert_eq!((again.status, &again.body), (200, &first.body));
    server.stop();
}

#[test]
fn finished_history_past_the_retention_time_is_forgotten_and_succeeded_bakes_stay() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    let job = server.post_json("/v1/jobs", &format!(r#"{{"bake": {SMALL}, "first": 0, "last": 0, "width": 40, "height": 30}}"#)).body_json();
    let (id, bake) = (job["id"].as_str().unwrap().to_string(), job["bake"].as_str().unwrap().to_string());
    server.finish_job(&id);
    server.stop();
    // Restarted with no retention at all: the finished job goes at start; its bake stays.
    let config = hairbake::service::Config { retain: Duration::ZERO, ..hairbake::service::Config::new(dir.path().to_path_buf()) };
    let server = Server::start_with(config);
    common::eventually(Duration::from_secs(30), "the finished job was never collected", || server.get(&format!("/v1/jobs/{id}")).status == 404);
    // Counted just after the records forgot it: wait for the count too.
    common::eventually(Duration::from_secs(30), "the collection was never counted", || {
        let text = String::from_utf8(server.get("/metrics").body).unwrap();
        metric(&text, r#"hairbake_collected_total{what="jobs"}"#) == Some(1.0)
    });
    assert_eq!(server.get(&format!("/v1/bakes/{bake}")).body_json()["state"], "succeeded");
    server.stop();
}

#[test]
fn frames_answered_lately_come_from_memory_within_its_budget_and_never_for_a_bake_being_made_again() {
    let dir = tempfile::tempdir().unwrap();
    // No warm sessions, so that a broken bake file is found by the next render.
    let server = Server::start_with(hairbake::service::Config { warm_bytes: 0, ..hairbake::service::Config::new(dir.path().to_path_buf()) });
    let id = baked(&server);
    let frame = |w: u32| format!("/v1/bakes/{id}/frames/0?width={w}&height=24");
    let first = server.get(&frame(32));
    assert_eq!(first.status, 200);
    // Gone from disk, the frame is still answered, from memory, byte for byte.
    for entry in std::fs::read_dir(dir.path().join("frames")).unwrap().flatten() {
        std::fs::remove_file(entry.path()).unwrap();
    }
    let again = server.get(&frame(32));
    assert_eq!((again.status, &again.body, again.header("etag")), (200, &first.body, first.header("etag")));
    let hot = metric(&String::from_utf8(server.get("/metrics").body).unwrap(), "hairbake_hot_frame_bytes");
    assert_eq!(hot, Some(first.body.len() as f64));
    // The bake file breaks: the next render finds it and the bake is made again (queued behind
    // a slow one, which holds the worker). Until it is succeeded again, not even the frame in
    // memory is served.
    let slow = server.post_json("/v1/bakes", SLOW).body_json()["id"].as_str().unwrap().to_string();
    wait_running(&server, &slow);
    std::fs::write(dir.path().join(format!("bakes/{id}.hbake")), b"not a bake").unwrap();
    server.get(&frame(33)).problem(409);
    assert!(server.get(&frame(32)).problem(409).contains("is queued"));
    assert_eq!(server.request("DELETE", &format!("/v1/bakes/{slow}"), &[], b"").status, 202);
    assert_eq!(server.wait(&id)["state"], "succeeded");
    assert_eq!(server.get(&frame(32)).body, first.body);
    server.stop();

    // A budget of two and a half frames keeps the last two answered.
    let config = hairbake::service::Config { hot_frame_bytes: first.body.len() as u64 * 5 / 2, ..hairbake::service::Config::new(dir.path().to_path_buf()) };
    let server = Server::start_with(config);
    let sizes: Vec<usize> = [32, 33, 34].iter().map(|&w| server.get(&frame(w)).body.len()).collect();
    let hot = metric(&String::from_utf8(server.get("/metrics").body).unwrap(), "hairbake_hot_frame_bytes").unwrap();
    assert_eq!(hot, (sizes[1] + sizes[2]) as f64, "frames of {sizes:?} bytes");
    server.stop();
}

#[test]
fn frames_carry_their_length_and_a_keep_alive_connection_serves_one_after_another() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    let id = baked(&server);
    let path = format!("/v1/bakes/{id}/frames/0?width=40&height=30");
    let mut stream = TcpStream::connect(&server.addr).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let mut bodies = Vec::new();
    // Rendered, then from memory: the same bytes, framed by their length.
    for _ in 0..3 {
        write!(stream, "GET {path} HTTP/1.1\r\nHost: localhost\r\n\r\n").unwrap();
        let mut raw = Vec::new();
        let mut byte = [0u8; 1];
        while !raw.ends_with(b"\r\n\r\n") {
            stream.read_exact(&mut byte).unwrap();
            raw.push(byte[0]);
        }
        let head = hairbake::service::client::parse(&raw).unwrap();
        assert_eq!(head.status, 200);
        let length: usize = head.header("content-length").expect("no Content-Length").parse().unwrap();
        let mut body = vec![0u8; length];
        stream.read_exact(&mut body).unwrap();
        bodies.push(body);
    }
    assert!(bodies.iter().all(|b| b == &bodies[0] && b.starts_with(b"\x89PNG")));
    server.stop();
}

#[test]
fn made_up_methods_are_counted_as_one_and_cannot_grow_the_metrics() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    for k in 0..20 {
        let r = server.request(&format!("BREW{k}"), "/healthz", &[], b"");
        assert_eq!(r.status, 405, "{}", String::from_utf8_lossy(&r.body));
    }
    let text = String::from_utf8(server.get("/metrics").body).unwrap();
    assert_eq!(metric(&text, r#"hairbake_requests_total{route="/healthz",method="other",status="405"}"#), Some(20.0), "{text}");
    assert!(!text.to_ascii_lowercase().contains("brew"), "{text}");
    server.stop();
}

#[test]
fn a_server_on_a_shared_store_serves_from_it_after_losing_its_cache_and_is_unready_without_it() {
    let dir = tempfile::tempdir().unwrap();
    let (data, tier) = (dir.path().join("data"), dir.path().join("tier"));
    let config = || hairbake::service::Config { store: Some(hairbake::service::store::Location::File(tier.clone())), ..hairbake::service::Config::new(data.clone()) };
    let server = Server::start_with(config());
    let id = baked(&server);
    let path = format!("/v1/bakes/{id}/frames/0?width=40&height=30");
    let first = server.get(&path);
    assert_eq!(first.status, 200);
    assert!(tier.join(format!("bakes/{id}.hbake")).is_file(), "the bake is in the shared store");
    assert!(data.join("cache/bakes").join(format!("{id}.hbake")).is_file(), "and cached locally");
    // Without the shared store the server is not ready, and says which store.
    std::fs::rename(&tier, dir.path().join("tier-away")).unwrap();
    std::fs::write(&tier, b"not a directory").unwrap();
    let detail = server.get("/readyz").problem(503);
    assert!(detail.contains("the shared store is out of reach") && detail.contains(&tier.display().to_string()), "{detail}");
    std::fs::remove_file(&tier).unwrap();
    std::fs::rename(dir.path().join("tier-away"), &tier).unwrap();
    // (The probe's answer is kept for 10 s.)
    common::eventually(Duration::from_secs(30), "never ready again", || server.get("/readyz").status == 200);
    server.stop();
    // Its cache lost, the server (now with a token) serves the frame the shared store holds as
    // a cache hit: open to anyone, not rendered, the bake not even read.
    std::fs::remove_dir_all(data.join("cache")).unwrap();
    let server = Server::start_with(hairbake::service::Config { token: Some("a-token-of-at-least-16".into()), ..config() });
    assert_eq!(server.get(&format!("/v1/bakes/{id}")).body_json()["state"], "succeeded");
    let again = server.get(&path);
    assert_eq!(again.status, 200);
    assert!(again.body == first.body, "the same frame");
    let metrics = String::from_utf8(server.get("/metrics").body).unwrap();
    assert!(metrics.contains("hairbake_frame_cache_total{outcome=\"hit\"} 1\n"), "{metrics}");
    assert!(data.join("cache/frames").read_dir().unwrap().count() > 0, "cached locally again");
    assert_eq!(data.join("cache/bakes").read_dir().unwrap().count(), 0, "the bake was not needed");
    // Another frame is rendered from the bake fetched from the shared store (with the token).
    let other = server.request("GET", &format!("/v1/bakes/{id}/frames/0?width=41&height=30"), &[("Authorization", "Bearer a-token-of-at-least-16")], b"");
    assert_eq!(other.status, 200);
    assert!(data.join("cache/bakes").join(format!("{id}.hbake")).is_file());
    assert_eq!(server.get(&format!("/v1/bakes/{id}")).body_json()["state"], "succeeded", "not baked again");
    server.stop();
}

#[test]
fn the_viewer_page_and_the_bakes_list_are_served() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    // The page, its script, style and the scene schema, from the binary.
    let page = server.get("/");
    assert_eq!(page.status, 200);
    assert_eq!(page.header("content-type"), Some("text/html; charset=utf-8"));
    assert!(page.header("content-security-policy").unwrap().starts_with("default-src 'self'"));
    let html = String::from_utf8(page.body).unwrap();
    assert!(html.contains(r#"<body data-token="none">"#) && html.contains(r#"src="/viewer.js""#), "{html}");
    assert_eq!(server.get("/viewer.js").header("content-type"), Some("text/javascript; charset=utf-8"));
    assert_eq!(server.get("/viewer.css").header("content-type"), Some("text/css; charset=utf-8"));
    let schema = server.get("/scene.schema.json");
    assert_eq!(schema.body, std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/proto/scene.schema.json")).unwrap());
    // Two bakes, the second animated (3 frames): newest first, filtered by state, paged.
    let first = baked(&server);
    let animated = r#"{"scene": {"animation": {"deform": {"frames": 3}}}, "strands": 300, "source": "skin"}"#;
    let second = server.post_json("/v1/bakes", animated).body_json()["id"].as_str().unwrap().to_string();
    assert_eq!(server.wait(&second)["frames"], 3);
    assert_eq!(server.get(&format!("/v1/bakes/{first}")).body_json()["frames"], 1);
    let ids = |query: &str| -> (Vec<String>, serde_json::Value) {
        let v = server.get(&format!("/v1/bakes{query}")).body_json();
        (v["bakes"].as_array().unwrap().iter().map(|b| b["id"].as_str().unwrap().to_string()).collect(), v["next"].clone())
    };
    assert_eq!(ids(""), (vec![second.clone(), first.clone()], serde_json::Value::Null));
    // `next` is a cursor, `<created>.<id>`, that holds after its bake is gone; a bake id also works.
    let (page, next) = ids("?limit=1");
    assert_eq!(page, vec![second.clone()]);
    let next = next.as_str().unwrap().to_string();
    let (created, id) = next.split_once('.').unwrap();
    assert!(id == second && created.parse::<i64>().unwrap() > 0, "{next}");
    let (page, last) = ids(&format!("?limit=1&after={next}"));
    assert!(page == vec![first.clone()] && last.as_str().unwrap().ends_with(&format!(".{first}")), "{page:?} {last}");
    assert_eq!(ids(&format!("?limit=1&after={second}")).0, vec![first.clone()]);
    assert_eq!(ids(&format!("?after=1.{second}")), (vec![], serde_json::Value::Null), "a cursor before every bake");
    assert_eq!(ids("?state=succeeded").0.len(), 2);
    assert!(ids("?state=queued").0.is_empty());
    // Whole status documents, as GET /v1/bakes/{id} gives them.
    let listed = server.get("/v1/bakes?limit=1").body_json()["bakes"][0].clone();
    assert_eq!(listed, server.get(&format!("/v1/bakes/{second}")).body_json());
    assert!(server.get("/v1/bakes?state=done").problem(400).contains("state must be queued, running, succeeded, failed or canceled"));
    assert!(server.get("/v1/bakes?limit=101").problem(400).contains("limit must be in [1, 100]"));
    assert!(server.get("/v1/bakes?after=abc").problem(400).contains("no bake abc"));
    server.stop();
    // With a token, the page says so (it then asks for it once).
    let dir = tempfile::tempdir().unwrap();
    let server = with_token(dir.path());
    assert!(String::from_utf8(server.get("/").body).unwrap().contains(r#"<body data-token="required">"#));
    server.stop();
}

/// A scene small enough for a ladder in seconds: the built-in torus at 64 x 48.
const TINY: &str = r#"{"scene": {"image": {"width": 64, "height": 48}}, "strands": 2000, "source": "skin"}"#;

#[test]
fn a_bakes_ladder_is_queued_like_a_bake_and_returns_its_rungs() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    let id = server.post_json("/v1/bakes", TINY).body_json()["id"].as_str().unwrap().to_string();
    assert_eq!(server.wait(&id)["state"], "succeeded");
    let route = format!("/v1/bakes/{id}/ladder");
    // Nothing asked for yet; bad settings named.
    assert!(server.get(&format!("{route}?truth_samples=8&quick=true")).problem(404).contains("POST /v1/bakes/"));
    assert!(server.post_json(&route, r#"{"truth_samples": 2}"#).problem(400).contains("truth_samples: must be in [8, 1024], got 2"));
    assert!(server.post_json(&route, r#"{"samples": 8}"#).problem(400).contains("unknown field"));
    // A ladder's reference is bounded in pixels x samples (1024x768 at 64): a large frame is
    // told the most it may ask for, or to bake a smaller image.
    for (image, asked, told) in [
        ("2048, \"height\": 1536", 64, "a 2048x1536 frame at 64 samples per point is more than a ladder may trace (50331648 pixel samples); at most 16 for this frame"),
        ("4096, \"height\": 4096", 8, "a 4096x4096 frame at 8 samples per point is more than a ladder may trace (50331648 pixel samples); this frame is too large for a ladder even at 8"),
    ] {
        let big = format!(r#"{{"scene": {{"image": {{"width": {image}}}}}, "strands": 300, "source": "skin"}}"#);
        let big_id = server.post_json("/v1/bakes", &big).body_json()["id"].as_str().unwrap().to_string();
        assert_eq!(server.wait(&big_id)["state"], "succeeded");
        let refused = server.post_json(&format!("/v1/bakes/{big_id}/ladder"), &format!(r#"{{"truth_samples": {asked}}}"#)).problem(400);
        assert!(refused.contains(told), "{refused}");
    }
    // Its bakes trace every CP, so a groom of more than 1.2 M CPs is refused too (a tiny image
    // passes the pixel bound), its count named. 5,000 strands of 250 CPs: 1.25 M.
    let dense = r#"{"scene": {"image": {"width": 32, "height": 24}, "hair": {"groom": {"strands": 5000, "cps_per_strand": 250}}}, "source": "skin"}"#;
    let dense_id = server.post_json("/v1/bakes", dense).body_json()["id"].as_str().unwrap().to_string();
    assert_eq!(server.wait(&dense_id)["state"], "succeeded");
    let refused = server.post_json(&format!("/v1/bakes/{dense_id}/ladder"), r#"{"truth_samples": 8, "quick": true}"#).problem(400);
    assert!(refused.contains("this scene has 1250000 control points, more than a ladder may bake (1200000"), "{refused}");
    // Queued: its own record, watched like a bake.
    let asked = server.post_json(&route, r#"{"truth_samples": 8, "quick": true}"#);
    assert_eq!(asked.status, 202, "{}", String::from_utf8_lossy(&asked.body));
    let ladder = asked.body_json();
    let lid = ladder["id"].as_str().unwrap().to_string();
    assert_ne!(lid, id);
    assert_eq!(ladder["kind"], "ladder");
    assert_eq!(ladder["ladder"], format!("{route}?truth_samples=8&quick=true"));
    assert_eq!(asked.header("location"), Some(format!("/v1/bakes/{lid}").as_str()));
    // The same request is the same ladder.
    assert_eq!(server.post_json(&route, r#"{"quick": true, "truth_samples": 8}"#).body_json()["id"], lid.as_str());
    let done = server.wait(&lid);
    assert_eq!(done["state"], "succeeded", "{done}");
    assert_eq!(done["frames"], 0);
    // The result: every rung with a finite time and error, the default path among them, the
    // reference's own rung against it, and a Pareto front that is not empty.
    let got = server.get(&format!("{route}?truth_samples=8&quick=true")).body_json();
    assert_eq!(got["id"], lid.as_str());
    let result = &got["result"];
    assert_eq!((result["of"].as_str(), result["truth_samples"].as_u64(), result["quick"].as_bool()), (Some(id.as_str()), Some(8), Some(true)));
    assert!(result["hair_pixels"].as_u64().unwrap() > 0 && result["reference_seconds"].as_f64().unwrap() > 0.0);
    let rungs = result["rungs"].as_array().unwrap();
    let names: Vec<&str> = rungs.iter().map(|r| r["name"].as_str().unwrap()).collect();
    for wanted in ["reference-4", "seed-planned", "default-path"] {
        assert!(names.contains(&wanted), "{wanted} missing from {names:?}");
    }
    for r in rungs {
        let (t, e) = (r["seconds"].as_f64().unwrap(), r["rmse"].as_f64().unwrap());
        assert!(t > 0.0 && t.is_finite() && e.is_finite() && e >= 0.0, "{r}");
        assert!((r["speed_up"].as_f64().unwrap() - result["reference_seconds"].as_f64().unwrap() / t).abs() < 1e-6 * r["speed_up"].as_f64().unwrap(), "{r}");
    }
    assert!(rungs.iter().any(|r| r["front"] == true));
    // Asked again: answered at once, with the result.
    let again = server.post_json(&route, r#"{"truth_samples": 8, "quick": true}"#);
    assert_eq!(again.status, 200);
    assert_eq!(again.body_json()["result"], *result);
    // A ladder has no frames, no plan and no ladder of its own.
    assert!(server.get(&format!("/v1/bakes/{lid}/frames/0")).problem(409).contains("accuracy ladder"));
    assert!(server.get(&format!("/v1/bakes/{lid}/plan")).problem(409).contains("accuracy ladder"));
    assert!(server.post_json(&format!("/v1/bakes/{lid}/ladder"), "{}").problem(409).contains("itself an accuracy ladder"));
    // It is kept across a restart.
    server.stop();
    let server = Server::start(dir.path());
    assert_eq!(server.get(&format!("{route}?truth_samples=8&quick=true")).body_json()["result"], *result);
    server.stop();
}

#[test]
fn a_ladder_can_be_cancelled_like_a_bake() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    let id = server.post_json("/v1/bakes", TINY).body_json()["id"].as_str().unwrap().to_string();
    server.wait(&id);
    // 1024 samples per point: caught running, in its reference render, which stops at its
    // next progress report (a ladder that ran to its next step instead would take tens of
    // seconds here, and a server stopping would wait for it).
    let lid = server.post_json(&format!("/v1/bakes/{id}/ladder"), r#"{"truth_samples": 1024}"#).body_json()["id"].as_str().unwrap().to_string();
    wait_running(&server, &lid);
    server.request("DELETE", &format!("/v1/bakes/{lid}"), &[], b"");
    let end = server.wait(&lid);
    assert_eq!(end["state"], "canceled", "{end}");
    assert_eq!(server.get(&format!("/v1/bakes/{id}/ladder?truth_samples=1024")).body_json()["result"], serde_json::Value::Null);
    // Asked again, it runs again (a canceled bake is queued anew), and a stop ends it too.
    server.post_json(&format!("/v1/bakes/{id}/ladder"), r#"{"truth_samples": 1024}"#);
    wait_running(&server, &lid);
    server.stop();
    let server = Server::start(dir.path());
    let state = server.get(&format!("/v1/bakes/{lid}")).body_json()["state"].clone();
    assert!(state == "queued" || state == "running", "a ladder stopped by a shutdown is queued again: {state}");
    server.request("DELETE", &format!("/v1/bakes/{lid}"), &[], b"");
    server.wait(&lid);
    server.stop();
}

#[test]
fn the_whole_plan_and_each_frames_timings_are_served() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    let id = baked(&server);
    // The environment half beside the occlusion half the bake followed.
    let plan = server.get(&format!("/v1/bakes/{id}/plan")).body_json();
    let effects: Vec<&str> = plan["choices"].as_array().unwrap().iter().map(|c| c["effect"].as_str().unwrap()).collect();
    for wanted in ["inner sphere (skin)", "specular", "environment prefilter", "shading normals", "lights"] {
        assert!(effects.contains(&wanted), "{wanted} missing from {effects:?}");
    }
    let occlusion: Vec<serde_json::Value> = server.get(&format!("/v1/bakes/{id}")).body_json()["plan"].as_array().unwrap().clone();
    for c in &occlusion {
        assert!(plan["choices"].as_array().unwrap().contains(c), "the bake's {c} is not in the whole plan");
    }
    assert!(plan["seconds"].as_f64().unwrap() >= 0.0);
    // A render says what it took; a hit says where it came from.
    let path = format!("/v1/bakes/{id}/frames/0?width=40&height=30");
    let first = server.get(&path);
    let timing = first.header("server-timing").unwrap().to_string();
    for metric in ["session;dur=", "pose;dur=", "shade;dur=", "raster;dur=", "encode;dur=", "total;dur="] {
        assert!(timing.contains(metric), "{metric} missing from {timing}");
    }
    let total: f64 = timing.split("total;dur=").nth(1).unwrap().parse().unwrap();
    let shade: f64 = timing.split("shade;dur=").nth(1).unwrap().split(',').next().unwrap().parse().unwrap();
    assert!(total >= shade && shade >= 0.0, "{timing}");
    assert_eq!(server.get(&path).header("server-timing"), Some("cache;desc=memory"));
    server.stop();
}

#[test]
fn jobs_are_listed_by_state() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path());
    let mut ids = Vec::new();
    for width in [40, 41, 42] {
        let job = server.post_json("/v1/jobs", &format!(r#"{{"bake": {SMALL}, "first": 0, "last": 0, "width": {width}, "height": 30}}"#)).body_json();
        ids.push(job["id"].as_str().unwrap().to_string());
    }
    for id in &ids {
        server.finish_job(id);
    }
    let listed = |query: &str| -> (Vec<String>, serde_json::Value) {
        let page = server.get(&format!("/v1/jobs?{query}")).body_json();
        (page["jobs"].as_array().unwrap().iter().map(|j| j["id"].as_str().unwrap().to_string()).collect(), page["next"].clone())
    };
    // A fourth whose bake is still running: another state among them.
    let slow = server.post_json("/v1/jobs", &format!(r#"{{"bake": {SLOW}, "first": 0, "last": 0, "width": 40, "height": 30}}"#)).body_json();
    let slow_bake = slow["bake"].as_str().unwrap().to_string();
    wait_running(&server, &slow_bake);
    let (everything, _) = listed("");
    assert_eq!(everything.len(), 4);
    let slow_id = slow["id"].as_str().unwrap().to_string();
    assert_eq!(listed("state=running").0, vec![slow_id.clone()]);
    let all: Vec<String> = everything.into_iter().filter(|j| *j != slow_id).collect();
    assert_eq!(listed("state=succeeded").0, all);
    assert_eq!(listed("state=queued"), (vec![], serde_json::Value::Null));
    assert_eq!(listed("state=failed").0, Vec::<String>::new());
    // Paged: a page of one, then the rest after it.
    let (first, next) = listed("state=succeeded&limit=1");
    assert_eq!((first.len(), next.as_str()), (1, Some(all[0].as_str())));
    assert_eq!(listed(&format!("state=succeeded&limit=5&after={}", all[0])).0, all[1..].to_vec());
    assert!(server.get("/v1/jobs?state=done").problem(400).contains("state must be queued, running, succeeded or failed, got \"done\""));
    server.request("DELETE", &format!("/v1/bakes/{slow_bake}"), &[], b"");
    server.wait(&slow_bake);
    // Its bake cancelled, the job's frames fail (a frame worker marks them, in its own time):
    // once it says failed, it is listed as failed.
    let state = || server.get(&format!("/v1/jobs/{slow_id}")).body_json()["state"].as_str().unwrap().to_string();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    while state() != "failed" {
        assert!(std::time::Instant::now() < deadline, "the job of a cancelled bake stays {}", state());
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    assert!(listed("state=failed").0.contains(&slow_id));
    assert!(!listed("state=queued").0.contains(&slow_id));
    server.stop();
}
