//! `hairbake bench farm`: what the queue of record costs and what scale-out buys, side by side in
//! one run. Claim latency of a job frame with 100,000 frames queued, SQLite beside PostgreSQL;
//! then, on PostgreSQL, real processes (`serve --workers 0` and `hairbake worker`, this binary):
//! the time from a worker's `kill -9` to its bake running on another, and job frames per second
//! with 1, 2 and 3 workers on a file store (and, with `--s3`, with 2 workers on that S3 store).

use super::bench::BenchError;
use super::records::{BakeOutcome, FrameState, Job, Records, now_nanos};
use std::fmt::Write;
use std::io::BufRead;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Frames queued for the claim-latency rows.
const QUEUED: u32 = 100_000;
/// Claims timed per backend.
const CLAIMS: usize = 200;

fn message(e: impl std::fmt::Display) -> BenchError {
    BenchError::Message(e.to_string())
}

/// Median and 99th percentile of `xs`, milliseconds.
fn percentiles(mut xs: Vec<f64>) -> (f64, f64) {
    xs.sort_by(f64::total_cmp);
    let at = |q: f64| xs[((xs.len() - 1) as f64 * q).round() as usize] * 1e3;
    (at(0.5), at(0.99))
}

/// Fills `db` with one succeeded bake and `QUEUED` pending frames in `jobs` jobs, then times
/// `CLAIMS` claims (each finished at once): (seconds to queue them, median and p99 claim
/// milliseconds).
fn claim_latency(db: &dyn Records, jobs: u32) -> Result<(f64, f64, f64), BenchError> {
    db.submit("bench", "{}", 1).map_err(message)?;
    let claim = db.claim_bake("bench", now_nanos(), i64::MAX).map_err(message)?.ok_or_else(|| message("no bake to claim"))?;
    db.finish_bake(&claim, &BakeOutcome::Succeeded { seconds: 0.0 }).map_err(message)?;
    let t = Instant::now();
    for j in 0..jobs {
        let job = Job { id: format!("job{j:05}"), bake: "bench".into(), priority: 0, format: "png".into(), width: 8, height: 8 };
        db.insert_job(&job, 0..=QUEUED / jobs - 1).map_err(message)?;
    }
    let queued = t.elapsed().as_secs_f64();
    let mut times = Vec::with_capacity(CLAIMS);
    for _ in 0..CLAIMS {
        let t = Instant::now();
        let c = db.claim_frame("bench", now_nanos(), i64::MAX).map_err(message)?.ok_or_else(|| message("no frame to claim"))?;
        times.push(t.elapsed().as_secs_f64());
        db.finish_frame(&c, FrameState::Done, None).map_err(message)?;
    }
    let (median, p99) = percentiles(times);
    Ok((queued, median, p99))
}

/// A database of its own on the server `url` names, dropped with the guard.
struct BenchDatabase {
    admin: String,
    name: String,
    url: String,
}

impl BenchDatabase {
    /// A database named for this process and `tag`.
    fn create(database_url: &str, tag: &str) -> Result<BenchDatabase, BenchError> {
        let url = database_url;
        let name = format!("hairbake_bench_{}{tag}", std::process::id());
        let mut c = postgres::Client::connect(url, postgres::NoTls).map_err(|e| message(format!("connecting to {}: {e}", super::records::postgres::redacted(url))))?;
        // Two statements: CREATE DATABASE cannot share a query string (an implicit transaction).
        c.batch_execute(&format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)")).map_err(message)?;
        c.batch_execute(&format!("CREATE DATABASE {name}")).map_err(message)?;
        let (path, query) = url.split_once('?').map_or((url, None), |(p, q)| (p, Some(q)));
        let (base, _) = path.rsplit_once('/').ok_or_else(|| message("--database: a URL naming a database"))?;
        let url = format!("{base}/{name}{}", query.map_or(String::new(), |q| format!("?{q}")));
        Ok(BenchDatabase { admin: database_url.to_string(), url, name })
    }
}

impl Drop for BenchDatabase {
    fn drop(&mut self) {
        if let Ok(mut c) = postgres::Client::connect(&self.admin, postgres::NoTls) {
            let _ = c.batch_execute(&format!("DROP DATABASE IF EXISTS {} WITH (FORCE)", self.name));
        }
    }
}

/// A child process of this binary, killed when dropped.
struct Process(Child);

impl Drop for Process {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `hairbake ARGS` and returns it with its first line on stdout.
fn start(args: &[String]) -> Result<(Process, String), BenchError> {
    let exe = std::env::current_exe().map_err(message)?;
    let mut child = Command::new(exe).args(args).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().map_err(message)?;
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().expect("piped")).read_line(&mut line).map_err(message)?;
    let mut process = Process(child);
    if line.is_empty() {
        // It ended before saying it runs (its errors went nowhere: say how it ended).
        let status = process.0.wait().map_err(message)?;
        return Err(message(format!("hairbake {} ended before it ran ({status}); run it by hand to see why", args.first().map_or("", |a| a.as_str()))));
    }
    Ok((process, line))
}

/// Starts an API node alone (`serve --workers 0`) with `farm` flags; it and its address.
fn start_api(farm: Vec<String>) -> Result<(Process, String), BenchError> {
    let mut args = vec!["serve".to_string(), "--addr".into(), "127.0.0.1:0".into(), "--workers".into(), "0".into()];
    args.extend(farm);
    let (api, line) = start(&args)?;
    let addr = line.split("http://").nth(1).and_then(|r| r.split_whitespace().next()).ok_or_else(|| message(format!("the API node said {line:?}")))?.to_string();
    Ok((api, addr))
}

/// Submits `job` to the API node at `addr` and waits for it to succeed: the seconds it took.
fn time_job(addr: &str, job: &str) -> Result<f64, BenchError> {
    let t = Instant::now();
    let posted: serde_json::Value = super::client::request(addr, "POST", "/v1/jobs", &[("Content-Type", "application/json")], job.as_bytes())?.json()?;
    let job_id = posted["id"].as_str().unwrap_or_default().to_string();
    loop {
        let v: serde_json::Value = super::client::request(addr, "GET", &format!("/v1/jobs/{job_id}"), &[], b"")?.json()?;
        if v["state"] == "succeeded" {
            return Ok(t.elapsed().as_secs_f64());
        }
        if v["state"] == "failed" || t.elapsed() > Duration::from_secs(1800) {
            return Err(message(format!("job ended {}", v["state"])));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

pub fn farm_ladder(database: Option<&str>, s3: Option<&super::store::Location>, strands: u32, frames: u32, log: &dyn Fn(&str)) -> Result<String, BenchError> {
    let mut md = String::new();
    let dir = std::env::temp_dir().join(format!("hairbake-bench-farm-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).map_err(message)?;

    let mut rows = Vec::new();
    let mut kept = None;
    for jobs in [10, 1_000] {
        log(&format!("claim latency, SQLite, {jobs} jobs"));
        let sqlite = super::records::sqlite::Sqlite::open(&dir.join(format!("claims{jobs}.db")), Default::default()).map_err(message)?;
        rows.push((format!("SQLite (WAL, synchronous=FULL), {jobs} jobs"), Some(claim_latency(&sqlite, jobs)?)));
        match database {
            Some(url) => {
                log(&format!("claim latency, PostgreSQL, {jobs} jobs"));
                let db = BenchDatabase::create(url, "")?;
                let records = super::records::postgres::Postgres::open(&db.url, Default::default()).map_err(message)?;
                rows.push((format!("PostgreSQL 15 on loopback, {jobs} jobs"), Some(claim_latency(&records, jobs)?)));
                drop(records);
                kept = Some(db);
            }
            None => rows.push(("PostgreSQL: not measured, no --database".into(), None)),
        }
    }
    let _ = writeln!(md, "Claim of the next job frame (and its finish) with {QUEUED} frames pending, {CLAIMS} claims, this machine:\n");
    let _ = writeln!(md, "| records, jobs the frames are in | queueing {QUEUED} frames | claim, median | claim, p99 |");
    let _ = writeln!(md, "|---|---|---|---|");
    for (name, row) in rows {
        match row {
            Some((queued, median, p99)) => {
                let _ = writeln!(md, "| {name} | {queued:.2} s | {median:.2} ms | {p99:.2} ms |");
            }
            None => {
                let _ = writeln!(md, "| {name} | | | |");
            }
        }
    }
    let pg = kept.map(|db| (db, ()));
    let Some((db, _)) = pg else { return Ok(md) };
    // A fresh database for the processes (the claims above filled the first).
    drop(db);
    let db = BenchDatabase::create(database.expect("some"), "")?;
    let store = format!("file://{}", dir.join("store").display());
    let lease = 2.0;
    let farm_on = |db: &str, store: &str, data: &str| -> Vec<String> {
        ["--database", db, "--store", store, "--lease", &format!("{lease}"), "--data", &dir.join(data).display().to_string()]
            .iter()
            .map(|s| s.to_string())
            .collect()
    };
    let farm = |data: &str| farm_on(&db.url, &store, data);
    let (_api, addr) = start_api(farm("api"))?;
    let worker = |n: usize| -> Result<Process, BenchError> {
        let mut args = vec!["worker".to_string()];
        args.extend(farm(&format!("worker{n}")));
        Ok(start(&args)?.0)
    };
    let post = |path: &str, body: &str| -> Result<serde_json::Value, BenchError> {
        Ok(super::client::request(&addr, "POST", path, &[("Content-Type", "application/json")], body.as_bytes())?.json()?)
    };
    let get = |path: &str| -> Result<serde_json::Value, BenchError> { Ok(super::client::request(&addr, "GET", path, &[], b"")?.json()?) };
    let records = super::records::postgres::Postgres::open(&db.url, Default::default()).map_err(message)?;

    log("a worker's death");
    let bake = format!(
        r#"{{"scene": {{"hair": {{"groom": {{"strands": {strands}}}}}, "animation": {{"deform": {{"deformer": "bend", "amplitude": 0.5, "frames": {frames}}}}}}}, "rays": 64, "source": "raytrace"}}"#
    );
    let id = post("/v1/bakes", &bake)?["id"].as_str().unwrap_or_default().to_string();
    let first = worker(1)?;
    let deadline = Instant::now() + Duration::from_secs(120);
    let attempt = |records: &dyn Records| records.get(&id).ok().flatten().map_or(0, |r| r.attempt);
    while attempt(&records) < 1 {
        if Instant::now() > deadline {
            return Err(message("the first worker never claimed the bake"));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(200));
    let second = worker(2)?;
    drop(first);
    let killed = Instant::now();
    while attempt(&records) < 2 {
        if Instant::now() > deadline {
            return Err(message("the bake never ran again"));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let failover = killed.elapsed().as_secs_f64();
    while get(&format!("/v1/bakes/{id}"))?["state"] != "succeeded" {
        if Instant::now() > deadline + Duration::from_secs(300) {
            return Err(message("the bake never finished"));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    drop(second);
    let _ = writeln!(
        md,
        "\nA worker killed with `kill -9` while baking: its bake ran again on another worker (already running) {failover:.2} s later (lease {lease} s, renewed every {:.2} s; the wait is what was left of the lease plus one look for work).\n",
        lease / 3.0
    );

    let _ = writeln!(md, "| workers, store | {frames} job frames of the bent torus ({strands} strands), 320 x 240 PNG | frames per second | against 1 worker |");
    let _ = writeln!(md, "|---|---|---|---|");
    let (mut one, mut two) = (0.0, 0.0);
    for k in 1..=3usize {
        log(&format!("job frames, {k} workers"));
        let workers = (0..k).map(|n| worker(10 * k + n)).collect::<Result<Vec<_>, _>>()?;
        // A size of its own per row: no frame comes from the cache of an earlier row.
        let job = format!(r#"{{"bake": {bake}, "first": 0, "last": {}, "width": {}, "height": 240}}"#, frames - 1, 320 + k);
        let seconds = time_job(&addr, &job)?;
        drop(workers);
        let fps = frames as f64 / seconds;
        if k == 1 {
            one = fps;
        }
        if k == 2 {
            two = fps;
        }
        let _ = writeln!(md, "| {k}, file | {seconds:.2} s | {fps:.2} | {:.2}x |", fps / one);
    }
    drop(records);
    if let Some(s3) = s3 {
        // A farm of its own (records and store agree): its bake made first, untimed.
        log("job frames, 2 workers on S3");
        let db3 = BenchDatabase::create(database.expect("some"), "_s3")?;
        // A prefix of its own: nothing an earlier run left there is served from the cache.
        let own = format!("bench-{}-{}", std::process::id(), now_nanos());
        let s3 = match s3 {
            super::store::Location::S3 { bucket, prefix } if !prefix.is_empty() => format!("s3://{bucket}/{prefix}/{own}"),
            super::store::Location::S3 { bucket, .. } => format!("s3://{bucket}/{own}"),
            other => return Err(message(format!("--s3 {other}: not an S3 store"))),
        };
        let (_api3, addr3) = start_api(farm_on(&db3.url, &s3, "api-s3"))?;
        let workers = (0..2)
            .map(|n| {
                let mut args = vec!["worker".to_string()];
                args.extend(farm_on(&db3.url, &s3, &format!("worker-s3-{n}")));
                Ok(start(&args)?.0)
            })
            .collect::<Result<Vec<_>, BenchError>>()?;
        let ask = |method: &str, path: &str, body: &str| -> Result<serde_json::Value, BenchError> {
            Ok(super::client::request(&addr3, method, path, &[("Content-Type", "application/json")], body.as_bytes())?.json()?)
        };
        let id = ask("POST", "/v1/bakes", &bake)?["id"].as_str().unwrap_or_default().to_string();
        let t = Instant::now();
        while ask("GET", &format!("/v1/bakes/{id}"), "")?["state"] != "succeeded" {
            if t.elapsed() > Duration::from_secs(600) {
                return Err(message("the bake on S3 never finished"));
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let job = format!(r#"{{"bake": {bake}, "first": 0, "last": {}, "width": 324, "height": 240}}"#, frames - 1);
        let seconds = time_job(&addr3, &job)?;
        drop(workers);
        let fps = frames as f64 / seconds;
        let _ = writeln!(md, "| 2, S3 ({s3}) | {seconds:.2} s | {fps:.2} | {:.2}x ({:.2}x the file store's) |", fps / one, fps / two);
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(md)
}
