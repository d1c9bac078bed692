//! Many processes on one queue of record: API nodes (`serve --workers 0`) and workers
//! (`hairbake worker`) sharing a PostgreSQL database and a file store. A worker killed with
//! `kill -9` mid-bake, or frozen with SIGSTOP past its lease, loses the bake to another, which
//! finishes it byte for byte as one uninterrupted worker would; a late completion from the frozen
//! one is refused; a second API node answers for bakes submitted to the first.
//!
//! The hundred bakes run on the loopback S3 of `.ci/s3` where `HAIRBAKE_TEST_S3` names it (else
//! on a file store), and their frames are compared with those of one server alone.
//!
//! Needs a PostgreSQL server: `HAIRBAKE_TEST_POSTGRES` names one (`.ci/run` starts it); without
//! it every test here skips with a message.

mod common;

use common::{Http, ResponseExt};
use std::io::BufRead;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A database of its own on the server `HAIRBAKE_TEST_POSTGRES` names: its URL, and a guard
/// that drops it.
fn database() -> Option<(String, impl Drop)> {
    let Ok(url) = std::env::var("HAIRBAKE_TEST_POSTGRES") else {
        eprintln!("skipped: HAIRBAKE_TEST_POSTGRES is not set (.ci/run starts a PostgreSQL server on loopback and sets it)");
        return None;
    };
    struct Guard(String, String);
    impl Drop for Guard {
        fn drop(&mut self) {
            if let Ok(mut c) = postgres::Client::connect(&self.0, postgres::NoTls) {
                let _ = c.batch_execute(&format!("DROP DATABASE IF EXISTS {} WITH (FORCE)", self.1));
            }
        }
    }
    let name = format!("hairbake_farm_{}_{}", std::process::id(), std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().subsec_nanos());
    postgres::Client::connect(&url, postgres::NoTls).expect("connecting to HAIRBAKE_TEST_POSTGRES").batch_execute(&format!("CREATE DATABASE {name}")).unwrap();
    let (base, _) = url.rsplit_once('/').expect("a URL naming a database");
    Some((format!("{base}/{name}"), Guard(url, name)))
}

/// A child process, killed when dropped (so that a failing test leaves none behind).
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `hairbake ARGS` and waits for its first line on stdout.
fn start(args: &[&str]) -> (Proc, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_hairbake")).args(args).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    (Proc(child), line)
}

/// The URL of the file store in `dir`.
fn file_store(dir: &Path) -> String {
    format!("file://{}", dir.display())
}

/// The object `name` of the shared store at `url`, if it has one.
fn stored(url: &str, name: &str) -> Option<Vec<u8>> {
    hairbake::service::objects::Objects::open(&url.parse().unwrap()).unwrap().get(name).unwrap()
}

/// An API node without workers.
fn api(data: &Path, db: &str, store: &str) -> (Proc, Http) {
    let (child, line) = start(&["serve", "--addr", "127.0.0.1:0", "--workers", "0", "--lease", "2", "--database", db, "--store", store, "--data", data.to_str().unwrap()]);
    let addr = line.split("http://").nth(1).and_then(|r| r.split_whitespace().next()).expect("address line").to_string();
    (child, Http { addr })
}

fn worker(data: &Path, db: &str, store: &str) -> Proc {
    let (child, line) = start(&["worker", "--lease", "2", "--database", db, "--store", store, "--data", data.to_str().unwrap()]);
    assert!(line.contains("worker") && line.contains("running"), "{line}");
    child
}

fn bake_state(api: &Http, id: &str) -> String {
    api.get(&format!("/v1/bakes/{id}")).body_json()["state"].as_str().unwrap().to_string()
}

fn wait_for(what: &str, limit: Duration, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(start.elapsed() < limit, "{what}: not within {limit:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn signal(child: &Proc, sig: &str) {
    assert!(Command::new("kill").args([sig, &child.0.id().to_string()]).status().unwrap().success());
}

/// The bake the request below makes, uninterrupted, through the library.
fn uninterrupted() -> Vec<u8> {
    let scene = common::default_scene(3000, 1024, 768);
    let options = hairbake::pipeline::BakeOptions { source: hairbake::bake::Source::Raytrace, rays: 128, ..Default::default() };
    let session = hairbake::pipeline::Session::new(scene, &hairbake::pipeline::Planning::Occlusion);
    let (bake, _) = session.bake(&options, None, &|_, _| {}, &std::sync::atomic::AtomicBool::new(false)).unwrap();
    hairbake::bake::file::encode(&bake)
}

const REQUEST: &str = r#"{"scene": "furry-torus", "strands": 3000, "rays": 128, "source": "raytrace"}"#;

#[test]
fn a_bake_outlives_a_killed_and_a_frozen_worker_and_any_api_node_answers_for_it() {
    let Some((db, _guard)) = database() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (store_dir, a, b) = (dir.path().join("store"), dir.path().join("a"), dir.path().join("b"));
    let store = &file_store(&store_dir);
    let (_node_a, http_a) = api(&a, &db, store);
    let (_node_b, http_b) = api(&b, &db, store);
    let w1 = worker(&dir.path().join("w1"), &db, store);

    let r = http_a.request("POST", "/v1/bakes", &[("Content-Type", "application/json")], REQUEST.as_bytes());
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.body_json()["id"].as_str().unwrap().to_string();
    // The same request on the other node is the same bake, not a second one.
    let again = http_b.request("POST", "/v1/bakes", &[("Content-Type", "application/json")], REQUEST.as_bytes());
    assert_eq!(again.body_json()["id"], id.as_str());

    // The first worker claims it and is killed without warning.
    wait_for("running on worker 1", Duration::from_secs(30), || bake_state(&http_b, &id) == "running");
    std::thread::sleep(Duration::from_millis(300));
    drop(w1);
    // The second claims it once the lease (2 s) expires, and is frozen while it bakes.
    let w2 = worker(&dir.path().join("w2"), &db, store);
    let mut client = postgres::Client::connect(&db, postgres::NoTls).unwrap();
    let attempt = |c: &mut postgres::Client| -> i64 { c.query_one("SELECT attempt FROM bakes WHERE id = $1", &[&id]).unwrap().get(0) };
    wait_for("claimed again", Duration::from_secs(30), || attempt(&mut client) == 2);
    std::thread::sleep(Duration::from_millis(300));
    signal(&w2, "-STOP");
    // A third finishes it after the frozen one's lease expires.
    let _w3 = worker(&dir.path().join("w3"), &db, store);
    wait_for("succeeded", Duration::from_secs(180), || bake_state(&http_a, &id) == "succeeded");
    assert_eq!(attempt(&mut client), 3);
    let finished = std::fs::read(store_dir.join(format!("bakes/{id}.hbake"))).unwrap();
    // Thawed, the frozen worker finds its lease lost (its next renewal stops its bake) and its
    // late completion changes nothing. (That a completion with a stale attempt is refused while
    // the new attempt still runs is `records::conformance`'s.)
    signal(&w2, "-CONT");
    std::thread::sleep(Duration::from_secs(3));
    let v = http_b.get(&format!("/v1/bakes/{id}")).body_json();
    assert_eq!((v["state"].as_str(), v["progress"].as_f64()), (Some("succeeded"), Some(1.0)), "{v}");
    assert_eq!(attempt(&mut client), 3, "nobody claimed it again");
    assert!(std::fs::read(store_dir.join(format!("bakes/{id}.hbake"))).unwrap() == finished);
    assert!(finished == uninterrupted(), "the bake differs from an uninterrupted one");

    // A job submitted to one node renders on the worker, and its frame is served by the other.
    let job = format!(r#"{{"bake": {REQUEST}, "first": 0, "last": 0, "width": 64, "height": 48}}"#);
    let r = http_a.request("POST", "/v1/jobs", &[("Content-Type", "application/json")], job.as_bytes());
    assert!(matches!(r.status, 200 | 201 | 202), "{}", String::from_utf8_lossy(&r.body));
    let job_id = r.body_json()["id"].as_str().unwrap().to_string();
    wait_for("the job's frames", Duration::from_secs(60), || {
        let v = http_b.get(&format!("/v1/jobs/{job_id}")).body_json();
        v["frames"].as_array().is_some_and(|f| f.iter().all(|f| f["state"] == "done"))
    });
    let r = http_b.get(&format!("/v1/bakes/{id}/frames/0?format=png&width=64&height=48"));
    assert_eq!(r.status, 200);
    assert!(r.body.starts_with(b"\x89PNG"));
}

#[test]
fn a_worker_refuses_records_of_its_own_and_a_bad_database_is_named() {
    let out = Command::new(env!("CARGO_BIN_EXE_hairbake")).args(["worker", "--data", "/nonexistent/w"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("a worker needs records that other processes share"), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_hairbake")).args(["serve", "--database", "mysql://u:pw@h/db"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("expected `sqlite` or a postgres://") && !err.contains("pw"), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_hairbake")).args(["serve", "--store", "gs://bucket/x"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("gs://bucket/x: expected file:///DIR or s3://BUCKET/PREFIX"), "{err}");
    // Configurations that cannot work are refused before anything starts.
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    let out = Command::new(env!("CARGO_BIN_EXE_hairbake")).args(["serve", "--addr", "127.0.0.1:0", "--workers", "0", "--data"]).arg(&data).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--workers 0 with SQLite records: nothing would run the bakes"), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_hairbake"))
        .args(["serve", "--addr", "127.0.0.1:0", "--database", "postgres://farm:pw@127.0.0.1:1/hb", "--data"])
        .arg(&data)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("needs --store file:///DIR or s3://BUCKET/PREFIX") && !err.contains("pw"), "{err}");
    // The password in the environment is not shown by --help.
    let out = Command::new(env!("CARGO_BIN_EXE_hairbake")).args(["serve", "--help"]).env("HAIRBAKE_DATABASE", "postgres://farm:s3cret@h/db").output().unwrap();
    assert!(!String::from_utf8_lossy(&out.stdout).contains("s3cret"));
}

/// The bake of `strands` strands of the bent torus (3 frames), skin source, as one uninterrupted
/// worker makes it, through the library.
fn small_bake(strands: u32) -> Vec<u8> {
    let scene = common::default_animated(strands, 1024, 768, common::deform(hairbake::skin::deform::Deformer::Bend, 0.5, 3));
    let options = hairbake::pipeline::BakeOptions { source: hairbake::bake::Source::Skin, ..Default::default() };
    let session = hairbake::pipeline::Session::new(scene, &hairbake::pipeline::Planning::Occlusion);
    let (bake, _) = session.bake(&options, None, &|_, _| {}, &std::sync::atomic::AtomicBool::new(false)).unwrap();
    hairbake::bake::file::encode(&bake)
}

fn small_request(strands: u32) -> String {
    format!(
        r#"{{"scene": {{"hair": {{"groom": {{"strands": {strands}}}}}, "animation": {{"deform": {{"deformer": "bend", "amplitude": 0.5, "frames": 3}}}}}}, "source": "skin"}}"#
    )
}

#[test]
fn a_hundred_bakes_and_their_frames_end_once_each_through_a_killed_and_a_frozen_worker() {
    let started = Instant::now();
    a_hundred_bakes_body();
    eprintln!("100 bakes and frames through a killed and a frozen worker: {:?}", started.elapsed());
}

fn a_hundred_bakes_body() {
    let Some((db, _guard)) = database() else { return };
    let dir = tempfile::tempdir().unwrap();
    // On the loopback S3 where there is one (the file store is the test above's).
    let store = &match hairbake::service::objects::test_location() {
        Some(s3) => s3.to_string(),
        None => file_store(&dir.path().join("store")),
    };
    eprintln!("100 bakes on the store {store}");
    let (_node, http) = api(&dir.path().join("a"), &db, store);
    let w1 = worker(&dir.path().join("w1"), &db, store);
    let w2 = worker(&dir.path().join("w2"), &db, store);
    let _w3 = worker(&dir.path().join("w3"), &db, store);
    // 100 bakes, each with a job of one of its 3 frames.
    let mut ids = Vec::new();
    let mut jobs = Vec::new();
    for k in 0..100u32 {
        let strands = 100 + k;
        let job = format!(r#"{{"bake": {}, "first": {n}, "last": {n}, "width": 48, "height": 36}}"#, small_request(strands), n = k % 3);
        // As a farm's client does: a full queue (429, 64 bakes waiting) is retried a moment later.
        let r = loop {
            let r = http.request("POST", "/v1/jobs", &[("Content-Type", "application/json")], job.as_bytes());
            if r.status != 429 {
                break r;
            }
            std::thread::sleep(Duration::from_millis(200));
        };
        assert!(matches!(r.status, 200 | 201 | 202), "{}", String::from_utf8_lossy(&r.body));
        let v = r.body_json();
        ids.push((strands, v["bake"].as_str().unwrap().to_string()));
        jobs.push(v["id"].as_str().unwrap().to_string());
    }
    let mut client = postgres::Client::connect(&db, postgres::NoTls).unwrap();
    let count = |c: &mut postgres::Client, sql: &str| -> i64 { c.query_one(sql, &[]).unwrap().get(0) };
    // Once some bakes are done, one worker is killed and another frozen past its lease (2 s).
    wait_for("a tenth of the bakes", Duration::from_secs(120), || count(&mut client, "SELECT COUNT(*) FROM bakes WHERE state = 'succeeded'") >= 10);
    drop(w1);
    signal(&w2, "-STOP");
    std::thread::sleep(Duration::from_secs(3));
    signal(&w2, "-CONT");
    wait_for("every job", Duration::from_secs(600), || {
        count(&mut client, "SELECT COUNT(*) FROM job_frames WHERE state = 'done'") == 100
            || count(&mut client, "SELECT COUNT(*) FROM job_frames WHERE state = 'failed'") > 0
    });
    assert_eq!(count(&mut client, "SELECT COUNT(*) FROM bakes WHERE state = 'succeeded'"), 100);
    assert_eq!(count(&mut client, "SELECT COUNT(*) FROM job_frames WHERE state <> 'done'"), 0);
    assert_eq!(count(&mut client, "SELECT COUNT(*) FROM bakes WHERE owner IS NOT NULL OR lease_until IS NOT NULL"), 0, "no lease left behind");
    // As the client sees them: every job done, every bake succeeded and byte for byte what one
    // worker makes, every frame served.
    for job in &jobs {
        assert_eq!(http.get(&format!("/v1/jobs/{job}")).body_json()["state"], "succeeded", "job {job}");
    }
    // Every bake is stored; every tenth (the library's bake costs as much as the worker's) is
    // compared byte for byte.
    for (strands, id) in &ids {
        assert!(stored(store, &format!("bakes/{id}.hbake")).is_some(), "bake of {strands} strands");
    }
    for (strands, id) in ids.iter().step_by(10) {
        let bake = stored(store, &format!("bakes/{id}.hbake")).unwrap();
        assert!(bake == small_bake(*strands), "bake of {strands} strands differs from one worker's");
    }
    // Every tenth job's frame, as the farm serves it (rendered by whichever worker), is byte for
    // byte the frame of one server alone (SQLite, its own worker) given the same job.
    let lone_dir = dir.path().join("lone");
    let (_lone, lone_line) = start(&["serve", "--addr", "127.0.0.1:0", "--data", lone_dir.to_str().unwrap()]);
    let lone = Http { addr: lone_line.split("http://").nth(1).and_then(|r| r.split_whitespace().next()).expect("address line").to_string() };
    for k in (0..100u32).step_by(10) {
        let (strands, id) = &ids[k as usize];
        let n = k % 3;
        let job = format!(r#"{{"bake": {}, "first": {n}, "last": {n}, "width": 48, "height": 36}}"#, small_request(*strands));
        let r = lone.request("POST", "/v1/jobs", &[("Content-Type", "application/json")], job.as_bytes());
        assert!(matches!(r.status, 200 | 201 | 202), "{}", String::from_utf8_lossy(&r.body));
        assert_eq!(r.body_json()["bake"], id.as_str(), "the same bake id alone as on the farm");
        let lone_job = r.body_json()["id"].as_str().unwrap().to_string();
        wait_for("the lone server's job", Duration::from_secs(60), || lone.get(&format!("/v1/jobs/{lone_job}")).body_json()["state"] == "succeeded");
        let frame = format!("/v1/bakes/{id}/frames/{n}?format=png&width=48&height=36");
        let (farm, alone) = (http.get(&frame), lone.get(&frame));
        assert_eq!((farm.status, alone.status), (200, 200));
        assert!(farm.body == alone.body, "frame {n} of the bake of {strands} strands differs from one server's");
        // What the API node served is what a worker stored (not a render of its own).
        let key = hairbake::service::store::frame_key(id, n, "png", 48, 36);
        assert!(stored(store, &format!("frames/{key}.png")).is_some_and(|b| b == farm.body), "frame {n} of {strands} strands: not the stored one");
    }
}

#[test]
fn a_worker_stopped_with_sigterm_hands_its_bake_back_uncounted() {
    let Some((db, _guard)) = database() else { return };
    let dir = tempfile::tempdir().unwrap();
    let store_url = file_store(&dir.path().join("store"));
    let (_node, http) = api(&dir.path().join("a"), &db, &store_url);
    let w1_data = dir.path().join("w1");
    let (w1, line) = start(&["worker", "--lease", "2", "--database", &db, "--store", &store_url, "--data", w1_data.to_str().unwrap(), "--metrics-addr", "127.0.0.1:0"]);
    let metrics = Http { addr: line.split("http://").nth(1).and_then(|r| r.split('/').next()).expect("the metrics address").to_string() };
    let slow = r#"{"scene": "furry-torus", "strands": 20000, "rays": 256, "source": "raytrace"}"#;
    let id = http.request("POST", "/v1/bakes", &[("Content-Type", "application/json")], slow.as_bytes()).body_json()["id"].as_str().unwrap().to_string();
    wait_for("running", Duration::from_secs(30), || bake_state(&http, &id) == "running");
    // The worker's own metrics show the lease it holds; the API node's show none.
    let text = String::from_utf8(metrics.get("/metrics").body).unwrap();
    assert!(text.contains("hairbake_leases{kind=\"bake\"} 1\n"), "{text}");
    assert!(String::from_utf8(http.get("/metrics").body).unwrap().contains("hairbake_leases{kind=\"bake\"} 0\n"));
    assert_eq!(metrics.get("/v1/bakes").status, 404, "a worker serves nothing but its health and metrics");
    signal(&w1, "-TERM");
    let mut w1 = w1;
    let start = Instant::now();
    let status = loop {
        if let Some(status) = w1.0.try_wait().unwrap() {
            break status;
        }
        assert!(start.elapsed() < Duration::from_secs(20), "the worker did not stop on SIGTERM");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "{status:?}");
    let mut client = postgres::Client::connect(&db, postgres::NoTls).unwrap();
    let row = client.query_one("SELECT state, attempt, crashes, owner FROM bakes WHERE id = $1", &[&id]).unwrap();
    let (state, attempt, crashes, owner): (String, i64, i32, Option<String>) = (row.get(0), row.get(1), row.get(2), row.get(3));
    assert_eq!((state.as_str(), attempt, crashes, owner), ("queued", 1, 0, None), "handed back at once, no crash counted");
    // Another worker takes it straight away (no lease to wait out).
    let _w2 = worker(&dir.path().join("w2"), &db, &store_url);
    wait_for("claimed again", Duration::from_secs(10), || client.query_one("SELECT attempt FROM bakes WHERE id = $1", &[&id]).unwrap().get::<_, i64>(0) == 2);
    http.request("DELETE", &format!("/v1/bakes/{id}"), &[], b"");
}

#[test]
fn a_worker_with_concurrency_two_holds_two_bakes_at_once() {
    let Some((db, _guard)) = database() else { return };
    let dir = tempfile::tempdir().unwrap();
    let store = &file_store(&dir.path().join("store"));
    let (_node, http) = api(&dir.path().join("a"), &db, store);
    let data = dir.path().join("w");
    let (_w, line) = start(&["worker", "--lease", "2", "--concurrency", "2", "--database", &db, "--store", store, "--data", data.to_str().unwrap()]);
    assert!(line.contains("running"), "{line}");
    let ids: Vec<String> = [20000, 20001]
        .iter()
        .map(|strands| {
            let slow = format!(r#"{{"scene": "furry-torus", "strands": {strands}, "rays": 256, "source": "raytrace"}}"#);
            http.request("POST", "/v1/bakes", &[("Content-Type", "application/json")], slow.as_bytes()).body_json()["id"].as_str().unwrap().to_string()
        })
        .collect();
    wait_for("both running", Duration::from_secs(30), || ids.iter().all(|id| bake_state(&http, id) == "running"));
    let mut client = postgres::Client::connect(&db, postgres::NoTls).unwrap();
    let owners: Vec<Option<String>> = client.query("SELECT owner FROM bakes WHERE state = 'running'", &[]).unwrap().iter().map(|r| r.get(0)).collect();
    assert_eq!(owners.len(), 2, "both still running: {owners:?}");
    assert!(owners[0].is_some() && owners[0] == owners[1], "one worker holds both: {owners:?}");
    for id in &ids {
        http.request("DELETE", &format!("/v1/bakes/{id}"), &[], b"");
    }
}
