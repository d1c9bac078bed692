//! The HTTP routes of the bake service, versioned under `/v1`, JSON in and out; every error is an
//! RFC 9457 `application/problem+json` document naming what was wrong.
//!
//! - `POST /v1/bakes` `{"scene": <scene object> | "<built-in name>", "strands"?, "rays"?, "source"?}`
//!   -> 202 with `Location` (200 if that exact bake is already done);
//! - `GET /v1/bakes/{id}` -> `{"id", "state", "progress", "error", "seconds"}`;
//! - `DELETE /v1/bakes/{id}` -> cancels a queued or running bake;
//! - `GET /v1/bakes/{id}/frames/{n}?format=png|exr&width=&height=` -> a shaded frame rendered from
//!   the stored bake (rotation and shading, no ray tracing), cached, with `ETag`;
//! - `GET /healthz`, `GET /readyz`.

use super::store::{FrameState, State, StoreError, frame_key};
use super::{BakeJob, Shared};
use crate::bake::Source;
use crate::pipeline::{Planning, Session};
use crate::scene::desc::SceneDesc;
use axum::Router;
use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, Path, Query, State as AxState};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use serde::Deserialize;
use std::sync::Arc;
use std::sync::atomic::Ordering;

/// The OpenAPI document of these routes (`proto/openapi.yaml`).
pub const OPENAPI: &str = include_str!("../../proto/openapi.yaml");

/// Every route and its methods, as `app` registers them; a test checks `OPENAPI` lists the same.
pub const ROUTES: &[(&str, &[&str])] = &[
    ("/healthz", &["get"]),
    ("/readyz", &["get"]),
    ("/metrics", &["get"]),
    ("/openapi.yaml", &["get"]),
    ("/", &["get"]),
    ("/viewer.js", &["get"]),
    ("/viewer.css", &["get"]),
    ("/scene.schema.json", &["get"]),
    ("/v1/bakes", &["get", "post"]),
    ("/v1/bakes/{id}", &["get", "delete"]),
    ("/v1/bakes/{id}/events", &["get"]),
    ("/v1/bakes/{id}/frames/{n}", &["get"]),
    ("/v1/bakes/{id}/plan", &["get"]),
    ("/v1/bakes/{id}/ladder", &["get", "post"]),
    ("/v1/jobs", &["get", "post"]),
    ("/v1/jobs/{id}", &["get"]),
];

/// The routes of a worker alone (`hairbake worker --metrics-addr`): its health and its metrics
/// (its leases among them).
pub fn worker_app(shared: Arc<Shared>) -> Router {
    Router::new().route("/healthz", get(|| async { "ok\n" })).route("/metrics", get(metrics)).with_state(shared)
}

/// The router, testable without a socket.
pub fn app(shared: Arc<Shared>) -> Router {
    let limit = shared.config.max_body;
    let body = (shared.config.limits.body_timeout, limit);
    Router::new()
        .route("/healthz", get(|| async { "ok\n" }))
        .route("/openapi.yaml", get(|| async { ([(header::CONTENT_TYPE, "application/yaml")], OPENAPI) }))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/", get(viewer_page))
        .route("/viewer.js", get(|| async { super::viewer::asset(super::viewer::SCRIPT, "text/javascript; charset=utf-8") }))
        .route("/viewer.css", get(|| async { super::viewer::asset(super::viewer::STYLE, "text/css; charset=utf-8") }))
        .route("/scene.schema.json", get(|| async { super::viewer::asset(super::viewer::SCHEMA, "application/schema+json") }))
        .route("/v1/bakes", get(list_bakes).post(submit))
        .route("/v1/bakes/{id}", get(status).delete(cancel))
        .route("/v1/bakes/{id}/events", get(events))
        .route("/v1/bakes/{id}/frames/{n}", get(frame))
        .route("/v1/bakes/{id}/plan", get(full_plan))
        .route("/v1/bakes/{id}/ladder", get(ladder_status).post(submit_ladder))
        .route("/v1/jobs", get(list_jobs).post(submit_job))
        .route("/v1/jobs/{id}", get(job_status))
        .fallback(|| async { problem(StatusCode::NOT_FOUND, "not found", "no such route".into()) })
        .layer(DefaultBodyLimit::max(limit))
        .layer(axum::middleware::from_fn_with_state(body, super::listen::read_body))
        .layer(axum::middleware::from_fn(json_bodies))
        .layer(axum::middleware::from_fn_with_state(shared.clone(), authenticate))
        .layer(axum::middleware::from_fn_with_state(shared.clone(), loopback_hosts))
        .layer(axum::middleware::from_fn(problem_documents))
        .layer(axum::middleware::from_fn_with_state(shared.clone(), observe))
        .with_state(shared)
}

/// Every error answer as an RFC 9457 problem document, whoever made it: the router's bare 405
/// gets the `Allow` header RFC 9110 asks for (naming the methods `ROUTES` lists for the path),
/// and extractor rejections (a path segment that is not valid, a body over the limit) their text
/// as the detail. A URI longer than `MAX_URI` is refused here with 414.
async fn problem_documents(request: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let (method, path) = (request.method().clone(), request.uri().path().to_string());
    let uri_len = request.uri().to_string().len();
    if uri_len > MAX_URI {
        return problem(StatusCode::URI_TOO_LONG, "URI too long", format!("the request URI is {uri_len} bytes; at most {MAX_URI}"));
    }
    let response = next.run(request).await;
    let status = response.status();
    let is_problem = response.headers().get(header::CONTENT_TYPE).is_some_and(|v| v.as_bytes().starts_with(b"application/problem+json"));
    if !(status.is_client_error() || status.is_server_error()) || is_problem {
        return response;
    }
    let title = status.canonical_reason().unwrap_or("error").to_ascii_lowercase();
    if status == StatusCode::METHOD_NOT_ALLOWED {
        let allowed = allowed_methods(&path).join(", ");
        let mut r = problem(status, &title, format!("{method} {path}: this route allows {allowed}"));
        if let Ok(v) = HeaderValue::from_str(&allowed) {
            r.headers_mut().insert(header::ALLOW, v);
        }
        return r;
    }
    let retry_after = response.headers().get(header::RETRY_AFTER).cloned();
    let text = axum::body::to_bytes(response.into_body(), 4096).await.map(|b| String::from_utf8_lossy(&b).trim().to_string()).unwrap_or_default();
    let mut r = problem(status, &title, if text.is_empty() { format!("{method} {path}: {title}") } else { text });
    if let Some(v) = retry_after {
        r.headers_mut().insert(header::RETRY_AFTER, v);
    }
    r
}

/// Counts every answer by route and status, and its latency (to the response head; an event
/// stream's is its start) in `Metrics::requests`.
async fn observe(AxState(s): AxState<Arc<Shared>>, request: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let (route, method) = (route_of(request.uri().path()), request.method().to_string());
    let started = std::time::Instant::now();
    let response = next.run(request).await;
    let seconds = started.elapsed().as_secs_f64();
    s.metrics.requests.lock().unwrap_or_else(|e| e.into_inner()).record(route, &method, response.status().as_u16(), seconds);
    response
}

/// The `ROUTES` pattern `path` matches (a `{name}` segment matches any one segment), or `other`.
fn route_of(path: &str) -> &'static str {
    let segments: Vec<&str> = path.split('/').collect();
    ROUTES
        .iter()
        .map(|(pattern, _)| *pattern)
        .find(|pattern| {
            let p: Vec<&str> = pattern.split('/').collect();
            p.len() == segments.len() && p.iter().zip(&segments).all(|(a, b)| a.starts_with('{') || a == b)
        })
        .unwrap_or("other")
}

/// The longest request URI served, bytes.
pub const MAX_URI: usize = 8192;

/// The methods `ROUTES` lists for `path` (a `{name}` segment matches any one segment), upper case.
fn allowed_methods(path: &str) -> Vec<String> {
    let route = route_of(path);
    ROUTES.iter().filter(|(pattern, _)| *pattern == route).flat_map(|(_, methods)| methods.iter().map(|m| m.to_ascii_uppercase())).collect()
}

/// A POST to a route that takes one must say its body is JSON (`application/json`, or a
/// `+json` type): 415 otherwise. Browsers send `text/plain` forms cross-site without asking, but
/// never `application/json` without a CORS preflight this server does not grant.
async fn json_bodies(request: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let takes_body = request.method() == axum::http::Method::POST && allowed_methods(request.uri().path()).iter().any(|m| m == "POST");
    if takes_body {
        let given = request.headers().get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("");
        let essence = given.split(';').next().unwrap_or("").trim().to_ascii_lowercase();
        if essence != "application/json" && !(essence.starts_with("application/") && essence.ends_with("+json")) {
            let shown = if given.is_empty() { "none".to_string() } else { format!("{given:?}") };
            let mut r = problem(StatusCode::UNSUPPORTED_MEDIA_TYPE, "unsupported media type", format!("the body must be application/json (Content-Type was {shown})"));
            r.headers_mut().insert("accept-post", HeaderValue::from_static("application/json"));
            return r;
        }
    }
    next.run(request).await
}

/// Without a token, the server answers only requests addressed to a loopback name
/// (`localhost`, `*.localhost`, a loopback address, any port): a web page whose own name was made
/// to resolve to 127.0.0.1 (DNS rebinding) gets 421 instead of a tokenless server. With a token,
/// the token is the guard and any Host is served (behind a proxy, for one).
async fn loopback_hosts(AxState(s): AxState<Arc<Shared>>, request: axum::extract::Request, next: axum::middleware::Next) -> Response {
    if s.config.token.is_none() {
        if let Some(host) = request.headers().get(header::HOST) {
            let text = host.to_str().unwrap_or("");
            if !is_loopback_host(text) {
                return problem(
                    StatusCode::MISDIRECTED_REQUEST,
                    "misdirected request",
                    format!("Host {text:?} is not a loopback name: without a token this server answers only localhost and loopback addresses"),
                );
            }
        }
    }
    next.run(request).await
}

/// Whether a Host header value (name or address, optional port) names this machine's loopback.
fn is_loopback_host(host: &str) -> bool {
    let name = if let Some(rest) = host.strip_prefix('[') {
        match rest.split_once(']') {
            Some((inside, port)) if port.is_empty() || port.strip_prefix(':').is_some_and(|p| p.bytes().all(|b| b.is_ascii_digit())) => inside,
            _ => return false,
        }
    } else {
        match host.rsplit_once(':') {
            Some((name, port)) if port.bytes().all(|b| b.is_ascii_digit()) => name,
            Some(_) => return false,
            None => host,
        }
    };
    let name = name.trim_end_matches('.').to_ascii_lowercase();
    name == "localhost" || name.ends_with(".localhost") || name.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// Whether `headers` carry the configured token (true when none is configured).
fn authorized(s: &Shared, headers: &HeaderMap) -> bool {
    let Some(token) = &s.config.token else { return true };
    let given = headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()).and_then(bearer_token);
    given.is_some_and(|g| constant_time_eq(g.as_bytes(), token.as_bytes()))
}

/// The 401 of a request without the token.
fn unauthorized(detail: &str) -> Response {
    let mut r = problem(StatusCode::UNAUTHORIZED, "unauthorized", detail.into());
    r.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
    r
}

/// Equality of two byte strings in time that depends only on their lengths.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The token of an `Authorization` value: the scheme `Bearer` in any case (RFC 9110 11.1:
/// schemes are case-insensitive), one or more spaces, the token.
fn bearer_token(value: &str) -> Option<&str> {
    let (scheme, token) = value.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim_start_matches(' ')).filter(|t| !t.is_empty())
}

/// With a token configured, every request that changes something must carry
/// `Authorization: Bearer <token>`; reads stay open.
async fn authenticate(
    AxState(s): AxState<Arc<Shared>>,
    request: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let mutating = !matches!(*request.method(), axum::http::Method::GET | axum::http::Method::HEAD);
    if mutating && !authorized(&s, request.headers()) {
        return unauthorized("this request needs a valid bearer token");
    }
    next.run(request).await
}

/// An RFC 9457 problem document.
pub fn problem(status: StatusCode, title: &str, detail: String) -> Response {
    let body = serde_json::json!({ "type": "about:blank", "title": title, "status": status.as_u16(), "detail": detail });
    (status, [(header::CONTENT_TYPE, "application/problem+json")], body.to_string()).into_response()
}

/// Runs a handler's body on the blocking pool: the bodies talk to SQLite and the file store,
/// which must not stall the async workers.
async fn off_runtime(f: impl FnOnce() -> Response + Send + 'static) -> Response {
    tokio::task::spawn_blocking(f).await.unwrap_or_else(internal)
}

fn internal(e: impl std::fmt::Display) -> Response {
    problem(StatusCode::INTERNAL_SERVER_ERROR, "internal error", e.to_string())
}

/// 503 with `Retry-After: 1`: a bound on costly work is reached; the request can be repeated.
fn busy(detail: &str) -> Response {
    let mut r = problem(StatusCode::SERVICE_UNAVAILABLE, "busy", format!("{detail}: retry shortly"));
    r.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
    r
}

/// A store failure: 507 with `Retry-After` when the disk is full (it passes once space is freed;
/// nothing was recorded), 503 with `Retry-After` when the shared store is out of reach for now,
/// otherwise 500.
fn store_failure(e: StoreError) -> Response {
    if e.transient() && !e.storage_full() {
        let mut r = problem(StatusCode::SERVICE_UNAVAILABLE, "store unavailable", format!("the shared store is out of reach: {e}; retry shortly"));
        r.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from_static("5"));
        return r;
    }
    if !e.storage_full() {
        return internal(e);
    }
    let mut r = problem(StatusCode::INSUFFICIENT_STORAGE, "insufficient storage", "the server's disk is full: nothing was recorded; retry once space is freed".into());
    r.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from_static("30"));
    r
}

/// Prometheus text exposition of the service's counters.
async fn metrics(AxState(s): AxState<Arc<Shared>>) -> Response {
    off_runtime(move || {
        let m = &s.metrics;
        let mut out = String::new();
        out.push_str("# HELP hairbake_bakes Bakes by state.\n# TYPE hairbake_bakes gauge\n");
        for (state, n) in s.store.counts().unwrap_or_default() {
            out.push_str(&format!("hairbake_bakes{{state=\"{state}\"}} {n}\n"));
        }
        let load = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
        out.push_str(&format!(
            "# HELP hairbake_queue_depth Bakes waiting.\n# TYPE hairbake_queue_depth gauge\nhairbake_queue_depth {}\n\
             # HELP hairbake_frame_cache_total Frame requests by cache outcome.\n# TYPE hairbake_frame_cache_total counter\n\
             hairbake_frame_cache_total{{outcome=\"hit\"}} {}\nhairbake_frame_cache_total{{outcome=\"miss\"}} {}\n\
             # HELP hairbake_plan_cache_total Sessions planned by where their environment plan came from.\n# TYPE hairbake_plan_cache_total counter\n\
             hairbake_plan_cache_total{{outcome=\"hit\"}} {}\nhairbake_plan_cache_total{{outcome=\"miss\"}} {}\n\
             # HELP hairbake_bake_seconds Time spent baking.\n# TYPE hairbake_bake_seconds summary\n\
             hairbake_bake_seconds_sum {}\nhairbake_bake_seconds_count {}\n\
             # HELP hairbake_frame_seconds Time spent rendering frames (cache misses).\n# TYPE hairbake_frame_seconds summary\n\
             hairbake_frame_seconds_sum {}\nhairbake_frame_seconds_count {}\n\
             # HELP hairbake_stored_bytes Bytes of bakes and frames on disk.\n# TYPE hairbake_stored_bytes gauge\nhairbake_stored_bytes {}\n\
             # HELP hairbake_job_worker_looks_total Times the job worker looked for work (once per change).\n# TYPE hairbake_job_worker_looks_total counter\nhairbake_job_worker_looks_total {}\n",
            s.queue_depth(),
            load(&m.frame_cache_hits),
            load(&m.frame_cache_misses),
            load(&m.plan_cache_hits),
            load(&m.plan_cache_misses),
            load(&m.bake_micros) as f64 / 1e6,
            load(&m.bakes_timed),
            load(&m.frame_micros) as f64 / 1e6,
            load(&m.frames_timed),
            s.store.bytes_stored(),
            load(&m.job_worker_looks)
        ));
        let (bakes, frames) = s.store.leases(&s.owner).unwrap_or_default();
        out.push_str(&format!(
            "# HELP hairbake_leases Work this process holds under a lease, by kind.\n# TYPE hairbake_leases gauge\n\
             hairbake_leases{{kind=\"bake\"}} {bakes}\nhairbake_leases{{kind=\"frame\"}} {frames}\n"
        ));
        out.push_str("# HELP hairbake_job_frames Job frames by state.\n# TYPE hairbake_job_frames gauge\n");
        for (state, n) in s.store.job_frame_counts().unwrap_or_default() {
            out.push_str(&format!("hairbake_job_frames{{state=\"{state}\"}} {n}\n"));
        }
        out.push_str(&format!(
            "# HELP hairbake_event_streams Event streams open.\n# TYPE hairbake_event_streams gauge\nhairbake_event_streams {}\n\
             # HELP hairbake_warm_session_bytes Bytes of the sessions kept warm for their next frames.\n# TYPE hairbake_warm_session_bytes gauge\nhairbake_warm_session_bytes {}\n\
             # HELP hairbake_hot_frame_bytes Bytes of the frames answered lately kept in memory.\n# TYPE hairbake_hot_frame_bytes gauge\nhairbake_hot_frame_bytes {}\n\
             # HELP hairbake_frame_store_failures_total Rendered frames served but not cached (a full disk).\n# TYPE hairbake_frame_store_failures_total counter\nhairbake_frame_store_failures_total {}\n\
             # HELP hairbake_state_write_retries_total State writes that failed and were retried.\n# TYPE hairbake_state_write_retries_total counter\nhairbake_state_write_retries_total {}\n",
            s.streams.load(Ordering::Relaxed),
            s.warm_bytes(),
            s.hot_bytes(),
            load(&m.frame_store_failures),
            load(&m.state_write_retries)
        ));
        out.push_str(&format!(
            "# HELP hairbake_collected_total History forgotten after the retention time.\n# TYPE hairbake_collected_total counter\n\
             hairbake_collected_total{{what=\"jobs\"}} {}\nhairbake_collected_total{{what=\"idempotency_keys\"}} {}\nhairbake_collected_total{{what=\"bakes\"}} {}\n",
            load(&m.collected_jobs),
            load(&m.collected_keys),
            load(&m.collected_bakes)
        ));
        let requests = m.requests.lock().unwrap_or_else(|e| e.into_inner());
        out.push_str("# HELP hairbake_requests_total Answered requests by route and status.\n# TYPE hairbake_requests_total counter\n");
        for ((route, method, status), n) in &requests.by_status {
            out.push_str(&format!("hairbake_requests_total{{route=\"{route}\",method=\"{method}\",status=\"{status}\"}} {n}\n"));
        }
        out.push_str("# HELP hairbake_request_seconds Time to the response head by route.\n# TYPE hairbake_request_seconds histogram\n");
        for (route, (buckets, sum)) in &requests.latency {
            let mut cumulative = 0;
            for (i, n) in buckets.iter().enumerate() {
                cumulative += n;
                let le = super::LATENCY_BUCKETS.get(i).map_or("+Inf".to_string(), |b| b.to_string());
                out.push_str(&format!("hairbake_request_seconds_bucket{{route=\"{route}\",le=\"{le}\"}} {cumulative}\n"));
            }
            out.push_str(&format!("hairbake_request_seconds_sum{{route=\"{route}\"}} {sum}\nhairbake_request_seconds_count{{route=\"{route}\"}} {cumulative}\n"));
        }
        ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], out).into_response()
    })
    .await
}

/// Ready when the database answers and the store takes a write (a probe file written atomically
/// and removed): a full disk is not ready, and is ready again once space is freed.
async fn readyz(AxState(s): AxState<Arc<Shared>>) -> Response {
    off_runtime(move || {
        if let Err(e) = s.store.get("") {
            return problem(StatusCode::SERVICE_UNAVAILABLE, "not ready", e.to_string());
        }
        if let Err(e) = s.store.probe_shared() {
            // (Checked at most every 10 s: probes come often, and each is a write and a read.)
            return problem(StatusCode::SERVICE_UNAVAILABLE, "not ready", format!("the shared store is out of reach: {e}"));
        }
        let probe = s.config.data.join(".readyz");
        let written = crate::fsutil::write_atomic(&probe, b"ready\n");
        let _ = std::fs::remove_file(&probe);
        match written {
            Ok(()) => "ready\n".into_response(),
            Err(e) if e.storage_full => problem(StatusCode::SERVICE_UNAVAILABLE, "not ready", "the store cannot take a write: its disk is full".into()),
            Err(e) => problem(StatusCode::SERVICE_UNAVAILABLE, "not ready", format!("the store cannot take a write: {e}")),
        }
    })
    .await
}

#[cfg(test)]
mod tests {
    /// Paths and their methods as the OpenAPI document lists them (a two-level indentation
    /// reader: the document is ours and keeps that layout).
    fn documented() -> Vec<(String, Vec<String>)> {
        let mut out: Vec<(String, Vec<String>)> = Vec::new();
        let mut in_paths = false;
        for line in super::OPENAPI.lines() {
            if line == "paths:" {
                in_paths = true;
                continue;
            }
            if in_paths && !line.starts_with(' ') {
                break;
            }
            if let Some(path) = line.strip_prefix("  /").and_then(|l| l.strip_suffix(':')) {
                out.push((format!("/{path}"), Vec::new()));
            } else if let Some(method) = line.strip_prefix("    ").and_then(|l| l.strip_suffix(':')) {
                if ["get", "post", "put", "delete", "patch"].contains(&method) {
                    out.last_mut().unwrap().1.push(method.to_string());
                }
            }
        }
        out
    }

    #[test]
    fn a_full_disk_is_507_with_retry_after_and_other_store_failures_500() {
        let full = super::StoreError::Write(crate::fsutil::WriteError { message: "No space left on device".into(), storage_full: true });
        let r = super::store_failure(full);
        assert_eq!(r.status(), super::StatusCode::INSUFFICIENT_STORAGE);
        assert_eq!(r.headers().get(super::header::RETRY_AFTER).unwrap(), "30");
        let sql_full = super::StoreError::Sql(rusqlite::Error::SqliteFailure(rusqlite::ffi::Error::new(rusqlite::ffi::SQLITE_FULL), None));
        assert_eq!(super::store_failure(sql_full).status(), super::StatusCode::INSUFFICIENT_STORAGE);
        let other = super::StoreError::Vanished("x".into());
        assert_eq!(super::store_failure(other).status(), super::StatusCode::INTERNAL_SERVER_ERROR);
    }

    #[test]
    fn loopback_host_names() {
        for h in ["localhost", "localhost:1", "127.0.0.1", "[::1]", "[::1]:8080", "a.localhost.", "127.255.0.1:2"] {
            assert!(super::is_loopback_host(h), "{h}");
        }
        for h in ["", "[::1", "[::1]x", "::1", "example.com", "localhost:8o", "0.0.0.0", "[::2]:1"] {
            assert!(!super::is_loopback_host(h), "{h}");
        }
    }

    #[test]
    fn constant_time_comparison_is_equality() {
        assert!(super::constant_time_eq(b"secret", b"secret"));
        assert!(!super::constant_time_eq(b"secret", b"secreT"));
        assert!(!super::constant_time_eq(b"secret", b"secret!"));
        assert!(super::constant_time_eq(b"", b""));
    }

    #[test]
    fn routes_and_the_openapi_document_agree() {
        let doc = documented();
        let routes: Vec<(String, Vec<String>)> =
            super::ROUTES.iter().map(|(p, m)| (p.to_string(), m.iter().map(|s| s.to_string()).collect())).collect();
        assert_eq!(doc, routes);
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct BakeRequest {
    /// A built-in scene's name or a scene object, told apart by hand (an untagged enum would
    /// lose the field path of an error inside the scene).
    scene: serde_json::Value,
    strands: Option<u32>,
    rays: Option<u32>,
    source: Option<String>,
}

/// Parses and normalises a bake request; errors are (status, detail).
fn normalise(body: &[u8], shared: &Shared) -> Result<BakeJob, (StatusCode, String)> {
    normalise_with(body, &shared.config, Some(&shared.store))
}

/// `normalise` on a configuration alone, for the fuzzer (`fuzz/`): without a store, file
/// references are refused as if `--files` were not set.
pub fn normalise_request(body: &[u8], config: &super::Config) -> Result<BakeJob, (StatusCode, String)> {
    normalise_with(body, &super::Config { files: None, ..config.clone() }, None)
}

fn normalise_with(body: &[u8], c: &super::Config, store: Option<&super::store::Store>) -> Result<BakeJob, (StatusCode, String)> {
    let value: serde_json::Value =
        serde_json::from_slice(body).map_err(|e| (StatusCode::BAD_REQUEST, format!("malformed JSON: {e}")))?;
    let req: BakeRequest = serde_path_to_error::deserialize(value).map_err(|e| {
        let path = e.path().to_string();
        (StatusCode::UNPROCESSABLE_ENTITY, format!("{path}: {}", e.into_inner()))
    })?;
    let unprocessable = |m: String| (StatusCode::UNPROCESSABLE_ENTITY, m);
    let mut scene = match req.scene {
        serde_json::Value::String(name) if name == crate::scene::DEFAULT_SCENE => SceneDesc::default(),
        serde_json::Value::String(name) => return Err(unprocessable(format!("scene: unknown built-in scene {name:?} (try \"furry-torus\")"))),
        value @ serde_json::Value::Object(_) => serde_path_to_error::deserialize::<_, SceneDesc>(value).map_err(|e| {
            let path = e.path().to_string();
            let at = if path == "." { "scene".to_string() } else { format!("scene.{path}") };
            unprocessable(format!("{at}: {}", e.into_inner()))
        })?,
        _ => return Err(unprocessable("scene: must be a built-in scene's name (\"furry-torus\") or a scene object".into())),
    };
    use crate::scene::desc::HairDesc;
    match (&mut scene.hair, req.strands) {
        (HairDesc::Groom(g), Some(n)) => g.strands = n,
        (HairDesc::File(_) | HairDesc::Xgen(_) | HairDesc::Usd(_), Some(_)) => return Err(unprocessable("strands: overrides a groom; this scene's hair is a file".into())),
        _ => {}
    }
    if let HairDesc::Groom(g) = &scene.hair {
        if g.strands > c.max_strands {
            return Err(unprocessable(format!("strands: at most {} on this server, got {}", c.max_strands, g.strands)));
        }
        let cps = u64::from(g.strands) * u64::from(g.cps_per_strand);
        if cps > c.max_control_points {
            return Err(unprocessable(format!("hair.groom: strands x cps_per_strand at most {} on this server, got {cps}", c.max_control_points)));
        }
    }
    let (w, h) = (scene.image.width, scene.image.height);
    if w > c.max_frame_side || h > c.max_frame_side {
        return Err(unprocessable(format!("image: width and height at most {} on this server, got {w}x{h}", c.max_frame_side)));
    }
    crate::scene::validate(&scene).map_err(|errors| {
        unprocessable(errors.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("; "))
    })?;
    // Every file reference is confined to the configured directory, read once, copied into the
    // store by content and replaced by the copy's path (relative to the store); the files'
    // hashes join the bake's id. A file named again (an OBJ sequence repeating a frame) is read
    // once per request.
    let mut inputs = Vec::new();
    let mut seen: std::collections::HashMap<String, (String, String)> = std::collections::HashMap::new();
    for (field, path) in file_refs(&mut scene) {
        let Some(root) = &c.files else {
            return Err(unprocessable(format!(
                "{field}: file references are not accepted by this server (it was started without --files DIR; use built-in skin, groom, sky and deformers)"
            )));
        };
        let (stored, hash) = match seen.get(path.as_str()) {
            Some(known) => known.clone(),
            None => {
                let (bytes, hash) = confine(root, path, c.max_file_bytes).map_err(|e| unprocessable(format!("{field}: {e}")))?;
                let ext = std::path::Path::new(path.as_str()).extension().and_then(|e| e.to_str()).filter(|e| e.bytes().all(|b| b.is_ascii_alphanumeric())).unwrap_or("");
                let Some(store) = store else {
                    return Err(unprocessable(format!("{field}: file references are not accepted here")));
                };
                let stored = store.put_input(&hash, &ext.to_ascii_lowercase(), &bytes).map_err(|e| {
                    let status = if e.storage_full() {
                        StatusCode::INSUFFICIENT_STORAGE
                    } else if e.transient() {
                        StatusCode::SERVICE_UNAVAILABLE
                    } else {
                        StatusCode::INTERNAL_SERVER_ERROR
                    };
                    (status, format!("{field}: keeping a copy of the file: {e}"))
                })?;
                seen.insert(path.clone(), (stored.clone(), hash.clone()));
                (stored, hash)
            }
        };
        *path = stored;
        inputs.push(hash);
    }
    let rays = req.rays.unwrap_or(64);
    if !(1..=4096).contains(&rays) {
        return Err(unprocessable(format!("rays: must be in [1, 4096], got {rays}")));
    }
    let source = req.source.unwrap_or_else(|| "auto".into());
    let Some(source) = Source::parse(&source) else {
        return Err(unprocessable(format!("source: must be auto, skin or raytrace, got {source:?}")));
    };
    Ok(BakeJob { scene, rays, source, inputs, code: super::CODE.to_string(), measure: None })
}

/// The file references of a scene, with the field each sits in.
pub(crate) fn file_refs(scene: &mut SceneDesc) -> Vec<(String, &mut String)> {
    use crate::scene::desc::{AnimationDesc, EnvironmentDesc, HairDesc, SkinDesc};
    let mut out = Vec::new();
    match &mut scene.skin {
        SkinDesc::Obj(f) => out.push(("skin.obj.path".to_string(), &mut f.path)),
        SkinDesc::Usd(u) => out.push(("skin.usd.path".to_string(), &mut u.path)),
        SkinDesc::Torus(_) => {}
    }
    match &mut scene.hair {
        HairDesc::File(f) => out.push(("hair.file.path".to_string(), &mut f.path)),
        HairDesc::Xgen(x) => out.push(("hair.xgen.path".to_string(), &mut x.path)),
        HairDesc::Usd(u) => out.push(("hair.usd.path".to_string(), &mut u.path)),
        HairDesc::Groom(_) => {}
    }
    if let EnvironmentDesc::File(f) = &mut scene.environment {
        out.push(("environment.file.path".to_string(), &mut f.path));
    }
    if let Some(AnimationDesc::ObjSequence(q)) = &mut scene.animation {
        for (i, p) in q.paths.iter_mut().enumerate() {
            out.push((format!("animation.obj_sequence.paths[{i}]"), p));
        }
    }
    out
}

/// Reads `path` inside `root` (relative paths start there): without `..`, its canonical path
/// (symlinks followed) must be a regular file inside `root`'s, of at most `max_bytes`. Returns
/// its bytes and their blake3. One refusal for every path that is not such a file (absolute,
/// missing, leading out, not regular), so that answers never tell what exists outside `root`.
pub(crate) fn confine(root: &std::path::Path, path: &str, max_bytes: u64) -> Result<(Vec<u8>, String), String> {
    use std::io::Read;
    use std::path::{Component, Path};
    let given = Path::new(path);
    if given.components().any(|c| c == Component::ParentDir) {
        return Err(format!("{path:?} must not contain \"..\""));
    }
    let root = root.canonicalize().map_err(|_| "the server's files directory is unavailable".to_string())?;
    let not_inside = || format!("{path:?} is not a file inside the server's files directory");
    let canonical = root.join(given).canonicalize().map_err(|_| not_inside())?;
    let meta = std::fs::metadata(&canonical).map_err(|_| not_inside())?;
    if !canonical.starts_with(&root) || !meta.is_file() {
        return Err(not_inside());
    }
    if meta.len() > max_bytes {
        return Err(format!("{path:?} is {} bytes; at most {max_bytes} on this server", meta.len()));
    }
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    std::fs::File::open(&canonical)
        .and_then(|f| f.take(max_bytes + 1).read_to_end(&mut bytes))
        .map_err(|e| format!("{path:?}: {}", e.kind()))?;
    if bytes.len() as u64 > max_bytes {
        return Err(format!("{path:?} grew past {max_bytes} bytes while it was read"));
    }
    let hash = blake3::hash(&bytes).to_hex().to_string();
    Ok((bytes, hash))
}

fn bake_json(r: &super::store::Record, shared: &Shared) -> serde_json::Value {
    // The occlusion plan the bake followed, recorded when it ran.
    let plan = r.plan.as_deref().and_then(|p| serde_json::from_str::<serde_json::Value>(p).ok());
    let fraction = |done: u64, total: u64| if total == 0 { 0.0 } else { done as f64 / total as f64 };
    let progress = match r.state {
        State::Succeeded => 1.0,
        // Live where this process runs it; else as its worker last renewed its lease.
        State::Running => shared.progress(&r.id).map_or(fraction(r.done, r.total), |p| fraction(p.done.load(Ordering::Relaxed), p.total.load(Ordering::Relaxed))),
        _ => 0.0,
    };
    let job = serde_json::from_str::<BakeJob>(&r.request).ok();
    let frames = job.as_ref().map_or(1, shot_frames);
    let mut v = serde_json::json!({ "id": r.id, "state": r.state.as_str(), "progress": progress, "error": r.error, "seconds": r.seconds, "plan": plan, "frames": frames });
    if let Some(m) = job.and_then(|j| j.measure) {
        // An accuracy ladder: no frames of its own; its result is at the bake's ladder route.
        v["kind"] = "ladder".into();
        v["frames"] = 0.into();
        v["ladder"] = format!("/v1/bakes/{}/ladder?truth_samples={}&quick={}", m.of, m.truth_samples, m.quick).into();
    } else {
        v["kind"] = "bake".into();
    }
    v
}

/// A ladder's result as the service stores and answers it: per rung its method, time (with the
/// frame's share), speed-up against the reference, whether it is on the error-against-time
/// Pareto front, and its error over the hair pixels (relative RMSE, mean, PSNR, worst 1 %) and
/// the skin's relative mean; the reference's own time and noise, and the pixels judged.
pub(crate) fn ladder_json(ladder: &crate::measure::accuracy::Ladder, measure: &super::Measure) -> serde_json::Value {
    use crate::measure::accuracy;
    let (hair, skin) = accuracy::pixel_counts(ladder, 0);
    let rungs: Vec<serde_json::Value> = accuracy::rows(ladder, 0)
        .iter()
        .map(|row| {
            let r = row.rung;
            serde_json::json!({
                "name": r.name, "method": r.method, "parameters": r.parameters,
                "seconds": r.seconds, "frame_seconds": r.frame_seconds, "speed_up": row.speed_up, "front": row.front,
                "rmse": r.error.rmse, "mean": r.error.mean, "psnr_db": r.error.psnr_db.is_finite().then_some(r.error.psnr_db), "worst_1pct": r.error.worst_1pct, "skin_mean": row.skin_mean,
            })
        })
        .collect();
    serde_json::json!({
        "of": measure.of, "truth_samples": measure.truth_samples, "quick": measure.quick,
        "reference_seconds": ladder.references[0].1, "reference_noise": ladder.reference_noise,
        "hair_pixels": hair, "skin_pixels": skin, "rungs": rungs,
    })
}


#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct LadderQuery {
    truth_samples: Option<u32>,
    quick: Option<bool>,
}

/// Samples per point a ladder's reference may take.
const LADDER_SAMPLES: std::ops::RangeInclusive<u32> = 8..=1024;
/// A ladder's reference samples unless asked otherwise.
const LADDER_DEFAULT_SAMPLES: u32 = 64;
/// At most this many pixels x reference samples per point (the default 1024x768 frame at 64):
/// the reference's cost grows with both, and a ladder holds the bake worker while it runs, so a
/// 4096-pixel frame at 1,024 samples (two days here) would stop every bake behind it.
const LADDER_PIXEL_SAMPLES: u64 = 1024 * 768 * 64;
/// At most this many CPs in a ladder's scene (twice the built-in groom): its ray-traced bakes
/// trace every CP (`accuracy::Config::bake_rays`, 320 rays a CP and more: minutes for
/// the built-in groom here), and a groom of the ten million a bake may have would hold the
/// worker for hours. A groom's count is checked here, a file's when the ladder starts
/// (`ladder_cap`).
const LADDER_CONTROL_POINTS: u64 = 1_200_000;

/// Why a scene of `cps` CPs may not be measured by a ladder (`LADDER_CONTROL_POINTS`).
pub(super) fn ladder_cap(cps: u64) -> Result<(), String> {
    if cps > LADDER_CONTROL_POINTS {
        return Err(format!(
            "this scene has {cps} control points, more than a ladder may bake ({LADDER_CONTROL_POINTS}: its ray-traced bakes trace every one); measure it with fewer strands"
        ));
    }
    Ok(())
}

/// The ladder request of bake `of` (its own request `base`) that `q` asks for, and its id.
fn ladder_job(base: &BakeJob, of: &str, q: &LadderQuery) -> Result<(BakeJob, String), Response> {
    if base.measure.is_some() {
        return Err(problem(StatusCode::CONFLICT, "not a bake", format!("{of} is itself an accuracy ladder: ask for the ladder of the bake it measures")));
    }
    let truth_samples = q.truth_samples.unwrap_or(LADDER_DEFAULT_SAMPLES);
    if !LADDER_SAMPLES.contains(&truth_samples) {
        return Err(problem(StatusCode::BAD_REQUEST, "invalid ladder request", format!("truth_samples: must be in [{}, {}], got {truth_samples}", LADDER_SAMPLES.start(), LADDER_SAMPLES.end())));
    }
    let (width, height) = (u64::from(base.scene.image.width), u64::from(base.scene.image.height));
    let pixels = (width * height).max(1);
    if pixels * u64::from(truth_samples) > LADDER_PIXEL_SAMPLES {
        let most = LADDER_PIXEL_SAMPLES / pixels;
        let advice = if most >= u64::from(*LADDER_SAMPLES.start()) {
            format!("at most {most} for this frame")
        } else {
            format!("this frame is too large for a ladder even at {}: bake the scene at a smaller image", LADDER_SAMPLES.start())
        };
        return Err(problem(
            StatusCode::BAD_REQUEST,
            "invalid ladder request",
            format!("truth_samples: a {width}x{height} frame at {truth_samples} samples per point is more than a ladder may trace ({LADDER_PIXEL_SAMPLES} pixel samples); {advice}"),
        ));
    }
    if let crate::scene::desc::HairDesc::Groom(g) = &base.scene.hair {
        if let Err(why) = ladder_cap(u64::from(g.strands) * u64::from(g.cps_per_strand)) {
            return Err(problem(StatusCode::BAD_REQUEST, "invalid ladder request", why));
        }
    }
    let measure = super::Measure { of: of.to_string(), truth_samples, quick: q.quick.unwrap_or(false) };
    let job = BakeJob { code: super::CODE.to_string(), measure: Some(measure), ..base.clone() };
    let id = job.id();
    Ok((job, id))
}

/// The ladder request `q` asks for of succeeded bake `of`, and its id (`ladder_job`).
async fn ladder_of(s: &Arc<Shared>, of: &str, q: &LadderQuery) -> Result<(BakeJob, String), Response> {
    let base = succeeded(s, of).await?;
    ladder_job(&base, of, q)
}

/// A ladder's record as JSON (`bake_json`), with its result once it has succeeded.
/// A succeeded ladder whose result is missing or unreadable (lost with a store, or written by a
/// build that did not know ladders) is queued again, as a bake whose file is gone is made again,
/// and answered as queued.
fn ladder_record_json(s: &Shared, record: &super::store::Record) -> Result<serde_json::Value, StoreError> {
    if record.state == State::Succeeded {
        let result = s.store.ladder(&record.id)?.and_then(|bytes| serde_json::from_slice::<serde_json::Value>(&bytes).ok()).filter(|v| v["rungs"].is_array());
        match result {
            Some(result) => {
                let mut v = bake_json(record, s);
                v["result"] = result;
                return Ok(v);
            }
            None => {
                s.store.recompute(&record.id)?;
                let again = s.store.get(&record.id)?.unwrap_or_else(|| record.clone());
                return Ok(bake_json(&again, s));
            }
        }
    }
    Ok(bake_json(record, s))
}

/// `POST /v1/bakes/{id}/ladder` (body `{"truth_samples": 8..1024, "quick": bool}`, both
/// optional): queues the accuracy ladder of a succeeded bake's scene like a bake (its own
/// record, progress, events and cancel under the id it answers with; an identical request
/// answers the one already there). 202, or 200 when it has already run.
async fn submit_ladder(AxState(s): AxState<Arc<Shared>>, Path(id): Path<String>, body: Result<Bytes, axum::extract::rejection::BytesRejection>) -> Response {
    if !valid_id(&id) {
        return unknown(&id);
    }
    let body = match body {
        Ok(b) => b,
        Err(e) => return problem(e.status(), "unreadable body", e.to_string()),
    };
    let q: LadderQuery = if body.iter().all(u8::is_ascii_whitespace) {
        LadderQuery::default()
    } else {
        match serde_json::from_slice(&body) {
            Ok(q) => q,
            Err(e) => return problem(StatusCode::BAD_REQUEST, "invalid ladder request", e.to_string()),
        }
    };
    let (job, lid) = match ladder_of(&s, &id, &q).await {
        Ok(j) => j,
        Err(refused) => return refused,
    };
    off_runtime(move || match accept(&s, &job, &lid) {
        Ok(record) => {
            // From the answer: a succeeded ladder whose result was lost is queued again.
            match ladder_record_json(&s, &record) {
                Ok(body) => (if body["state"] == "succeeded" { StatusCode::OK } else { StatusCode::ACCEPTED }, [(header::LOCATION, format!("/v1/bakes/{lid}")), (header::CONTENT_TYPE, "application/json".into())], body.to_string()).into_response(),
                Err(e) => store_failure(e),
            }
        }
        Err(r) => r,
    })
    .await
}

/// `GET /v1/bakes/{id}/ladder?truth_samples=&quick=`: the ladder of that bake with those
/// settings (defaults as for POST): its state and progress, and its result once it has run;
/// 404 when none was asked for.
async fn ladder_status(AxState(s): AxState<Arc<Shared>>, Path(id): Path<String>, query: Result<Query<LadderQuery>, axum::extract::rejection::QueryRejection>) -> Response {
    let Ok(Query(q)) = query else {
        return problem(StatusCode::BAD_REQUEST, "invalid query", "expected truth_samples= (8 to 1024) and quick= (true or false)".into());
    };
    if !valid_id(&id) {
        return unknown(&id);
    }
    let (_, lid) = match ladder_of(&s, &id, &q).await {
        Ok(j) => j,
        Err(refused) => return refused,
    };
    off_runtime(move || match s.store.get(&lid) {
        Ok(Some(record)) => match ladder_record_json(&s, &record) {
            Ok(body) => axum::Json(body).into_response(),
            Err(e) => store_failure(e),
        },
        Ok(None) => problem(StatusCode::NOT_FOUND, "no ladder", format!("no accuracy ladder of bake {id} with {} reference samples{} has been asked for: POST /v1/bakes/{id}/ladder", q.truth_samples.unwrap_or(LADDER_DEFAULT_SAMPLES), if q.quick == Some(true) { " (quick)" } else { "" })),
        Err(e) => internal(e),
    })
    .await
}

/// The viewer's page, told whether this server wants a bearer token.
async fn viewer_page(AxState(s): AxState<Arc<Shared>>) -> Response {
    super::viewer::page(s.config.token.is_some())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct BakePageQuery {
    limit: Option<u32>,
    after: Option<String>,
    state: Option<String>,
}

/// `GET /v1/bakes`: the bakes newest first, of one state or all, a page at a time.
async fn list_bakes(AxState(s): AxState<Arc<Shared>>, query: Result<Query<BakePageQuery>, axum::extract::rejection::QueryRejection>) -> Response {
    off_runtime(move || {
        let Ok(Query(q)) = query else {
            return problem(StatusCode::BAD_REQUEST, "invalid query", "expected limit= (1 to 100), after= (the next of the previous page, or a bake id) and state= (queued, running, succeeded, failed or canceled)".into());
        };
        let limit = match page_limit(q.limit) {
            Ok(limit) => limit,
            Err(refused) => return refused,
        };
        let state = match q.state.as_deref() {
            None | Some("") => None,
            Some(name) => match [State::Queued, State::Running, State::Succeeded, State::Failed, State::Canceled].into_iter().find(|s| s.as_str() == name) {
                Some(st) => Some(st),
                None => return problem(StatusCode::BAD_REQUEST, "invalid query", format!("state must be queued, running, succeeded, failed or canceled, got {name:?}")),
            },
        };
        let page = match s.store.bakes_page(state, q.after.as_deref(), limit) {
            Ok(p) => p,
            Err(e @ StoreError::UnknownBake(_)) => return problem(StatusCode::BAD_REQUEST, "invalid query", e.to_string()),
            Err(e) => return internal(e),
        };
        let bakes: Vec<serde_json::Value> = page.iter().map(|r| bake_json(r, &s)).collect();
        let next = if page.len() == limit as usize { page.last().map(super::records::cursor) } else { None };
        axum::Json(serde_json::json!({ "bakes": bakes, "next": next })).into_response()
    })
    .await
}

async fn submit(
    AxState(s): AxState<Arc<Shared>>,
    headers: HeaderMap,
    body: Result<Bytes, axum::extract::rejection::BytesRejection>,
) -> Response {
    off_runtime(move || {
        let body = match body {
            Ok(b) => b,
            Err(e) => return problem(e.status(), "unreadable body", format!("{e} (limit {} bytes)", s.config.max_body)),
        };
        let job = match normalise(&body, &s) {
            Ok(job) => job,
            Err((status, detail)) => return problem(status, "invalid bake request", detail),
        };
        let id = job.id();
        // The id already makes identical requests idempotent; a key additionally guards against
        // a client reusing it for a different request.
        if let Some(key) = headers.get("idempotency-key") {
            let Some(key) = key.to_str().ok().filter(|k| !k.is_empty() && k.len() <= 255) else {
                return problem(StatusCode::BAD_REQUEST, "invalid Idempotency-Key", "must be 1 to 255 visible ASCII characters".into());
            };
            let request = job.request_id();
            match s.store.idempotent(key, &request) {
                Ok(bound) if bound != request => {
                    return problem(StatusCode::UNPROCESSABLE_ENTITY, "Idempotency-Key reused", format!("key {key:?} was used for another request"));
                }
                Ok(_) => {}
                Err(e) => return store_failure(e),
            }
        }
        match accept(&s, &job, &id) {
            Ok(record) => {
                let status = if record.state == State::Succeeded { StatusCode::OK } else { StatusCode::ACCEPTED };
                let body = bake_json(&record, &s);
                let location = format!("/v1/bakes/{id}");
                (status, [(header::LOCATION, location), (header::CONTENT_TYPE, "application/json".into())], body.to_string()).into_response()
            }
            Err(r) => r,
        }
    })
    .await
}

/// Records and queues a bake unless it exists (re-queues a failed or canceled one), in one step
/// of the records, so that concurrent submissions on any node never overfill the queue.
fn accept(s: &Shared, job: &BakeJob, id: &str) -> Result<super::store::Record, Response> {
    let request = serde_json::to_string(job).expect("serialises");
    let (record, submitted) = s.store.submit(id, &request, s.config.queue_capacity as u64).map_err(store_failure)?;
    if submitted == super::store::Submitted::Full {
        let mut r = problem(StatusCode::TOO_MANY_REQUESTS, "queue full", format!("{} bakes are waiting", s.queue_depth()));
        r.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from_static("30"));
        return Err(r);
    }
    Ok(record)
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct JobRequest {
    /// A bake request, as for POST /v1/bakes.
    bake: serde_json::Value,
    first: u32,
    last: u32,
    #[serde(default)]
    priority: i64,
    format: Option<String>,
    width: Option<u32>,
    height: Option<u32>,
}

/// The largest frame range one job may ask for.
const MAX_JOB_FRAMES: u32 = 10_000;

async fn submit_job(AxState(s): AxState<Arc<Shared>>, body: Result<Bytes, axum::extract::rejection::BytesRejection>) -> Response {
    off_runtime(move || {
        let body = match body {
            Ok(b) => b,
            Err(e) => return problem(e.status(), "unreadable body", format!("{e} (limit {} bytes)", s.config.max_body)),
        };
        let value: serde_json::Value = match serde_json::from_slice(&body) {
            Ok(v) => v,
            Err(e) => return problem(StatusCode::BAD_REQUEST, "invalid job", format!("malformed JSON: {e}")),
        };
        let req: JobRequest = match serde_path_to_error::deserialize(value) {
            Ok(r) => r,
            Err(e) => {
                let path = e.path().to_string();
                return problem(StatusCode::UNPROCESSABLE_ENTITY, "invalid job", format!("{path}: {}", e.into_inner()));
            }
        };
        let bake = match normalise(&serde_json::to_vec(&req.bake).expect("serialises"), &s) {
            Ok(b) => b,
            Err((status, detail)) => return problem(status, "invalid job", format!("bake.{detail}")),
        };
        let frames = shot_frames(&bake);
        if req.first > req.last || req.last >= frames || req.last - req.first >= MAX_JOB_FRAMES {
            return problem(
                StatusCode::UNPROCESSABLE_ENTITY,
                "invalid job",
                format!("frames {}..{}: need first <= last < {frames} (the shot's frames) and at most {MAX_JOB_FRAMES} frames", req.first, req.last),
            );
        }
        let format = req.format.unwrap_or_else(|| "png".into());
        if format != "png" && format != "exr" {
            return problem(StatusCode::UNPROCESSABLE_ENTITY, "invalid job", format!("format must be png or exr, got {format:?}"));
        }
        let max = s.config.max_frame_side;
        let (w, h) = (req.width.unwrap_or(bake.scene.image.width), req.height.unwrap_or(bake.scene.image.height));
        if !(1..=max).contains(&w) || !(1..=max).contains(&h) {
            return problem(StatusCode::UNPROCESSABLE_ENTITY, "invalid job", format!("width and height must be in [1, {max}], got {w}x{h}"));
        }
        let bake_id = bake.id();
        if let Err(r) = accept(&s, &bake, &bake_id) {
            return r;
        }
        let id = crate::bake::file::hex(blake3::hash(format!("job/{bake_id}/{}..{}/{format}/{w}x{h}", req.first, req.last).as_bytes()).as_bytes());
        let job = super::store::Job { id: id.clone(), bake: bake_id, priority: req.priority, format, width: w, height: h };
        if let Err(e) = s.store.insert_job(&job, req.first..=req.last) {
            return store_failure(e);
        }
        match job_json(&s, &id) {
            Ok(Some(body)) => {
                (StatusCode::ACCEPTED, [(header::LOCATION, format!("/v1/jobs/{id}")), (header::CONTENT_TYPE, "application/json".into())], body.to_string())
                    .into_response()
            }
            Ok(None) => internal("job vanished"),
            Err(e) => internal(e),
        }
    })
    .await
}

/// A job with its per-frame states; the job's state is derived from them and its bake's.
fn job_json(s: &Shared, id: &str) -> Result<Option<serde_json::Value>, StoreError> {
    let Some(job) = s.store.job(id)? else { return Ok(None) };
    let frames = s.store.job_frames(id)?;
    let bake_state = s.store.get(&job.bake)?.map_or(State::Failed, |r| r.state);
    let count = |st: FrameState| frames.iter().filter(|f| f.1 == st).count();
    let state = if count(FrameState::Done) == frames.len() {
        "succeeded"
    } else if count(FrameState::Failed) > 0 {
        "failed"
    } else if count(FrameState::Done) > 0 || count(FrameState::Running) > 0 || bake_state == State::Running {
        "running"
    } else {
        "queued"
    };
    let list: Vec<serde_json::Value> = frames
        .iter()
        .map(|(n, st, err)| {
            serde_json::json!({
                "frame": n, "state": st.as_str(), "error": err,
                "url": format!("/v1/bakes/{}/frames/{n}?format={}&width={}&height={}", job.bake, job.format, job.width, job.height)
            })
        })
        .collect();
    Ok(Some(serde_json::json!({
        "id": id, "bake": job.bake, "bake_state": bake_state.as_str(), "state": state, "priority": job.priority, "frames": list
    })))
}

async fn job_status(AxState(s): AxState<Arc<Shared>>, Path(id): Path<String>) -> Response {
    off_runtime(move || {
        if !valid_id(&id) {
            return problem(StatusCode::NOT_FOUND, "unknown job", format!("no job {id}"));
        }
        match job_json(&s, &id) {
            Ok(Some(v)) => axum::Json(v).into_response(),
            Ok(None) => problem(StatusCode::NOT_FOUND, "unknown job", format!("no job {id}")),
            Err(e) => internal(e),
        }
    })
    .await
}

/// A page's `limit=`: 20 when absent, else in [1, 100] (a 400 otherwise).
fn page_limit(limit: Option<u32>) -> Result<u32, Response> {
    let limit = limit.unwrap_or(20);
    if (1..=100).contains(&limit) { Ok(limit) } else { Err(problem(StatusCode::BAD_REQUEST, "invalid query", format!("limit must be in [1, 100], got {limit}"))) }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PageQuery {
    limit: Option<u32>,
    after: Option<String>,
    state: Option<String>,
}

/// The states a job's `state` takes (derived from its frames and its bake, `job_json`).
const JOB_STATES: [&str; 4] = ["queued", "running", "succeeded", "failed"];

/// Jobs looked at for one filtered page, at most (each costs a read of its frames): a page of a
/// rare state ends early, with a `next` to go on from, rather than reading every job.
const JOBS_SCANNED: usize = 200;

async fn list_jobs(AxState(s): AxState<Arc<Shared>>, query: Result<Query<PageQuery>, axum::extract::rejection::QueryRejection>) -> Response {
    off_runtime(move || {
        let Ok(Query(q)) = query else {
            return problem(StatusCode::BAD_REQUEST, "invalid query", "expected limit= (1 to 100), after= (a job id) and state= (queued, running, succeeded or failed)".into());
        };
        let limit = match page_limit(q.limit) {
            Ok(limit) => limit,
            Err(refused) => return refused,
        };
        let state = match q.state.as_deref() {
            None | Some("") => None,
            Some(name) if JOB_STATES.contains(&name) => Some(name.to_string()),
            Some(name) => return problem(StatusCode::BAD_REQUEST, "invalid query", format!("state must be queued, running, succeeded or failed, got {name:?}")),
        };
        // A job's state is derived from its frames, so a filtered page reads pages of jobs until
        // it has `limit` of that state, the jobs run out, or `JOBS_SCANNED` were looked at (then
        // `next` is the last one looked at, and the page may hold fewer than `limit`).
        let mut jobs = Vec::new();
        let mut after = q.after.clone();
        let (mut scanned, mut next) = (0usize, None);
        // The last job read that was still there (where a scan cut short goes on from).
        let mut last_existing: Option<String> = None;
        let mut restarts = 0;
        loop {
            let batch = if state.is_some() { 100 } else { limit };
            let page = match s.store.jobs_page(after.as_deref(), batch) {
                Ok(p) => p,
                // The client's cursor is unknown: its fault. One this scan reached, collected
                // since it was read: the page ends there, to go on from the last job listed.
                Err(e @ StoreError::UnknownJob(_)) if after == q.after => return problem(StatusCode::BAD_REQUEST, "invalid query", e.to_string()),
                // (With none listed yet, the scan starts again from the client's cursor, where
                // the collected jobs no longer show, a few times at most.)
                Err(StoreError::UnknownJob(_)) => {
                    restarts += 1;
                    if last_existing.is_none() && restarts <= 3 {
                        after = q.after.clone();
                        continue;
                    }
                    next = last_existing.or_else(|| q.after.clone());
                    break;
                }
                Err(e) => return internal(e),
            };
            let full = page.len() == batch as usize;
            for j in &page {
                scanned += 1;
                after = Some(j.id.clone());
                match job_json(&s, &j.id) {
                    Ok(Some(v)) => {
                        last_existing = Some(j.id.clone());
                        if state.as_deref().is_none_or(|st| v["state"] == st) {
                            jobs.push(serde_json::json!({ "id": v["id"], "bake": v["bake"], "state": v["state"], "priority": v["priority"] }));
                        }
                    }
                    Ok(None) => {}
                    Err(e) => return internal(e),
                }
                if jobs.len() == limit as usize {
                    break;
                }
            }
            let more = full || after.as_ref() != page.last().map(|j| &j.id);
            if jobs.len() == limit as usize || scanned >= JOBS_SCANNED {
                next = if more { after.clone() } else { None };
                break;
            }
            if !full {
                break;
            }
        }
        axum::Json(serde_json::json!({ "jobs": jobs, "next": next })).into_response()
    })
    .await
}

fn valid_id(id: &str) -> bool {
    id.len() == 64 && id.bytes().all(|b| b.is_ascii_hexdigit())
}

fn unknown(id: &str) -> Response {
    problem(StatusCode::NOT_FOUND, "unknown bake", format!("no bake {id}"))
}

async fn status(AxState(s): AxState<Arc<Shared>>, Path(id): Path<String>) -> Response {
    off_runtime(move || {
        if !valid_id(&id) {
            return unknown(&id);
        }
        match s.store.get(&id) {
            Ok(Some(r)) => axum::Json(bake_json(&r, &s)).into_response(),
            Ok(None) => unknown(&id),
            Err(e) => internal(e),
        }
    })
    .await
}

/// Progress as Server-Sent Events: a `progress` event whenever the state or progress changes
/// (woken by the store's change counter, at most once per percent of a bake), ending with the
/// final state. At most `Config::max_streams` streams are open at once.
async fn events(AxState(s): AxState<Arc<Shared>>, Path(id): Path<String>) -> Response {
    use axum::response::sse::{Event, KeepAlive, Sse};
    if !valid_id(&id) {
        return unknown(&id);
    }
    let (s2, id2) = (s.clone(), id.clone());
    match tokio::task::spawn_blocking(move || s2.store.get(&id2)).await {
        Ok(Ok(Some(_))) => {}
        Ok(Ok(None)) => return unknown(&id),
        Ok(Err(e)) => return internal(e),
        Err(e) => return internal(e),
    }
    let Some(slot) = StreamSlot::take(&s) else {
        let mut r = problem(
            StatusCode::SERVICE_UNAVAILABLE,
            "too many event streams",
            format!("{} event streams are open; poll GET /v1/bakes/{id} or retry later", s.config.max_streams),
        );
        r.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from_static("5"));
        return r;
    };
    let changes = s.store.changes.subscribe();
    // (slot, change receiver, id, last event sent, finished)
    let stream = futures_util::stream::unfold((slot, changes, id, String::new(), false), |(slot, mut changes, id, last, finished)| async move {
        let s = slot.0.clone();
        if finished || s.stopping() {
            return None;
        }
        loop {
            changes.borrow_and_update();
            let (s2, id2) = (s.clone(), id.clone());
            let record = tokio::task::spawn_blocking(move || s2.store.get(&id2)).await.ok()?.ok().flatten()?;
            let body = bake_json(&record, &s).to_string();
            let terminal = !matches!(record.state, State::Queued | State::Running);
            if body != last || terminal {
                let event = Event::default().event("progress").data(body.clone());
                return Some((Ok::<_, std::convert::Infallible>(event), (slot, changes, id, body, terminal)));
            }
            if s.stopping() {
                return None;
            }
            // Any write or percent of progress wakes this; the timeout bounds a missed wake-up.
            let _ = tokio::time::timeout(std::time::Duration::from_secs(5), changes.changed()).await;
        }
    });
    Sse::new(stream).keep_alive(KeepAlive::default()).into_response()
}

/// One of the `Config::max_streams` places for an open event stream, given back on drop.
struct StreamSlot(Arc<Shared>);

impl StreamSlot {
    fn take(s: &Arc<Shared>) -> Option<StreamSlot> {
        let open = s.streams.fetch_add(1, Ordering::SeqCst);
        let slot = StreamSlot(s.clone());
        (open < s.config.max_streams).then_some(slot)
    }
}

impl Drop for StreamSlot {
    fn drop(&mut self) {
        self.0.streams.fetch_sub(1, Ordering::SeqCst);
    }
}

async fn cancel(AxState(s): AxState<Arc<Shared>>, Path(id): Path<String>) -> Response {
    off_runtime(move || {
        if !valid_id(&id) {
            return unknown(&id);
        }
        // Decided in one step of the records: queued is canceled at once; running, its worker is
        // asked to stop (at once if it runs here, at its next lease renewal elsewhere) and it
        // ends canceled; ended is left as it is.
        use super::store::Cancel;
        match s.store.cancel(&id) {
            Ok(Some(Cancel::Ended(state))) => problem(
                StatusCode::CONFLICT,
                "bake already ended",
                format!("bake {id} has {}: there is nothing to cancel, and it stays as it is", state.as_str()),
            ),
            Ok(Some(outcome)) => {
                if outcome == Cancel::Stopping
                    && let Some(p) = s.progress(&id)
                {
                    p.cancel.store(true, Ordering::SeqCst);
                }
                match s.store.get(&id) {
                    Ok(Some(r)) => (StatusCode::ACCEPTED, axum::Json(bake_json(&r, &s))).into_response(),
                    Ok(None) => unknown(&id),
                    Err(e) => internal(e),
                }
            }
            Ok(None) => unknown(&id),
            Err(e) => store_failure(e),
        }
    })
    .await
}

/// Why a frame could not be served.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// The stored bake was missing or corrupt; it is queued again (the frame waits for it).
    #[error("the stored bake was unreadable and is being recomputed: {0}")]
    Recomputing(Unreadable),
    #[error(transparent)]
    Scene(#[from] crate::scene::SceneError),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Output(#[from] crate::render::output::OutputError),
    #[error("rendering panicked (a bug: please report it)")]
    Panicked,
}

/// Why a stored bake could not be used.
#[derive(Debug, thiserror::Error)]
pub enum Unreadable {
    #[error("the bake file is missing")]
    Missing,
    #[error(transparent)]
    Mismatch(#[from] crate::pipeline::BakeMismatch),
}

/// The request of bake `id` if it has succeeded (404 for none, 409 for one not done yet). A bake
/// read as succeeded lately needs no database read and no parse.
async fn succeeded(s: &Arc<Shared>, id: &str) -> Result<Arc<BakeJob>, Response> {
    if let Some(job) = s.ready(id) {
        return Ok(job);
    }
    let (s2, id2) = (s.clone(), id.to_string());
    let seen = s.store.unsettled();
    let record = match tokio::task::spawn_blocking(move || s2.store.get(&id2)).await {
        Ok(Ok(Some(r))) => r,
        Ok(Ok(None)) => return Err(unknown(id)),
        Ok(Err(e)) => return Err(internal(e)),
        Err(e) => return Err(internal(e)),
    };
    if record.state != State::Succeeded {
        return Err(problem(StatusCode::CONFLICT, "bake not ready", format!("bake {id} is {}", record.state.as_str())));
    }
    let job: Arc<BakeJob> = serde_json::from_str(&record.request).map(Arc::new).map_err(internal)?;
    s.keep_ready(id, seen, job.clone());
    Ok(job)
}

/// `GET /v1/bakes/{id}/plan`: the whole plan its frames are shaded with (the occlusion half the
/// bake followed, and the environment half: lights, specular, prefilter sizes, K), each choice
/// with its reason and cost, from the session that serves its frames (planned on first use, as
/// for a frame: without a warm session it needs the token).
async fn full_plan(AxState(s): AxState<Arc<Shared>>, Path(id): Path<String>, headers: HeaderMap) -> Response {
    if !valid_id(&id) {
        return unknown(&id);
    }
    let job = match succeeded(&s, &id).await {
        Ok(job) => job,
        Err(refused) => return refused,
    };
    if job.measure.is_some() {
        return problem(StatusCode::CONFLICT, "not a bake", format!("{id} is an accuracy ladder, not a bake: GET /v1/bakes/{}/ladder", job.measure.as_ref().map_or("", |m| m.of.as_str())));
    }
    let answer = |session: &Session| match session.plan() {
        Some(plan) => axum::Json(serde_json::json!({
            "choices": plan.choices, "cached": plan.cached, "seconds": session.planning_time().as_secs_f64(),
            "estimated_error": plan.estimated_error, "target_error": plan.target_error,
        }))
        .into_response(),
        None => internal("the session was not planned"),
    };
    // A session already serving frames is read as it is (no planning, no store); any other
    // needs the token, as a render does.
    if let Some(warm) = s.warm(&id) {
        return answer(&warm);
    }
    if !authorized(&s, &headers) {
        return unauthorized("planning this bake's frames needs a valid bearer token (a bake whose frames are being served is open)");
    }
    let shared = s.clone();
    match tokio::task::spawn_blocking(move || session(&shared, &id, &job)).await {
        Ok(Ok(session)) => answer(&session),
        Ok(Err(e @ FrameError::Recomputing(_))) => problem(StatusCode::CONFLICT, "bake not ready", e.to_string()),
        Ok(Err(FrameError::Store(e))) => store_failure(e),
        Ok(Err(e)) => internal(e),
        Err(e) => internal(e),
    }
}

/// The session every frame of bake `id` shares: from the warm cache, or built (planned as the
/// CLI's render plans) with the stored bake, which is checked against the scene. A missing or
/// corrupt bake is recomputed, never served (once: only the request that moves it from
/// succeeded re-queues it).
fn session(shared: &Shared, id: &str, job: &BakeJob) -> Result<Arc<Session>, FrameError> {
    if let Some(session) = shared.warm(id) {
        return Ok(session);
    }
    let inputs = shared.store.fetch_inputs(&job.scene)?;
    let scene = crate::scene::build(&job.scene, shared.store.root(), id)?;
    drop(inputs);
    // Checked before planning: a bake that cannot serve costs no plan. (A store out of reach
    // is an error of its own: only a bake missing or damaged is made again.)
    let stored = shared.store.bake(id)?.ok_or(Unreadable::Missing);
    let recompute = |e: Unreadable| {
        let _ = shared.store.recompute(id);
        FrameError::Recomputing(e)
    };
    let bake = stored.and_then(|bytes| Ok(crate::pipeline::bake_for_scene(&bytes, &scene)?)).map_err(recompute)?;
    let mut session = Session::new_with(scene, &Planning::Plan(crate::plan::Request::default()), &shared.plans);
    let counter = if session.plan().is_some_and(|p| p.cached) { &shared.metrics.plan_cache_hits } else { &shared.metrics.plan_cache_misses };
    counter.fetch_add(1, Ordering::Relaxed);
    // A bake from before the calibration (or of other occlusion settings) is made again.
    session.check(&bake).map_err(|e| recompute(e.into()))?;
    session.adopt(bake, None);
    let session = Arc::new(session);
    shared.keep_warm(id, session.clone());
    Ok(session)
}

/// The bytes of frame `n` of bake `id` (succeeded) as `format` at `w` x `h`: from the frame
/// cache, or rendered from the stored bake and cached. Blocking; CPU-heavy on a miss. With
/// `must_store` (a job's frame, which others will fetch from the store), a frame that cannot be
/// stored is an error; else it is still answered. Returns the bytes and how they were made, as
/// a `Server-Timing` header value (RFC 8941 list: `session` (planning and loading the bake, near zero when warm), `pose`, `shadows`,
/// `shade`, `raster`, `encode` and `total` durations in ms for a render; `cache;desc=stored`
/// for a frame read from the store).
pub(crate) fn frame_bytes(shared: &Shared, id: &str, job: &BakeJob, n: u32, format: &str, w: u32, h: u32, must_store: bool) -> Result<(Vec<u8>, String), FrameError> {
    let key = frame_key(id, n, format, w, h);
    if let Some(bytes) = shared.store.frame(&key, format)? {
        shared.metrics.frame_cache_hits.fetch_add(1, Ordering::Relaxed);
        return Ok((bytes, "cache;desc=stored".into()));
    }
    shared.metrics.frame_cache_misses.fetch_add(1, Ordering::Relaxed);
    let started = std::time::Instant::now();
    let session = session(shared, id, job)?;
    let t_session = started.elapsed();
    let view = crate::render::View { width: w as usize, height: h as usize, ..session.view() };
    let (frame, timings) = session.frame(Some(n), &view, &|_, _, _| {});
    let t_encode = std::time::Instant::now();
    let exposure = session.scene().exposure;
    let out = if format == "png" { crate::render::output::encode_png(&frame, exposure)? } else { crate::render::output::encode_exr(&frame, Some(&session.scene().bake_hash))? };
    let ms = |d: std::time::Duration| format!("{:.1}", d.as_secs_f64() * 1e3);
    let timing = format!(
        "session;dur={}, pose;dur={}, shadows;dur={}, shade;dur={}, raster;dur={}, encode;dur={}, total;dur={}",
        ms(t_session),
        ms(timings.deform + timings.rotate),
        ms(timings.shadows),
        ms(timings.render.shade),
        ms(timings.render.raster),
        ms(t_encode.elapsed()),
        ms(started.elapsed())
    );
    // A frame that cannot be cached (a full disk) is still served; the next request renders it again.
    if let Err(e) = shared.store.put_frame(&key, format, &out) {
        shared.metrics.frame_store_failures.fetch_add(1, Ordering::Relaxed);
        if must_store {
            return Err(e.into());
        }
    }
    shared.metrics.frame_micros.fetch_add(started.elapsed().as_micros() as u64, Ordering::Relaxed);
    shared.metrics.frames_timed.fetch_add(1, Ordering::Relaxed);
    Ok((out, timing))
}

/// Frames in the shot of a bake request.
pub(crate) fn shot_frames(job: &BakeJob) -> u32 {
    match &job.scene.animation {
        Some(crate::scene::desc::AnimationDesc::Deform(d)) => d.frames,
        _ => 1,
    }
}

/// Why a cached frame gets 503: its bytes would not fit the budget of those being sent.
const HIT_BUDGET_HELD: &str = "cached frames being sent hold the server's memory budget for them";

/// The hit budget's permits for sending a cached frame of `len` bytes (a KiB each, at least one,
/// at most the whole budget so that any frame can be sent alone), if they are free now.
fn hit_permits(s: &Shared, len: u64) -> Option<tokio::sync::OwnedSemaphorePermit> {
    let kib = len.div_ceil(1024).clamp(1, u64::from(s.config.max_hit_kib.max(1))) as u32;
    s.hit_budget.clone().try_acquire_many_owned(kib).ok()
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FrameQuery {
    format: Option<String>,
    width: Option<u32>,
    height: Option<u32>,
}

async fn frame(
    AxState(s): AxState<Arc<Shared>>,
    Path((id, n)): Path<(String, String)>,
    query: Result<Query<FrameQuery>, axum::extract::rejection::QueryRejection>,
    headers: HeaderMap,
) -> Response {
    let Ok(Query(q)) = query else {
        return problem(StatusCode::BAD_REQUEST, "invalid query", "expected format=png|exr, width=, height=".into());
    };
    let Ok(n) = n.parse::<u32>() else {
        return problem(StatusCode::BAD_REQUEST, "invalid frame", format!("frame {n:?} is not a frame number (0 or more)"));
    };
    if !valid_id(&id) {
        return unknown(&id);
    }
    let format = q.format.unwrap_or_else(|| "png".into());
    if format != "png" && format != "exr" {
        return problem(StatusCode::BAD_REQUEST, "invalid format", format!("format must be png or exr, got {format:?}"));
    }
    let job = match succeeded(&s, &id).await {
        Ok(job) => job,
        Err(refused) => return refused,
    };
    if job.measure.is_some() {
        return problem(StatusCode::CONFLICT, "not a bake", format!("{id} is an accuracy ladder, which has no frames: GET its result at the ladder route of the bake it measures"));
    }
    let frames = shot_frames(&job);
    if n >= frames {
        return problem(StatusCode::NOT_FOUND, "no such frame", format!("frame {n}: the shot has {frames} frame(s), 0..{}", frames - 1));
    }
    let max = s.config.max_frame_side;
    let (w, h) = (q.width.unwrap_or(job.scene.image.width), q.height.unwrap_or(job.scene.image.height));
    if !(1..=max).contains(&w) || !(1..=max).contains(&h) {
        return problem(StatusCode::BAD_REQUEST, "invalid size", format!("width and height must be in [1, {max}], got {w}x{h}"));
    }
    let key = frame_key(&id, n, &format, w, h);
    let etag = format!("\"{}\"", &key[..32]);
    if headers.get(header::IF_NONE_MATCH).and_then(|v| v.to_str().ok()) == Some(etag.as_str()) {
        return (StatusCode::NOT_MODIFIED, [(header::ETAG, etag)]).into_response();
    }
    let content_type = if format == "png" { "image/png" } else { "image/x-exr" };
    let name = format!("{key}.{format}");
    let answer = |bytes: Bytes, held: tokio::sync::OwnedSemaphorePermit, timing: &str| {
        let len = bytes.len();
        // The budget is held until the body is handed to the connection.
        let body = axum::body::Body::from_stream(futures_util::stream::once(async move {
            let _held = held;
            Ok::<_, std::convert::Infallible>(bytes)
        }));
        let headers = [
            (header::CONTENT_TYPE, content_type.to_string()),
            (header::CONTENT_LENGTH, len.to_string()),
            (header::ETAG, etag.clone()),
            (header::HeaderName::from_static("server-timing"), timing.to_string()),
        ];
        (StatusCode::OK, headers, body).into_response()
    };
    // A frame answered lately is in memory: no blocking pool, no file, no checksum.
    if let Some(bytes) = s.hot_frame(&name) {
        let Some(held) = hit_permits(&s, bytes.len() as u64) else {
            return busy(HIT_BUDGET_HELD);
        };
        s.store.frame_used(&key, &format);
        s.metrics.frame_cache_hits.fetch_add(1, Ordering::Relaxed);
        return answer(bytes, held, "cache;desc=memory");
    }
    // A cached frame needs no render slot, but its bytes count against the budget of bytes
    // read for answers at once (KiB permits, taken before the file is read).
    // One trip to the blocking pool: the size, the budget, the read.
    // (With a shared store, a frame another process stored there is a hit too.)
    enum Hit {
        Miss,
        Busy,
        Failed(StoreError),
        Bytes(Vec<u8>, tokio::sync::OwnedSemaphorePermit, std::time::Duration),
    }
    let (s2, key2, format2) = (s.clone(), key.clone(), format.clone());
    let hit = tokio::task::spawn_blocking(move || {
        let len = match s2.store.frame_len(&key2, &format2) {
            Ok(Some(len)) => len,
            Ok(None) => return Hit::Miss,
            Err(e) => return Hit::Failed(e),
        };
        let Some(held) = hit_permits(&s2, len) else { return Hit::Busy };
        let t = std::time::Instant::now();
        match s2.store.frame(&key2, &format2) {
            Ok(Some(bytes)) => Hit::Bytes(bytes, held, t.elapsed()),
            Ok(None) => Hit::Miss,
            Err(e) => Hit::Failed(e),
        }
    })
    .await
    .unwrap_or(Hit::Miss);
    match hit {
        Hit::Busy => return busy(HIT_BUDGET_HELD),
        Hit::Failed(e) => return store_failure(e),
        Hit::Bytes(bytes, held, read) => {
            s.metrics.frame_cache_hits.fetch_add(1, Ordering::Relaxed);
            let bytes = Bytes::from(bytes);
            s.keep_hot(&name, bytes.clone());
            return answer(bytes, held, &format!("cache;desc=stored;dur={:.1}", read.as_secs_f64() * 1e3));
        }
        Hit::Miss => {}
    }
    // A render costs CPU a cached frame does not: with a token configured, it needs the token.
    if !authorized(&s, &headers) {
        return unauthorized("this frame is not cached: rendering it needs a valid bearer token (cached frames are open)");
    }
    // Renders waiting or running are bounded by their pixels: beyond the budget, 503.
    let Some(_admitted) = s.render_pixels.admit(u64::from(w) * u64::from(h)) else {
        return busy("the renders waiting and running hold the server's pixel budget");
    };
    // Two renders at a time at most (the machine's cores); others wait their turn. The permit
    // goes with the render, so a client that hangs up does not free a slot a render still holds.
    static RENDERS: tokio::sync::Semaphore = tokio::sync::Semaphore::const_new(2);
    let Ok(permit) = RENDERS.acquire().await else {
        return internal("render limiter closed");
    };
    let shared = s.clone();
    let rendered = tokio::task::spawn_blocking(move || {
        let _permit = permit;
        frame_bytes(&shared, &id, &job, n, &format, w, h, false)
    })
    .await;
    match rendered {
        Ok(Ok((mut bytes, timing))) => {
            // Encoders grow their buffer by doubling: kept in memory, only the frame's bytes count.
            bytes.shrink_to_fit();
            let bytes = Bytes::from(bytes);
            s.keep_hot(&name, bytes.clone());
            let headers = [(header::CONTENT_TYPE, content_type.to_string()), (header::ETAG, etag), (header::HeaderName::from_static("server-timing"), timing)];
            (StatusCode::OK, headers, bytes).into_response()
        }
        Ok(Err(e @ FrameError::Recomputing(_))) => problem(StatusCode::CONFLICT, "bake not ready", e.to_string()),
        Ok(Err(FrameError::Store(e))) => store_failure(e),
        Ok(Err(e)) => internal(e),
        Err(e) => internal(e),
    }
}
