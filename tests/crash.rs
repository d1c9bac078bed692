//! `kill -9` of a real `hairbake serve` in the middle of a bake: after a restart every accepted
//! bake finishes, and the result is the same as an uninterrupted bake's.

mod common;

use common::{Http, ResponseExt, serve_process as serve};
use std::time::{Duration, Instant};

/// Status and body text of one request.
fn http(addr: &Http, method: &str, path: &str, body: &str) -> (u16, String) {
    let r = addr.request(method, path, &[("Content-Type", "application/json")], body.as_bytes());
    (r.status, String::from_utf8_lossy(&r.body).into_owned())
}

fn state(addr: &Http, id: &str) -> String {
    addr.get(&format!("/v1/bakes/{id}")).body_json()["state"].as_str().unwrap().to_string()
}

#[test]
fn kill_9_mid_bake_then_restart_finishes_it_identically() {
    let dir = tempfile::tempdir().unwrap();
    let request = r#"{"scene": "furry-torus", "strands": 3000, "rays": 128, "source": "raytrace"}"#;
    let (mut child, addr) = serve(dir.path());
    let (status, body) = http(&addr, "POST", "/v1/bakes", request);
    assert_eq!(status, 202, "{body}");
    let id = serde_json::from_str::<serde_json::Value>(&body).unwrap()["id"].as_str().unwrap().to_string();
    // Wait until it runs, then kill the server without warning.
    let start = Instant::now();
    while state(&addr, &id) != "running" {
        assert!(start.elapsed() < Duration::from_secs(30));
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_millis(200));
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!dir.path().join(format!("bakes/{id}.hbake")).exists(), "a half bake was left in place");

    let (mut child, addr) = serve(dir.path());
    let start = Instant::now();
    loop {
        match state(&addr, &id).as_str() {
            "succeeded" => break,
            "queued" | "running" => {}
            other => panic!("bake ended {other}"),
        }
        assert!(start.elapsed() < Duration::from_secs(120), "not resumed");
        std::thread::sleep(Duration::from_millis(50));
    }
    let resumed = std::fs::read(dir.path().join(format!("bakes/{id}.hbake"))).unwrap();
    child.kill().unwrap();
    child.wait().unwrap();

    // The same bake, uninterrupted, through the library.
    let scene = common::default_scene(3000, 1024, 768);
    let options = hairbake::pipeline::BakeOptions { source: hairbake::bake::Source::Raytrace, rays: 128, ..Default::default() };
    // As the service bakes: the occlusion half of the plan (inner sphere, calibration).
    let session = hairbake::pipeline::Session::new(scene, &hairbake::pipeline::Planning::Occlusion);
    let (bake, _) = session.bake(&options, None, &|_, _| {}, &std::sync::atomic::AtomicBool::new(false)).unwrap();
    assert!(resumed == hairbake::bake::file::encode(&bake), "the resumed bake differs from an uninterrupted one");
}

#[test]
fn submit_status_and_fetch_speak_to_a_server() {
    let dir = tempfile::tempdir().unwrap();
    let (mut child, addr) = serve(dir.path());
    let url = format!("http://{}", addr.addr);
    let run = |args: &[&str]| common::hairbake(args, dir.path());
    let out = run(&["submit", "--server", &url, "--strands", "200", "--source", "skin", "--wait"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["state"], "succeeded");
    let id = v["id"].as_str().unwrap();
    let out = run(&["status", "--server", &url, id]);
    assert!(out.status.success());
    assert_eq!(serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()["id"], id);
    let out = run(&["fetch", "--server", &url, id, "0", "--width", "40", "--height", "30", "--out", "f.png"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(image::open(dir.path().join("f.png")).unwrap().width(), 40);
    // Errors from the server reach the user as its problem detail.
    let out = run(&["fetch", "--server", &url, id, "7", "--out", "g.png"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("the shot has 1 frame"));
    let out = run(&["status", "--server", &url, &"0".repeat(64)]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("HTTP 404"));
    child.kill().unwrap();
    child.wait().unwrap();
    let out = run(&["status", "--server", &url, id]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("connecting to"));
}

fn job_state(addr: &Http, id: &str) -> serde_json::Value {
    addr.get(&format!("/v1/jobs/{id}")).body_json()
}

fn get_bytes(addr: &Http, path: &str) -> (u16, Vec<u8>) {
    let r = addr.get(path);
    (r.status, r.body)
}

#[test]
fn kill_9_mid_job_then_restart_serves_every_frame_intact() {
    let bake = r#"{"scene": {"hair": {"groom": {"strands": 3000}}, "animation": {"deform": {"deformer": "twist", "amplitude": 1.0, "frames": 16}}}, "source": "skin"}"#;
    let job = format!(r#"{{"bake": {bake}, "first": 0, "last": 15, "format": "exr", "width": 160, "height": 120}}"#);
    let dir = tempfile::tempdir().unwrap();
    let (mut child, addr) = serve(dir.path());
    let (status, body) = http(&addr, "POST", "/v1/jobs", &job);
    assert_eq!(status, 202, "{body}");
    let id = serde_json::from_str::<serde_json::Value>(&body).unwrap()["id"].as_str().unwrap().to_string();
    // Kill it while frames are being written: some done, some not.
    let start = Instant::now();
    loop {
        let v = job_state(&addr, &id);
        let done = v["frames"].as_array().unwrap().iter().filter(|f| f["state"] == "done").count();
        if done >= 2 {
            assert!(done < 16, "the job finished before the kill; make it longer");
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(60), "{v}");
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    // Damage what a crash at the worst moment could leave: a torn temporary file, and a frame
    // whose bytes no longer match their checksum.
    let frames_dir = dir.path().join("frames");
    std::fs::write(frames_dir.join(".torn.exr.tmp1.0"), b"half a frame").unwrap();
    let damaged = std::fs::read_dir(&frames_dir).unwrap().flatten().map(|e| e.path()).find(|p| p.extension().is_some_and(|e| e == "exr")).unwrap();
    let mut bytes = std::fs::read(&damaged).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&damaged, &bytes).unwrap();

    let (mut child, addr) = serve(dir.path());
    let done = addr.finish_job(&id);
    let resumed: Vec<Vec<u8>> = done["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            let (status, body) = get_bytes(&addr, f["url"].as_str().unwrap());
            assert_eq!(status, 200);
            body
        })
        .collect();
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!frames_dir.join(".torn.exr.tmp1.0").exists(), "the torn temporary file was kept");

    // The same job on a fresh server, uninterrupted.
    let fresh = tempfile::tempdir().unwrap();
    let (mut child, addr) = serve(fresh.path());
    let (status, _) = http(&addr, "POST", "/v1/jobs", &job);
    assert_eq!(status, 202);
    let done = addr.finish_job(&id);
    for (f, resumed) in done["frames"].as_array().unwrap().iter().zip(&resumed) {
        let (_, body) = get_bytes(&addr, f["url"].as_str().unwrap());
        assert!(&body == resumed, "frame {} differs from an uninterrupted run", f["frame"]);
    }
    child.kill().unwrap();
    child.wait().unwrap();
}

#[test]
fn a_bake_that_keeps_ending_the_server_fails_after_three_instead_of_looping() {
    let dir = tempfile::tempdir().unwrap();
    let request = r#"{"scene": "furry-torus", "strands": 20000, "rays": 256, "source": "raytrace"}"#;
    let mut id = String::new();
    for crash in 1..=hairbake::service::store::MAX_CRASHES {
        let (mut child, addr) = serve(dir.path());
        if crash == 1 {
            let (status, body) = http(&addr, "POST", "/v1/bakes", request);
            assert_eq!(status, 202, "{body}");
            id = serde_json::from_str::<serde_json::Value>(&body).unwrap()["id"].as_str().unwrap().to_string();
        }
        // Resumed after each earlier end; killed while it runs (as a bake that crashes would).
        let start = Instant::now();
        while state(&addr, &id) != "running" {
            assert!(start.elapsed() < Duration::from_secs(60), "crash {crash}: never running again");
            std::thread::sleep(Duration::from_millis(10));
        }
        child.kill().unwrap();
        child.wait().unwrap();
    }
    let (mut child, addr) = serve(dir.path());
    let v = addr.get(&format!("/v1/bakes/{id}")).body_json();
    assert_eq!(v["state"], "failed", "{v}");
    assert!(v["error"].as_str().unwrap().contains("3 times in a row"), "{v}");
    // Asked for again, it runs afresh (and a clean stop would not count as a crash).
    let (status, body) = http(&addr, "POST", "/v1/bakes", request);
    assert_eq!(status, 202, "{body}");
    assert!(matches!(state(&addr, &id).as_str(), "queued" | "running"));
    child.kill().unwrap();
    child.wait().unwrap();
}
