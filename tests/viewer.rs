//! The web viewer (issue 17) in a real headless browser: Debian's `chromium` driven through
//! `chromedriver`'s WebDriver protocol (W3C, JSON over HTTP) against a server in this process.
//! Skips with a message where either is not installed (`.ci/run` installs both).
//!
//! The page is loaded, a small animated bake submitted through its form, its progress followed
//! to done, its frame drawn at a non-zero size, the frame slider moved to a different frame, a
//! broken scene refused with the field named (by the page's schema check, and by the server),
//! each frame's timings shown, the whole plan read, an accuracy ladder run from the page and
//! read as a table and a plot, jobs filtered by state, an accessibility audit (labels, names,
//! descriptions, keyboard, contrast) passed, and screenshots saved under the test's scratch
//! directory (`CARGO_TARGET_TMPDIR`).

mod common;

use common::ResponseExt;

use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The first of `names` found on PATH.
fn which(names: &[&str]) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    names.iter().find_map(|name| std::env::split_paths(&path).map(|d| d.join(name)).find(|p| p.is_file()))
}

/// One HTTP/1.1 request with a JSON body to chromedriver, whose connections stay open: the
/// answer is read to its Content-Length (or its chunks). Status and body.
fn http(addr: &str, method: &str, path: &str, body: &[u8]) -> std::io::Result<(u16, Vec<u8>)> {
    use std::io::{BufRead, BufReader, Read, Write};
    let mut stream = std::net::TcpStream::connect(addr)?;
    stream.set_read_timeout(Some(Duration::from_secs(120)))?;
    write!(stream, "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n", body.len())?;
    stream.write_all(body)?;
    let mut reader = BufReader::new(stream);
    let mut line = String::new();
    reader.read_line(&mut line)?;
    let status = line.split_whitespace().nth(1).and_then(|s| s.parse().ok()).unwrap_or(0);
    let (mut length, mut chunked) = (None, false);
    loop {
        line.clear();
        reader.read_line(&mut line)?;
        let header = line.trim_end();
        if header.is_empty() {
            break;
        }
        let lower = header.to_ascii_lowercase();
        if let Some(v) = lower.strip_prefix("content-length:") {
            length = v.trim().parse::<usize>().ok();
        }
        chunked |= lower.starts_with("transfer-encoding:") && lower.contains("chunked");
    }
    let mut reply = Vec::new();
    if chunked {
        loop {
            line.clear();
            reader.read_line(&mut line)?;
            let size = usize::from_str_radix(line.trim(), 16).unwrap_or(0);
            if size == 0 {
                break;
            }
            let mut chunk = vec![0; size + 2];
            reader.read_exact(&mut chunk)?;
            reply.extend_from_slice(&chunk[..size]);
        }
    } else if let Some(n) = length {
        reply.resize(n, 0);
        reader.read_exact(&mut reply)?;
    } else {
        reader.read_to_end(&mut reply)?;
    }
    Ok((status, reply))
}

/// A headless browser session through chromedriver.
struct Browser {
    driver: Child,
    addr: String,
    session: String,
}

const ELEMENT: &str = "element-6066-11e4-a52e-4f735466cecf";

impl Browser {
    fn start() -> Option<Browser> {
        let (Some(chromedriver), Some(chromium)) = (which(&["chromedriver"]), which(&["chromium", "chromium-browser", "google-chrome"])) else {
            eprintln!("viewer: skipped, no chromium and chromedriver installed (apt-get install chromium chromium-driver)");
            return None;
        };
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let driver = Command::new(chromedriver).arg(format!("--port={port}")).stdout(Stdio::null()).stderr(Stdio::null()).spawn().expect("chromedriver starts");
        let addr = format!("127.0.0.1:{port}");
        let start = Instant::now();
        while !http(&addr, "GET", "/status", b"").is_ok_and(|r| r.0 == 200) {
            assert!(start.elapsed() < Duration::from_secs(30), "chromedriver did not answer on {addr}");
            std::thread::sleep(Duration::from_millis(100));
        }
        let caps = json!({"capabilities": {"alwaysMatch": {"browserName": "chrome", "goog:chromeOptions": {
            "binary": chromium,
            "args": ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1280,1400"]
        }}}});
        let mut browser = Browser { driver, addr, session: String::new() };
        let created = browser.call("POST", "/session", caps);
        browser.session = created["sessionId"].as_str().expect("a session id").to_string();
        Some(browser)
    }

    /// A WebDriver command; its `value`.
    fn call(&self, method: &str, path: &str, body: Value) -> Value {
        let body = if method == "GET" || method == "DELETE" { Vec::new() } else { body.to_string().into_bytes() };
        let (status, reply) = http(&self.addr, method, path, &body).unwrap_or_else(|e| panic!("{method} {path}: {e}"));
        let v: Value = serde_json::from_slice(&reply).unwrap_or_else(|_| panic!("{method} {path}: {}", String::from_utf8_lossy(&reply)));
        assert_eq!(status, 200, "{method} {path}: {v}");
        v["value"].clone()
    }

    fn session(&self, method: &str, path: &str, body: Value) -> Value {
        self.call(method, &format!("/session/{}{path}", self.session), body)
    }

    fn goto(&self, url: &str) {
        self.session("POST", "/url", json!({ "url": url }));
    }

    fn find(&self, css: &str) -> String {
        self.session("POST", "/element", json!({"using": "css selector", "value": css}))[ELEMENT].as_str().unwrap_or_else(|| panic!("no element {css}")).to_string()
    }

    fn click(&self, css: &str) {
        let e = self.find(css);
        self.session("POST", &format!("/element/{e}/click"), json!({}));
    }

    fn type_into(&self, css: &str, text: &str) {
        let e = self.find(css);
        self.session("POST", &format!("/element/{e}/clear"), json!({}));
        self.session("POST", &format!("/element/{e}/value"), json!({ "text": text }));
    }

    fn script(&self, js: &str) -> Value {
        self.session("POST", "/execute/sync", json!({"script": js, "args": []}))
    }

    /// Waits until the script returns something truthy; returns it.
    fn wait_for(&self, what: &str, js: &str, within: Duration) -> Value {
        let start = Instant::now();
        loop {
            let v = self.script(js);
            if !(v.is_null() || v == json!(false) || v == json!("") || v == json!(0)) {
                return v;
            }
            assert!(start.elapsed() < within, "{what}: not within {within:?} (page errors: {})", self.script("return document.getElementById('errors').innerText"));
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn screenshot(&self, path: &Path) {
        use base64_png::decode;
        let b64 = self.session("GET", "/screenshot", json!({}));
        std::fs::write(path, decode(b64.as_str().unwrap())).unwrap();
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        if !self.session.is_empty() {
            let _ = http(&self.addr, "DELETE", &format!("/session/{}", self.session), b"");
        }
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

/// Standard base64 (the screenshot's encoding), decoded.
mod base64_png {
    pub fn decode(s: &str) -> Vec<u8> {
        let value = |c: u8| match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            _ => panic!("not base64: {c}"),
        };
        let bytes: Vec<u8> = s.bytes().filter(|&c| c != b'=' && !c.is_ascii_whitespace()).map(value).collect();
        bytes.chunks(4).flat_map(|q| {
            let n = q.iter().enumerate().fold(0u32, |n, (i, &v)| n | u32::from(v) << (18 - 6 * i));
            let take = q.len().saturating_sub(1);
            (0..take).map(move |i| (n >> (16 - 8 * i)) as u8)
        }).collect()
    }
}

#[test]
fn the_page_submits_a_bake_shows_its_frames_and_names_a_broken_field() {
    let Some(browser) = Browser::start() else { return };
    let data = tempfile::tempdir().unwrap();
    let server = common::Server::start(data.path());
    let shots = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("viewer");
    std::fs::create_dir_all(&shots).unwrap();
    browser.goto(&format!("http://{}/", server.addr));
    assert_eq!(browser.script("return document.title"), json!("hairbake"));

    // A small animated bake through the form.
    let scene = r#"{"hair": {"groom": {"strands": 400}}, "image": {"width": 120, "height": 90}, "animation": {"deform": {"deformer": "twist", "amplitude": 1.0, "frames": 3}}}"#;
    browser.type_into("#scene-json", scene);
    browser.click("input[name=scene-kind][value=json]");
    browser.click("#submit-button");
    browser.wait_for("the bake is done", "return document.getElementById('bake-state').textContent === 'succeeded'", Duration::from_secs(120));
    assert_eq!(browser.script("return document.getElementById('progress').value"), json!(1));
    assert!(browser.script("return document.getElementById('progress-text').textContent").as_str().unwrap().starts_with("done in"));
    // The plan the service chose, with its reasons.
    assert!(browser.script("return document.querySelectorAll('#plan tbody tr').length").as_u64().unwrap() >= 1);

    // Frame 0, drawn at the scene's size.
    browser.wait_for("frame 0 is drawn", "return document.getElementById('frame-canvas').dataset.frame === '0'", Duration::from_secs(60));
    let size = browser.script("const c = document.getElementById('frame-canvas'); return [c.width, c.height]");
    assert_eq!(size, json!([120, 90]));
    assert_eq!(browser.script("return document.getElementById('frame-count').textContent"), json!("3"));
    let first = browser.script("return document.getElementById('frame-canvas').toDataURL()");
    browser.screenshot(&shots.join("viewer-frame-0.png"));

    // The slider to frame 2: another frame.
    browser.script("const s = document.getElementById('frame-slider'); s.value = '2'; s.dispatchEvent(new Event('input'))");
    browser.wait_for("frame 2 is drawn", "return document.getElementById('frame-canvas').dataset.frame === '2'", Duration::from_secs(60));
    let last = browser.script("return document.getElementById('frame-canvas').toDataURL()");
    assert_ne!(first, last, "frame 2 differs from frame 0");
    browser.screenshot(&shots.join("viewer-frame-2.png"));
    // Each frame says what it took (Server-Timing): rendered, or from the cache.
    let caption = browser.script("return document.getElementById('frame-caption').textContent");
    assert!(caption.as_str().unwrap().contains("rendered in") || caption.as_str().unwrap().contains("from the cache"), "{caption}");
    assert!(caption.as_str().unwrap().contains("shade"), "a render's stages: {caption}");
    // The whole plan: the environment half beside the occlusion half.
    browser.wait_for("the whole plan", "return document.getElementById('plan-note').textContent.includes('whole plan')", Duration::from_secs(60));
    let effects = browser.script("return [...document.querySelectorAll('#plan tbody tr td:first-child')].map(td => td.textContent)");
    for wanted in ["inner sphere (skin)", "environment prefilter", "shading normals"] {
        assert!(effects.as_array().unwrap().iter().any(|e| e == wanted), "{wanted} missing from {effects}");
    }

    // The accuracy ladder of this bake: run from the page, read as a table and a plot.
    assert!(browser.script("return document.getElementById('ladder-state').textContent").as_str().unwrap().contains("not run"));
    browser.type_into("#truth-samples", "8");
    browser.click("#ladder-quick");
    browser.click("#ladder-run");
    browser.wait_for("the ladder's table", "return document.querySelectorAll('#ladder tbody tr').length >= 5", Duration::from_secs(300));
    let rungs = browser.script("return [...document.querySelectorAll('#ladder tbody tr')].map(tr => tr.dataset.rung)");
    for wanted in ["reference-4", "default-path", "seed-planned"] {
        assert!(rungs.as_array().unwrap().iter().any(|r| r == wanted), "{wanted} missing from {rungs}");
    }
    // One mark per rung in the plot, the front's filled.
    let marks = browser.script("return document.querySelectorAll('#ladder-plot [data-rung]').length");
    assert_eq!(marks.as_u64(), Some(rungs.as_array().unwrap().len() as u64));
    assert!(browser.script("return document.getElementById('ladder-state').textContent").as_str().unwrap().contains("succeeded"));
    browser.script("document.getElementById('measure').scrollIntoView()");
    browser.screenshot(&shots.join("viewer-ladder.png"));

    // An accessibility audit of the page as it stands (every section filled): every control
    // named, every image described, every selectable row reachable by keyboard, and all text at
    // a WCAG AA contrast of 4.5:1 against the background it sits on.
    let audit = browser.script(AUDIT);
    assert_eq!(audit, json!({ "unlabelled": [], "nameless": [], "undescribed": [], "unreachable": [], "low_contrast": [] }), "accessibility audit");
    // The audit is not blind: an unlabelled field and faint text planted in the page are named.
    browser.script("const i = document.createElement('input'); i.id = 'probe-field'; const p = document.createElement('p'); p.id = 'probe-faint'; p.textContent = 'faint'; p.style.color = '#bbb'; const t = document.createElement('table'); t.id = 'probe-table'; const r = t.insertRow(); r.id = 'probe-row'; r.className = 'selectable'; r.insertCell().textContent = 'row'; const b = document.createElement('button'); b.id = 'probe-button'; const c = document.createElement('canvas'); c.id = 'probe-canvas'; document.getElementById('measure').append(i, p, t, b, c)");
    let planted = browser.script(AUDIT);
    assert_eq!(planted["unlabelled"], json!(["probe-field"]), "{planted}");
    assert_eq!(planted["nameless"], json!(["probe-button"]), "{planted}");
    assert_eq!(planted["undescribed"], json!(["probe-canvas"]), "{planted}");
    assert_eq!(planted["unreachable"], json!(["probe-row"]), "{planted}");
    assert!(planted["low_contrast"].as_array().unwrap().iter().any(|e| e.as_str().unwrap().starts_with("probe-faint: 1.")), "{planted}");
    browser.script("for (const id of ['probe-field', 'probe-faint', 'probe-table', 'probe-button', 'probe-canvas']) document.getElementById(id).remove()");

    // The farm's list has the bake and its ladder; jobs by state.
    let job = server.post_json("/v1/jobs", r#"{"bake": {"scene": "furry-torus", "strands": 300, "source": "skin"}, "first": 0, "last": 0, "width": 40, "height": 30}"#).body_json();
    server.finish_job(job["id"].as_str().unwrap());
    browser.click("#refresh");
    browser.wait_for("the bake is listed", "return document.querySelectorAll('#bakes tbody tr').length >= 3", Duration::from_secs(10));
    let kinds = browser.script("return [...document.querySelectorAll('#bakes tbody tr td:nth-child(2)')].map(td => td.textContent)");
    assert!(kinds.as_array().unwrap().iter().any(|k| k == "ladder"), "{kinds}");
    browser.wait_for("the job is listed", "return document.querySelectorAll('#jobs tbody tr').length === 1", Duration::from_secs(10));
    browser.script("const f = document.getElementById('job-filter'); f.value = 'queued'; f.dispatchEvent(new Event('change'))");
    browser.wait_for("no queued job", "return document.querySelectorAll('#jobs tbody tr').length === 0", Duration::from_secs(10));
    browser.script("const f = document.getElementById('job-filter'); f.value = 'succeeded'; f.dispatchEvent(new Event('change'))");
    browser.wait_for("the succeeded job", "return document.querySelectorAll('#jobs tbody tr').length === 1", Duration::from_secs(10));
    browser.script("document.getElementById('farm').scrollIntoView()");
    browser.screenshot(&shots.join("viewer-farm.png"));

    // A broken scene, refused by the page's schema check before it is sent: the field named.
    browser.type_into("#scene-json", r#"{"occlusion": {"rho": "dense"}}"#);
    browser.click("#submit-button");
    let named = browser.wait_for("the schema error", "return document.getElementById('errors').innerText", Duration::from_secs(10));
    assert!(named.as_str().unwrap().contains("scene.occlusion.rho"), "{named}");
    assert!(named.as_str().unwrap().contains("not sent"), "{named}");
    // One the schema allows and the server refuses: its problem document, field by field.
    browser.type_into("#scene-json", r#"{"occlusion": {"inner_radius": 2.0}}"#);
    browser.click("#submit-button");
    let named = browser.wait_for("the server's error", "const e = document.getElementById('errors').innerText; return e.includes('refused') && e", Duration::from_secs(10));
    assert!(named.as_str().unwrap().contains("occlusion.inner_radius"), "{named}");
    assert_eq!(browser.script("return document.querySelector('#errors li').dataset.field"), json!("occlusion.inner_radius"));
    browser.screenshot(&shots.join("viewer-error.png"));
    eprintln!("viewer: screenshots in {}", shots.display());
    drop(browser);
    server.stop();
}

/// The accessibility audit run in the page (see the test): lists of what fails each check.
const AUDIT: &str = r#"
const name = (e) => e.id || e.getAttribute('name') || e.tagName.toLowerCase();
const visible = (e) => e.getClientRects().length > 0;
const unlabelled = [...document.querySelectorAll('input, select, textarea')]
  .filter((e) => e.type !== 'hidden' && !(e.labels && e.labels.length) && !e.getAttribute('aria-label') && !e.getAttribute('aria-labelledby'))
  .map(name);
const nameless = [...document.querySelectorAll('button')].filter((b) => !b.textContent.trim() && !b.getAttribute('aria-label')).map(name);
const undescribed = [...document.querySelectorAll('img, canvas, svg[role=img]')]
  .filter((e) => !(e.getAttribute('alt') || e.getAttribute('aria-label') || e.getAttribute('aria-labelledby')))
  .map(name);
const unreachable = [...document.querySelectorAll('tr.selectable')].filter((tr) => tr.tabIndex < 0 || tr.getAttribute('role') !== 'button').map(name);
const rgb = (c) => (c.match(/[\d.]+/g) || []).map(Number);
const luminance = ([r, g, b]) => {
  const f = (v) => { v /= 255; return v <= 0.03928 ? v / 12.92 : Math.pow((v + 0.055) / 1.055, 2.4); };
  return 0.2126 * f(r) + 0.7152 * f(g) + 0.0722 * f(b);
};
const background = (e) => {
  for (; e; e = e.parentElement) {
    const c = rgb(getComputedStyle(e).backgroundColor);
    if (c.length === 3 || (c.length === 4 && c[3] > 0.5)) return c.slice(0, 3);
  }
  return [255, 255, 255];
};
const low_contrast = [];
for (const e of document.querySelectorAll('body *')) {
  if (!visible(e) || e.closest('svg') || ['SCRIPT', 'STYLE', 'CANVAS', 'IMG'].includes(e.tagName)) continue;
  const own = [...e.childNodes].some((n) => n.nodeType === 3 && n.textContent.trim());
  const field = ['INPUT', 'SELECT', 'TEXTAREA', 'BUTTON'].includes(e.tagName);
  if (!own && !field) continue;
  const fg = rgb(getComputedStyle(e).color).slice(0, 3), bg = background(e);
  const [a, b] = [luminance(fg), luminance(bg)].sort((x, y) => y - x);
  const ratio = (a + 0.05) / (b + 0.05);
  if (ratio < 4.5 && !(e.disabled)) low_contrast.push(`${name(e)}: ${ratio.toFixed(2)}`);
}
return { unlabelled, nameless, undescribed, unreachable, low_contrast };
"#;
