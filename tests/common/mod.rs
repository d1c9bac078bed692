//! Fixtures shared by the integration tests: scenes, and HTTP to a server (in this process or a
//! real `hairbake serve`) through the library's own client (`service::client`).
#![allow(dead_code)] // each test binary uses a part

use hairbake::scene::{self, Scene, desc::*};
use hairbake::service::client::{self, Response};
use std::path::Path;
use std::time::{Duration, Instant};

/// Runs the `hairbake` binary in `dir`.
/// Polls `done` every 20 ms until it holds; fails naming `what` if it does not within `within`.
pub fn eventually(within: Duration, what: &str, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(start.elapsed() < within, "{what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

pub fn hairbake(args: &[&str], dir: &Path) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_hairbake")).args(args).current_dir(dir).output().expect("runs")
}

/// A scene from JSON text (file paths relative to the current directory).
pub fn scene_from(json: &str) -> Scene {
    let desc: SceneDesc = scene::parse(json, "test").unwrap();
    scene::build(&desc, Path::new("."), "test").unwrap()
}

/// The built-in scene's description with `strands` strands, a `width` x `height` image and the
/// given animation.
pub fn default_desc(strands: u32, width: u32, height: u32, animation: Option<AnimationDesc>) -> SceneDesc {
    let (mut desc, _) = scene::load(scene::DEFAULT_SCENE).unwrap();
    if let HairDesc::Groom(g) = &mut desc.hair {
        g.strands = strands;
    }
    desc.image.width = width;
    desc.image.height = height;
    desc.animation = animation;
    desc
}

/// The built-in scene with `strands` strands and a `width` x `height` image.
pub fn default_scene(strands: u32, width: u32, height: u32) -> Scene {
    default_animated(strands, width, height, None)
}

pub fn default_animated(strands: u32, width: u32, height: u32, animation: Option<AnimationDesc>) -> Scene {
    scene::build(&default_desc(strands, width, height, animation), Path::new("."), "test").unwrap()
}

/// A built-in deformer as a scene's animation.
pub fn deform(deformer: Deformer, amplitude: f32, frames: u32) -> Option<AnimationDesc> {
    Some(AnimationDesc::Deform(DeformDesc { deformer, amplitude, frames }))
}

/// What the tests read from a response besides `client::Response`'s own accessors.
pub trait ResponseExt {
    /// The body as JSON, whatever the status.
    fn body_json(&self) -> serde_json::Value;
    /// The detail of a problem document with this status (checking its media type).
    fn problem(&self, status: u16) -> String;
}

impl ResponseExt for Response {
    fn body_json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body).unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&self.body)))
    }

    fn problem(&self, status: u16) -> String {
        assert_eq!(self.status, status, "{}", String::from_utf8_lossy(&self.body));
        assert_eq!(self.header("content-type"), Some("application/problem+json"));
        let v = self.body_json();
        assert_eq!(v["status"], status);
        v["detail"].as_str().unwrap().to_string()
    }
}

/// HTTP/1.1 to a server at `addr`.
pub struct Http {
    pub addr: String,
}

impl Http {
    pub fn request(&self, method: &str, path: &str, headers: &[(&str, &str)], body: &[u8]) -> Response {
        client::request(&self.addr, method, path, headers, body).unwrap_or_else(|e| panic!("{method} {path}: {e}"))
    }

    pub fn post_json(&self, path: &str, body: &str) -> Response {
        self.request("POST", path, &[("Content-Type", "application/json")], body.as_bytes())
    }

    pub fn get(&self, path: &str) -> Response {
        self.request("GET", path, &[], b"")
    }

    /// Polls a bake until it leaves queued/running; returns its last state document.
    pub fn wait(&self, id: &str) -> serde_json::Value {
        let start = Instant::now();
        loop {
            let v = self.get(&format!("/v1/bakes/{id}")).body_json();
            let state = v["state"].as_str().unwrap().to_string();
            assert!((0.0..=1.0).contains(&v["progress"].as_f64().unwrap()));
            if state != "queued" && state != "running" {
                return v;
            }
            assert!(start.elapsed() < Duration::from_secs(120), "bake {id} did not finish");
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Polls a job until every frame is done.
    pub fn finish_job(&self, id: &str) -> serde_json::Value {
        let start = Instant::now();
        loop {
            let v = self.get(&format!("/v1/jobs/{id}")).body_json();
            match v["state"].as_str().unwrap() {
                "succeeded" => return v,
                "failed" => panic!("job failed: {v}"),
                _ => {}
            }
            assert!(start.elapsed() < Duration::from_secs(120), "job not finished: {v}");
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// A server in this process on loopback (port 0).
pub struct Server {
    pub http: Http,
    spawned: hairbake::service::Spawned,
}

impl std::ops::Deref for Server {
    type Target = Http;
    fn deref(&self) -> &Http {
        &self.http
    }
}

impl Server {
    pub fn start(data: &Path) -> Server {
        Self::start_with(hairbake::service::Config::new(data.to_path_buf()))
    }

    pub fn start_with(config: hairbake::service::Config) -> Server {
        let spawned = hairbake::service::Spawned::start(config).unwrap();
        Server { http: Http { addr: spawned.addr.to_string() }, spawned }
    }

    /// Stops the server as SIGTERM would, and checks it ended cleanly.
    pub fn stop(self) {
        self.spawned.stop().unwrap();
    }
}

/// A real `hairbake serve` on `data` (port 0), and HTTP to it.
pub fn serve_process(data: &Path) -> (std::process::Child, Http) {
    use std::io::BufRead;
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_hairbake"))
        .args(["serve", "--addr", "127.0.0.1:0", "--data"])
        .arg(data)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let addr = line.split("http://").nth(1).and_then(|r| r.split_whitespace().next()).expect("address line").to_string();
    (child, Http { addr })
}
