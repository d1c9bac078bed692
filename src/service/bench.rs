//! `hairbake bench service`: the cache-reuse benchmark, over loopback HTTP against a server in
//! this process (a fresh data directory): time to a shaded frame cold (bake + shade), from a
//! warm bake (shade only) and from the frame cache, then requests per second and latency
//! percentiles for cached frames and for re-shading with 1, 8 and 64 concurrent clients.

use std::fmt::Write;
use std::time::Instant;

/// Why the benchmark stopped.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error(transparent)]
    Client(#[from] super::client::ClientError),
    #[error("{0}")]
    Message(String),
}

pub fn service_ladder(strands: u32, log: &dyn Fn(&str)) -> Result<String, BenchError> {
    use super::client;
    let dir = std::env::temp_dir().join(format!("hairbake-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let server = super::Spawned::start(super::Config::new(dir.clone())).map_err(|e| BenchError::Message(format!("starting the server: {e}")))?;
    let addr = server.addr.to_string();
    let get = |path: &str| -> Result<(u16, f64), BenchError> {
        let t = Instant::now();
        let r = client::request(&addr, "GET", path, &[], b"")?;
        Ok((r.status, t.elapsed().as_secs_f64()))
    };
    let body = format!(r#"{{"scene": "furry-torus", "strands": {strands}, "source": "skin"}}"#);
    let mut md = String::new();

    log("cold frame");
    let t = Instant::now();
    let v = client::request(&addr, "POST", "/v1/bakes", &[("Content-Type", "application/json")], body.as_bytes())?.json()?;
    let id = v["id"].as_str().unwrap_or_default().to_string();
    loop {
        let v = client::request(&addr, "GET", &format!("/v1/bakes/{id}"), &[], b"")?.json()?;
        match v["state"].as_str() {
            Some("succeeded") => break,
            Some("queued" | "running") => std::thread::sleep(std::time::Duration::from_millis(5)),
            other => return Err(BenchError::Message(format!("bake ended {other:?}"))),
        }
    }
    let frame = |w: u32| format!("/v1/bakes/{id}/frames/0?width={w}&height={}", w * 3 / 4);
    let (status, _) = get(&frame(512))?;
    let cold = t.elapsed().as_secs_f64();
    if status != 200 {
        return Err(BenchError::Message(format!("frame: HTTP {status}")));
    }
    log("warm bake, new frame");
    let (_, warm) = get(&frame(511))?;
    log("cached frame");
    let cached = (0..5).map(|_| get(&frame(512)).map(|r| r.1)).collect::<Result<Vec<_>, _>>()?.into_iter().fold(f64::INFINITY, f64::min);
    let _ = writeln!(md, "Default groom at {strands} strands, skin source, 512 x 384 PNG frames, server and clients on one 2-core machine.\n");
    let _ = writeln!(md, "| path to a shaded frame | time | against the frame cache |");
    let _ = writeln!(md, "|---|---|---|");
    let _ = writeln!(md, "| cold: bake + shade + encode | {:.3} s | {:.0}x |", cold, cold / cached);
    let _ = writeln!(md, "| warm bake: shade + encode | {:.3} s | {:.0}x |", warm, warm / cached);
    let _ = writeln!(md, "| frame cache | {:.2} ms | 1x |", cached * 1e3);

    let load = |clients: usize, per_client: usize, path_of: &(dyn Fn(usize, usize) -> String + Sync)| -> Result<(f64, f64, f64), BenchError> {
        let t = Instant::now();
        let lat: Vec<f64> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..clients)
                .map(|c| {
                    s.spawn(move || {
                        let r = (0..per_client).map(|k| get(&path_of(c, k)).map(|r| r.1)).collect::<Result<Vec<f64>, BenchError>>();
                        count_thread_cpu();
                        r
                    })
                })
                .collect();
            gather(handles)
        })?;
        Ok(rate_and_percentiles(lat, t.elapsed().as_secs_f64()))
    };
    let _ = writeln!(md, "\n| load | clients | requests/s | p50 | p99 |");
    let _ = writeln!(md, "|---|---|---|---|---|");
    for clients in [1usize, 8, 64] {
        log(&format!("cached frames, {clients} clients"));
        let per = (640 / clients).max(10);
        let (rps, p50, p99) = load(clients, per, &|_, _| frame(512))?;
        let _ = writeln!(md, "| cached frame | {clients} | {rps:.0} | {:.2} ms | {:.2} ms |", p50 * 1e3, p99 * 1e3);
    }
    // Thumbnails at 64 clients, closed loop, with the load generator's own CPU share: over
    // keep-alive connections (as load tools and HTTP libraries with a pool send them), and
    // with a new connection for every request.
    // One table row of a load run at 64 clients, with the clients' share of the cores.
    let mut row_with_share = |what: &str, run: &dyn Fn() -> Result<(f64, f64, f64), BenchError>| -> Result<(), BenchError> {
        let cpu_before = CLIENT_CPU.load(std::sync::atomic::Ordering::Relaxed);
        let t = Instant::now();
        let (rps, p50, p99) = run()?;
        let share = client_share(cpu_before, t.elapsed().as_secs_f64());
        let _ = writeln!(md, "| {what} | 64 | {rps:.0} | {:.2} ms | {:.2} ms (clients used {:.0} % of the 2 cores) |", p50 * 1e3, p99 * 1e3, 100.0 * share);
        Ok(())
    };
    let thumb = format!("/v1/bakes/{id}/frames/0?width=160&height=120");
    get(&thumb)?;
    log("cached thumbnails, 64 keep-alive connections");
    row_with_share("cached 160 x 120 thumbnail, keep-alive", &|| keep_alive_load(&addr, &thumb, 64, 400))?;
    log("cached thumbnails, 64 clients, a connection per request");
    row_with_share("cached 160 x 120 thumbnail, a connection per request", &|| load(64, 100, &|_, _| thumb.clone()))?;
    // 1024 x 768 PNGs at an open-loop rate of 500 requests/s: latency from when each request
    // was due, so a server that falls behind is charged for the queue (no coordinated omission).
    log("cached 1024 x 768 frames, open loop at 500 requests/s");
    let big = format!("/v1/bakes/{id}/frames/0?width=1024&height=768");
    get(&big)?;
    row_with_share("cached 1024 x 768, open loop at 500/s", &|| open_loop(&addr, &big, 500.0, 1000, 64))?;
    // Re-shading: every request a frame size not seen before (the bake is warm).
    // Resident memory is sampled after each round: re-shading at full concurrency twice must
    // leave it where the first time did.
    let counter = std::sync::atomic::AtomicUsize::new(0);
    let mut resident = vec![("before re-shading".to_string(), sample_rss_kib())];
    for (round, clients) in [1usize, 8, 64, 64].into_iter().enumerate() {
        log(&format!("re-shading, {clients} clients"));
        let per = (64 / clients).max(1);
        let next = |_: usize, _: usize| {
            let k = counter.fetch_add(1, std::sync::atomic::Ordering::Relaxed) as u32;
            format!("/v1/bakes/{id}/frames/0?width={}&height=96", 128 + k)
        };
        let (rps, p50, p99) = load(clients, per, &next)?;
        let again = if round == 3 { ", again" } else { "" };
        let _ = writeln!(md, "| re-shade (128 x 96){again} | {clients} | {rps:.1} | {:.0} ms | {:.0} ms |", p50 * 1e3, p99 * 1e3);
        resident.push((format!("after {clients} client(s){again}"), sample_rss_kib()));
    }
    let resident: Vec<String> = resident.iter().map(|(when, kib)| format!("{} MiB {when}", kib / 1024)).collect();
    let _ = writeln!(md, "\nResident memory of the process (server and clients): {}.", resident.join(", "));
    let _ = server.stop();
    let _ = std::fs::remove_dir_all(&dir);
    Ok(md)
}

/// CPU time of the finished client threads, microseconds (`count_thread_cpu`).
static CLIENT_CPU: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Adds this thread's CPU time (user + system, `getrusage(RUSAGE_THREAD)`) to `CLIENT_CPU`.
fn count_thread_cpu() {
    // SAFETY: getrusage writes into the zeroed struct it is given and reads nothing else.
    let usage = unsafe {
        let mut usage: libc::rusage = std::mem::zeroed();
        if libc::getrusage(libc::RUSAGE_THREAD, &mut usage) != 0 {
            return;
        }
        usage
    };
    let micros = |t: libc::timeval| t.tv_sec as u64 * 1_000_000 + t.tv_usec as u64;
    CLIENT_CPU.fetch_add(micros(usage.ru_utime) + micros(usage.ru_stime), std::sync::atomic::Ordering::Relaxed);
}

/// The clients' share of the machine's cores since `before` over `wall` seconds.
fn client_share(before: u64, wall: f64) -> f64 {
    let seconds = CLIENT_CPU.load(std::sync::atomic::Ordering::Relaxed).saturating_sub(before) as f64 / 1e6;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
    seconds / (wall * cores)
}

/// `total` GETs of `path` due at `rate` a second, sent by `workers` threads as they fall due;
/// each one's latency runs from when it was due. Returns (requests/s achieved, p50, p99).
fn open_loop(addr: &str, path: &str, rate: f64, total: usize, workers: usize) -> Result<(f64, f64, f64), BenchError> {
    let start = Instant::now() + std::time::Duration::from_millis(20);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let latencies: Vec<f64> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..workers)
            .map(|_| {
                s.spawn(|| {
                    let mut out = Vec::new();
                    loop {
                        let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        if k >= total {
                            break;
                        }
                        let due = start + std::time::Duration::from_secs_f64(k as f64 / rate);
                        if let Some(wait) = due.checked_duration_since(Instant::now()) {
                            std::thread::sleep(wait);
                        }
                        let r = super::client::request(addr, "GET", path, &[], b"")?;
                        if r.status != 200 {
                            return Err(BenchError::Message(format!("open loop: HTTP {}", r.status)));
                        }
                        out.push(Instant::now().duration_since(due).as_secs_f64());
                    }
                    count_thread_cpu();
                    Ok(out)
                })
            })
            .collect();
        gather(handles)
    })?;
    Ok(rate_and_percentiles(latencies, start.elapsed().as_secs_f64()))
}

/// `clients` keep-alive connections each sending `per_client` GETs of `path`, one after the
/// other, all driven from one thread (a tokio current-thread runtime, as load tools such as
/// wrk drive a server: no thread per client, no connect per request). Returns (requests/s,
/// p50, p99).
fn keep_alive_load(addr: &str, path: &str, clients: usize, per_client: usize) -> Result<(f64, f64, f64), BenchError> {
    let runtime = tokio::runtime::Builder::new_current_thread().enable_io().enable_time().build().map_err(|e| BenchError::Message(format!("load runtime: {e}")))?;
    let t = Instant::now();
    let latencies = std::thread::scope(|s| {
        s.spawn(|| {
            let per_connection = (0..clients).map(|_| async {
                let mut connection = KeepAlive::open(addr, path).await?;
                let mut out = Vec::with_capacity(per_client);
                for _ in 0..per_client {
                    let t = Instant::now();
                    // A server that stops answering ends the benchmark instead of hanging it.
                    let status = tokio::time::timeout(std::time::Duration::from_secs(30), connection.get())
                        .await
                        .map_err(|_| BenchError::Message("keep-alive load: no answer within 30 s".into()))??;
                    if status != 200 {
                        return Err(BenchError::Message(format!("keep-alive load: HTTP {status}")));
                    }
                    out.push(t.elapsed().as_secs_f64());
                }
                Ok(out)
            });
            let all = runtime.block_on(futures_util::future::join_all(per_connection));
            count_thread_cpu();
            all.into_iter().collect::<Result<Vec<Vec<f64>>, BenchError>>()
        })
        .join()
        .unwrap_or_else(|_| Err(BenchError::Message("load generator panicked".into())))
    })?;
    Ok(rate_and_percentiles(latencies.into_iter().flatten().collect(), t.elapsed().as_secs_f64()))
}

/// One keep-alive HTTP/1.1 connection sending the same GET again and again; it reads answers
/// framed by `Content-Length` (the frame routes send it).
struct KeepAlive {
    stream: tokio::net::TcpStream,
    request: Vec<u8>,
    buf: Vec<u8>,
}

impl KeepAlive {
    async fn open(addr: &str, path: &str) -> Result<KeepAlive, BenchError> {
        let stream = tokio::net::TcpStream::connect(addr).await.map_err(|e| BenchError::Message(format!("connecting to {addr}: {e}")))?;
        let _ = stream.set_nodelay(true);
        let request = format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\n\r\n").into_bytes();
        Ok(KeepAlive { stream, request, buf: Vec::with_capacity(1 << 16) })
    }

    /// Sends the request and reads its whole answer; the status.
    async fn get(&mut self) -> Result<u16, BenchError> {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let io = |e: std::io::Error| BenchError::Message(format!("keep-alive connection: {e}"));
        self.stream.write_all(&self.request).await.map_err(io)?;
        self.buf.clear();
        let (status, total) = loop {
            if let Some(end) = self.buf.windows(4).position(|w| w == b"\r\n\r\n") {
                let response = super::client::parse(&self.buf[..end + 4]).map_err(|e| BenchError::Message(e.to_string()))?;
                let length = response.header("content-length").and_then(|v| v.parse::<usize>().ok());
                let length = length.ok_or_else(|| BenchError::Message("keep-alive load: an answer without Content-Length".into()))?;
                break (response.status, end + 4 + length);
            }
            if self.stream.read_buf(&mut self.buf).await.map_err(io)? == 0 {
                return Err(BenchError::Message("keep-alive load: the server closed the connection".into()));
            }
        };
        while self.buf.len() < total {
            if self.stream.read_buf(&mut self.buf).await.map_err(io)? == 0 {
                return Err(BenchError::Message("keep-alive load: the server closed the connection mid-answer".into()));
            }
        }
        Ok(status)
    }
}

/// (requests a second over `wall`, p50, p99) of `latencies`, seconds; zeros for none.
fn rate_and_percentiles(mut latencies: Vec<f64>, wall: f64) -> (f64, f64, f64) {
    if latencies.is_empty() {
        return (0.0, 0.0, 0.0);
    }
    latencies.sort_by(f64::total_cmp);
    let pct = |p: f64| latencies[((latencies.len() as f64 - 1.0) * p).round() as usize];
    (latencies.len() as f64 / wall.max(1e-9), pct(0.5), pct(0.99))
}

/// Joins scoped client threads and gathers their latencies (a panicked client is an error).
fn gather<'s>(handles: Vec<std::thread::ScopedJoinHandle<'s, Result<Vec<f64>, BenchError>>>) -> Result<Vec<f64>, BenchError> {
    let per_client = handles.into_iter().map(|h| h.join().unwrap_or_else(|_| Err(BenchError::Message("client panicked".into())))).collect::<Result<Vec<_>, _>>()?;
    Ok(per_client.into_iter().flatten().collect())
}

/// What the process holds, sampled during a soak.
#[derive(Clone, Copy, Debug, Default)]
struct Sample {
    seconds: f64,
    rss_kib: u64,
    fds: usize,
    db_bytes: u64,
    stored_bytes: u64,
    /// The server's frames in memory and warm sessions (its `/metrics`), bytes.
    hot_bytes: u64,
    warm_bytes: u64,
}

/// This process's resident memory, KiB (0 where /proc is not there).
fn sample_rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmRSS:")).and_then(|l| l.split_whitespace().nth(1)?.parse().ok()))
        .unwrap_or(0)
}

fn sample(dir: &std::path::Path, addr: &str, started: Instant) -> Sample {
    let rss_kib = sample_rss_kib();
    let fds = std::fs::read_dir("/proc/self/fd").map_or(0, |d| d.count());
    let size = |p: std::path::PathBuf| std::fs::metadata(p).map_or(0, |m| m.len());
    let db_bytes = size(dir.join("hairbake.db")) + size(dir.join("hairbake.db-wal"));
    let dir_bytes = |d: std::path::PathBuf| std::fs::read_dir(d).map_or(0, |e| e.flatten().filter_map(|e| e.metadata().ok()).map(|m| m.len()).sum::<u64>());
    let stored_bytes = dir_bytes(dir.join("bakes")) + dir_bytes(dir.join("frames")) + dir_bytes(dir.join("inputs"));
    let metrics = super::client::request(addr, "GET", "/metrics", &[], b"").map(|r| String::from_utf8_lossy(&r.body).into_owned()).unwrap_or_default();
    let gauge = |name: &str| metrics.lines().find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse::<u64>().ok()).unwrap_or(0);
    let (hot_bytes, warm_bytes) = (gauge("hairbake_hot_frame_bytes"), gauge("hairbake_warm_session_bytes"));
    Sample { seconds: started.elapsed().as_secs_f64(), rss_kib, fds, db_bytes, stored_bytes, hot_bytes, warm_bytes }
}

/// `hairbake bench soak`: `clients` threads drive a server in this process (a fresh data
/// directory, a 64 MiB frame cache) with a fixed rotation of work for `duration`: submit one of
/// 40 small bakes, cancel one, fetch frames of finished bakes at sizes that keep the cache
/// evicting, post two-frame jobs, read statuses and job lists. Samples what the process holds
/// every tenth of the time; reports the first and last samples and the answers by status.
pub fn soak(duration: std::time::Duration, clients: usize, log: &dyn Fn(&str)) -> Result<String, BenchError> {
    use super::client;
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    let dir = std::env::temp_dir().join(format!("hairbake-soak-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let config = super::Config { frame_cache_bytes: 64 << 20, ..super::Config::new(dir.clone()) };
    let server = super::Spawned::start(config).map_err(|e| BenchError::Message(format!("starting the server: {e}")))?;
    let addr = server.addr.to_string();
    let started = Instant::now();
    let mut samples = vec![sample(&dir, &addr, started)];
    let stop = AtomicBool::new(false);
    let statuses: std::sync::Mutex<std::collections::BTreeMap<u16, u64>> = Default::default();
    let requests = AtomicU64::new(0);
    let json = [("Content-Type", "application/json")];
    let bake = |k: usize| format!(r#"{{"scene": {{"hair": {{"groom": {{"strands": {}}}}}, "animation": {{"deform": {{"deformer": "bend", "amplitude": 0.3, "frames": 4}}}}}}, "source": "skin"}}"#, 200 + (k % 40));
    std::thread::scope(|s| -> Result<(), BenchError> {
        let workers: Vec<_> = (0..clients)
            .map(|c| {
                let (addr, stop, statuses, requests, bake) = (&addr, &stop, &statuses, &requests, &bake);
                s.spawn(move || -> Result<(), BenchError> {
                    let mut ids: Vec<String> = Vec::new();
                    let mut iteration = 0usize;
                    while !stop.load(Ordering::Relaxed) {
                        // Every client goes through every kind of request, offset by its index.
                        iteration += 1;
                        let k = iteration * clients + c;
                        let r = match (iteration + c) % 8 {
                            0 | 1 => {
                                let r = client::request(addr, "POST", "/v1/bakes", &json, bake(k).as_bytes())?;
                                // The 40 bakes' ids, once each (a list of every answer's id grew the
                                // process by some 20 bytes an answer, which the samples then showed).
                                if let Some(id) = r.json().ok().and_then(|v| v["id"].as_str().map(str::to_string)) {
                                    if !ids.contains(&id) {
                                        ids.push(id);
                                    }
                                }
                                r
                            }
                            2 => match ids.get(k % ids.len().max(1)) {
                                Some(id) if iteration % 3 == 0 => client::request(addr, "DELETE", &format!("/v1/bakes/{id}"), &[], b"")?,
                                Some(id) => client::request(addr, "GET", &format!("/v1/bakes/{id}"), &[], b"")?,
                                None => client::request(addr, "GET", "/healthz", &[], b"")?,
                            },
                            3 => {
                                let body = format!(r#"{{"bake": {}, "first": {}, "last": {}, "width": 48, "height": 36, "priority": {}}}"#, bake(k), k % 2, k % 2 + 1, k % 3);
                                client::request(addr, "POST", "/v1/jobs", &json, body.as_bytes())?
                            }
                            4 => client::request(addr, "GET", "/v1/jobs?limit=20", &[], b"")?,
                            _ => match ids.get(k % ids.len().max(1)) {
                                Some(id) => {
                                    let w = 32 + (k * 7) % 129;
                                    client::request(addr, "GET", &format!("/v1/bakes/{id}/frames/{}?width={w}&height={}", k % 4, w * 3 / 4), &[], b"")?
                                }
                                None => client::request(addr, "GET", "/readyz", &[], b"")?,
                            },
                        };
                        requests.fetch_add(1, Ordering::Relaxed);
                        *statuses.lock().unwrap_or_else(|e| e.into_inner()).entry(r.status).or_default() += 1;
                        if r.status >= 500 && r.status != 503 {
                            return Err(BenchError::Message(format!("HTTP {} on a soak request: {}", r.status, String::from_utf8_lossy(&r.body))));
                        }
                    }
                    Ok(())
                })
            })
            .collect();
        let tenth = duration / 10;
        for i in 1..=10 {
            std::thread::sleep(tenth);
            let now = sample(&dir, &addr, started);
            log(&format!(
                "{:.0} s: {} requests, RSS {} MiB (frames in memory {} MiB, warm sessions {} MiB), {} descriptors, database {} KiB",
                now.seconds,
                requests.load(Ordering::Relaxed),
                now.rss_kib / 1024,
                now.hot_bytes >> 20,
                now.warm_bytes >> 20,
                now.fds,
                now.db_bytes / 1024
            ));
            samples.push(now);
            if i == 10 {
                stop.store(true, Ordering::Relaxed);
            }
        }
        for w in workers {
            w.join().unwrap_or_else(|_| Err(BenchError::Message("client panicked".into())))?;
        }
        Ok(())
    })?;
    let (first, last) = (samples[1], *samples.last().unwrap_or(&samples[0]));
    let max_rss = samples.iter().map(|s| s.rss_kib).max().unwrap_or(0);
    let mut md = String::new();
    let _ = writeln!(md, "{clients} clients for {:.0} s against one server in this process (2 cores), {} requests.\n", duration.as_secs_f64(), requests.load(Ordering::Relaxed));
    let _ = writeln!(md, "| at | RSS | of which frames in memory, warm sessions | open descriptors | database | bakes, frames, inputs |");
    let _ = writeln!(md, "|---|---|---|---|---|---|");
    for s in [samples[0], first, last] {
        let (rss, hot, warm) = (s.rss_kib / 1024, s.hot_bytes >> 20, s.warm_bytes >> 20);
        let _ = writeln!(md, "| {:.0} s | {rss} MiB | {hot} MiB, {warm} MiB | {} | {} KiB | {} KiB |", s.seconds, s.fds, s.db_bytes / 1024, s.stored_bytes / 1024);
    }
    let _ = writeln!(md, "\nLargest RSS sampled: {} MiB. Answers by status: {}.", max_rss / 1024, statuses.lock().unwrap_or_else(|e| e.into_inner()).iter().map(|(s, n)| format!("{s}: {n}")).collect::<Vec<_>>().join(", "));
    let _ = server.stop();
    let _ = std::fs::remove_dir_all(&dir);
    Ok(md)
}
