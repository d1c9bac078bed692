//! A small blocking HTTP/1.1 client for the `submit`, `status` and `fetch` commands (and the
//! service benchmark): one request per connection, `Content-Length` or chunked bodies. Plain
//! `http://` only, as the server listens on loopback.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::Duration;

/// What went wrong talking to a server.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("{url}: {reason}")]
    Url { url: String, reason: &'static str },
    #[error("connecting to {authority}: {source}")]
    Connect { authority: String, source: std::io::Error },
    #[error("{0}")]
    Io(#[from] std::io::Error),
    #[error("malformed response: {0}")]
    Malformed(&'static str),
    #[error("HTTP {status}: not JSON ({error}): {body}")]
    NotJson { status: u16, error: serde_json::Error, body: String },
    /// The server answered with a problem document.
    #[error("HTTP {status}: {detail}")]
    Problem { status: u16, detail: String },
}

/// A response: status, lower-cased headers, body.
#[derive(Debug)]
pub struct Response {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Response {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.iter().find(|(k, _)| k == name).map(|(_, v)| v.as_str())
    }

    /// The body as JSON, or the problem document's detail as an error.
    pub fn json(&self) -> Result<serde_json::Value, ClientError> {
        let v: serde_json::Value = serde_json::from_slice(&self.body).map_err(|error| ClientError::NotJson {
            status: self.status,
            error,
            body: String::from_utf8_lossy(&self.body).into_owned(),
        })?;
        if self.status >= 400 {
            return Err(ClientError::Problem { status: self.status, detail: v["detail"].as_str().unwrap_or("").to_string() });
        }
        Ok(v)
    }
}

/// `host:port` of an `http://host:port[/]` URL.
pub fn authority(url: &str) -> Result<String, ClientError> {
    let bad = |reason| ClientError::Url { url: url.to_string(), reason };
    let rest = url.strip_prefix("http://").ok_or_else(|| bad("only http:// URLs are supported"))?;
    let host = rest.trim_end_matches('/');
    if host.is_empty() || host.contains('/') {
        return Err(bad("expected http://host:port"));
    }
    Ok(if host.contains(':') { host.to_string() } else { format!("{host}:80") })
}

/// Sends one request and reads the whole response.
pub fn request(authority: &str, method: &str, path: &str, headers: &[(&str, &str)], body: &[u8]) -> Result<Response, ClientError> {
    let mut stream = TcpStream::connect(authority).map_err(|source| ClientError::Connect { authority: authority.to_string(), source })?;
    stream.set_read_timeout(Some(Duration::from_secs(600)))?;
    let mut head = format!("{method} {path} HTTP/1.1\r\nHost: {authority}\r\nConnection: close\r\nContent-Length: {}\r\n", body.len());
    for (k, v) in headers {
        head.push_str(&format!("{k}: {v}\r\n"));
    }
    head.push_str("\r\n");
    let sent = stream.write_all(head.as_bytes()).and_then(|()| stream.write_all(body));
    let mut raw = Vec::new();
    let read = stream.read_to_end(&mut raw);
    // A server may answer before the whole body is sent (a 413) and close: its answer, if it
    // arrived, is the response; otherwise the first error.
    if raw.is_empty() {
        sent?;
        read?;
    }
    parse(&raw)
}

/// The body of `POST /v1/bakes`: a scene (the built-in's name, or a scene document) and the
/// optional overrides; absent ones are left out, so the server's defaults apply.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BakeRequest {
    pub scene: serde_json::Value,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub strands: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rays: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub source: Option<crate::bake::Source>,
}

/// Submits a bake with an optional `Authorization` value; with `wait`, polls until it leaves
/// queued and running. Returns the bake's last state document.
pub fn submit(authority: &str, request: &BakeRequest, authorization: Option<&str>, wait: bool) -> Result<serde_json::Value, ClientError> {
    let mut headers = vec![("Content-Type", "application/json")];
    if let Some(a) = authorization {
        headers.push(("Authorization", a));
    }
    let body = serde_json::to_vec(request).expect("serialises");
    let mut v = self::request(authority, "POST", "/v1/bakes", &headers, &body)?.json()?;
    let id = v["id"].as_str().unwrap_or_default().to_string();
    while wait && matches!(v["state"].as_str(), Some("queued" | "running")) {
        std::thread::sleep(Duration::from_millis(200));
        v = self::request(authority, "GET", &format!("/v1/bakes/{id}"), &[], b"")?.json()?;
    }
    Ok(v)
}

/// The bytes of frame `frame` of bake `id` as `format` (png or exr), at the bake's size or the
/// one given.
pub fn frame(authority: &str, id: &str, frame: u32, format: &str, width: Option<u32>, height: Option<u32>) -> Result<Vec<u8>, ClientError> {
    let mut path = format!("/v1/bakes/{id}/frames/{frame}?format={format}");
    for (k, v) in [("width", width), ("height", height)] {
        if let Some(v) = v {
            path.push_str(&format!("&{k}={v}"));
        }
    }
    let r = self::request(authority, "GET", &path, &[], b"")?;
    if r.status != 200 {
        r.json()?;
        return Err(ClientError::Problem { status: r.status, detail: String::new() });
    }
    Ok(r.body)
}

/// Parses a whole HTTP/1.1 response.
pub fn parse(raw: &[u8]) -> Result<Response, ClientError> {
    let end = raw.windows(4).position(|w| w == b"\r\n\r\n").ok_or(ClientError::Malformed("truncated response"))?;
    let head = String::from_utf8_lossy(&raw[..end]).to_string();
    let mut lines = head.split("\r\n");
    let status = lines.next().and_then(|l| l.split(' ').nth(1)).and_then(|s| s.parse().ok()).ok_or(ClientError::Malformed("bad status line"))?;
    let headers: Vec<(String, String)> =
        lines.filter_map(|l| l.split_once(':').map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string()))).collect();
    let mut body = raw[end + 4..].to_vec();
    if headers.iter().any(|(k, v)| k == "transfer-encoding" && v.eq_ignore_ascii_case("chunked")) {
        body = dechunk(&body)?;
    }
    Ok(Response { status, headers, body })
}

fn dechunk(mut b: &[u8]) -> Result<Vec<u8>, ClientError> {
    let mut out = Vec::new();
    loop {
        let line = b.windows(2).position(|w| w == b"\r\n").ok_or(ClientError::Malformed("bad chunk"))?;
        let size = std::str::from_utf8(&b[..line]).ok().and_then(|s| usize::from_str_radix(s.trim(), 16).ok());
        let size = size.ok_or(ClientError::Malformed("bad chunk size"))?;
        b = &b[line + 2..];
        if size == 0 {
            return Ok(out);
        }
        if b.len() < size + 2 {
            return Err(ClientError::Malformed("truncated chunk"));
        }
        out.extend_from_slice(&b[..size]);
        b = &b[size + 2..];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_plain_and_chunked_responses() {
        let r = parse(b"HTTP/1.1 200 OK\r\nContent-Type: text/plain\r\nContent-Length: 2\r\n\r\nok").unwrap();
        assert_eq!((r.status, r.header("content-type"), &r.body[..]), (200, Some("text/plain"), &b"ok"[..]));
        let r = parse(b"HTTP/1.1 404 Not Found\r\nTransfer-Encoding: chunked\r\n\r\n3\r\nabc\r\n2\r\nde\r\n0\r\n\r\n").unwrap();
        assert_eq!((r.status, &r.body[..]), (404, &b"abcde"[..]));
        assert!(parse(b"HTTP/1.1 200").is_err());
        assert_eq!(authority("http://127.0.0.1:8080/").unwrap(), "127.0.0.1:8080");
        assert!(authority("https://x").is_err());
    }
}
