//! The web viewer (`GET /`): one page, its script and its style, plain HTML, CSS and JavaScript
//! embedded in the binary at build time (no build step, nothing fetched from elsewhere), with
//! the scene schema the page checks a scene against before it sends it. The page talks to the
//! API of the same server (`api`): submit, watch the event stream, look at frames, list bakes
//! and jobs.
//!
//! Served with a Content-Security-Policy that allows only this origin (and `blob:` images: the
//! frames are fetched with the bearer token and shown from blobs), so the page cannot be made to
//! load or send anything elsewhere; never cached by the browser past a revalidation (the build
//! may change).

use axum::http::header;
use axum::response::{IntoResponse, Response};

pub const PAGE: &str = include_str!("viewer/index.html");
pub const SCRIPT: &str = include_str!("viewer/viewer.js");
pub const STYLE: &str = include_str!("viewer/viewer.css");
/// `proto/scene.schema.json`, as `hairbake schema` prints it (a test keeps the file current).
pub const SCHEMA: &str = include_str!("../../proto/scene.schema.json");

const POLICY: &str = "default-src 'self'; img-src 'self' blob:; object-src 'none'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

/// An embedded file as `content_type`.
pub fn asset(body: &'static str, content_type: &'static str) -> Response {
    ([(header::CONTENT_TYPE, content_type), (header::CACHE_CONTROL, "no-cache"), (header::X_CONTENT_TYPE_OPTIONS, "nosniff")], body).into_response()
}

/// The page, marked with whether the server asks for a bearer token (the page then asks for it
/// once and keeps it for the tab).
pub fn page(token_required: bool) -> Response {
    let body = PAGE.replacen("<body>", if token_required { "<body data-token=\"required\">" } else { "<body data-token=\"none\">" }, 1);
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (header::CACHE_CONTROL, "no-cache"),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
            (header::CONTENT_SECURITY_POLICY, POLICY),
            (header::REFERRER_POLICY, "no-referrer"),
        ],
        body,
    )
        .into_response()
}
