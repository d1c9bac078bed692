//! Connections: how the server accepts, bounds and ends them. `axum::serve` sets no timeout and
//! no cap, so three clients sending half a request held their sockets for good and SIGTERM
//! waited on them forever; this loop over hyper bounds every connection:
//!
//! - at most `max_connections` at once: one more is answered `503` with `Retry-After` and closed
//!   without being read, so idle sockets cannot starve the process of descriptors;
//! - a request's head must arrive within `header_timeout`, which also bounds how long a kept-alive
//!   connection may sit idle between requests (hyper's header read timeout);
//! - its body within `body_timeout` (`read_body`: `408` otherwise); a body declared longer than
//!   the limit is read and dropped (up to `DRAIN_FACTOR` times the limit, within the same time)
//!   before the `413`, so that the client has sent it all and reads the answer: closed with its
//!   data unread, the socket resets, and a client still sending lost the `413` to a broken pipe;
//! - on shutdown the listener closes at once, open requests get `shutdown_deadline` to finish,
//!   and whatever is left is dropped;
//! - an accept error (out of descriptors) backs off 100 ms instead of spinning on a core.

use super::api::problem;
use axum::Router;
use axum::body::Body;
use axum::extract::{Request, State};
use axum::http::StatusCode;
use axum::response::Response;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::server::graceful::GracefulShutdown;
use hyper_util::service::TowerToHyperService;
use std::sync::Arc;
use std::time::Duration;
use tokio::io::AsyncWriteExt;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Semaphore;

/// How long and how many connections a server allows.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Limits {
    /// Time to send a request's head; also the longest idle wait on a kept-alive connection.
    pub header_timeout: Duration,
    /// Time to send a request's body once its head arrived.
    pub body_timeout: Duration,
    /// Connections open at once.
    pub max_connections: usize,
    /// Time open requests get to finish after the shutdown signal.
    pub shutdown_deadline: Duration,
}

impl Default for Limits {
    /// 10 s for a head, 30 s for a body (1 MiB at 35 KiB/s), 256 connections (the systemd unit's
    /// `LimitNOFILE` leaves room for them, the database and the store), 20 s to finish at
    /// shutdown (under the unit's `TimeoutStopSec`).
    fn default() -> Self {
        Limits { header_timeout: Duration::from_secs(10), body_timeout: Duration::from_secs(30), max_connections: 256, shutdown_deadline: Duration::from_secs(20) }
    }
}

/// Serves `app` on `listener` within `limits` until `shutdown` resolves, then drains as above.
pub async fn serve(listener: TcpListener, app: Router, limits: Limits, shutdown: impl std::future::Future<Output = ()>) {
    let permits = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    let graceful = GracefulShutdown::new();
    let mut http = hyper::server::conn::http1::Builder::new();
    http.timer(TokioTimer::new()).header_read_timeout(limits.header_timeout);
    tokio::pin!(shutdown);
    loop {
        let stream = tokio::select! {
            _ = &mut shutdown => break,
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => stream,
                Err(_) => {
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
        };
        let Ok(permit) = permits.clone().try_acquire_owned() else {
            tokio::spawn(refuse(stream, limits.max_connections));
            continue;
        };
        let connection = graceful.watch(http.serve_connection(TokioIo::new(stream), TowerToHyperService::new(app.clone())));
        tokio::spawn(async move {
            let _ = connection.await;
            drop(permit);
        });
    }
    drop(listener);
    let _ = tokio::time::timeout(limits.shutdown_deadline, graceful.shutdown()).await;
}

/// The answer to a connection over the cap: a 503 problem document, then close.
async fn refuse(mut stream: TcpStream, cap: usize) {
    let body = serde_json::json!({
        "type": "about:blank",
        "title": "too many connections",
        "status": 503,
        "detail": format!("the server holds its limit of {cap} connections: retry shortly"),
    })
    .to_string();
    let response = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/problem+json\r\nretry-after: 1\r\nconnection: close\r\ncontent-length: {}\r\n\r\n{body}",
        body.len()
    );
    let _ = tokio::time::timeout(Duration::from_secs(1), async {
        let _ = stream.write_all(response.as_bytes()).await;
        let _ = stream.shutdown().await;
    })
    .await;
}

/// How many times the body limit `read_body` reads and drops of a body declared over it, before
/// its `413` (more, and the connection is closed unread).
pub const DRAIN_FACTOR: u64 = 16;

/// Reads a request's whole body (at most `max_body` bytes) within `body_timeout` before any
/// handler runs: 408 if it does not arrive in time, 413 beyond the limit, 400 if the connection
/// fails midway.
pub async fn read_body(State((timeout, max_body)): State<(Duration, usize)>, request: Request, next: axum::middleware::Next) -> Response {
    let (parts, body) = request.into_parts();
    let too_large = || problem(StatusCode::PAYLOAD_TOO_LARGE, "unreadable body", format!("length limit exceeded (limit {max_body} bytes)"));
    let declared = parts.headers.get(axum::http::header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<u64>().ok());
    if let Some(length) = declared.filter(|&n| n > max_body as u64) {
        if length <= DRAIN_FACTOR.saturating_mul(max_body as u64) {
            let _ = tokio::time::timeout(timeout, drain(body)).await;
        }
        return too_large();
    }
    match tokio::time::timeout(timeout, axum::body::to_bytes(body, max_body)).await {
        Err(_) => problem(StatusCode::REQUEST_TIMEOUT, "request timeout", format!("the request body did not arrive within {} s", timeout.as_secs_f64())),
        Ok(Err(e)) if is_length_limit(&e) => too_large(),
        Ok(Err(e)) => problem(StatusCode::BAD_REQUEST, "unreadable body", e.to_string()),
        Ok(Ok(bytes)) => next.run(Request::from_parts(parts, Body::from(bytes))).await,
    }
}

/// Reads `body` to its end (or its first error), keeping nothing.
async fn drain(mut body: Body) {
    use http_body_util::BodyExt;
    while let Some(Ok(_)) = body.frame().await {}
}

fn is_length_limit(e: &axum::Error) -> bool {
    let mut source: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(s) = source {
        if s.is::<http_body_util::LengthLimitError>() {
            return true;
        }
        source = s.source();
    }
    false
}
