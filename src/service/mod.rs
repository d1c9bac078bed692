//! The bake service: a small HTTP endpoint that queues bakes and serves shaded frames from them.
//! The only place that knows HTTP and async.
//!
//! - `api`: the routes (`/v1/bakes`, frames, health) and their RFC 9457 problem documents.
//! - `records`: the queue of record (SQLite by default, PostgreSQL for many nodes), leases.
//! - `store`: the records and the content-addressed files.
//! - `client`: the small blocking HTTP client of the CLI and the benchmark.
//! - `bench`: `hairbake bench service`, the cache-reuse and load benchmark; `farm_bench`:
//!   `hairbake bench farm`, claim latency and scale-out over real processes.
//!
//! Bakes and frames go through the library's one recipe (`pipeline::Session`); nothing here
//! plans, chooses a source or poses on its own.
//!
//! CPU work never runs on the async workers: bakes run one at a time on a dedicated worker
//! thread (each bake is itself parallel over rayon), frames on tokio's blocking pool. A bake's id
//! is the blake3 of its normalised request (with `CODE`, the hash of the sources that bake and
//! draw), so identical requests share one bake. Accepted bakes are in the records before the
//! response is sent, and the records are the queue: workers claim bakes and job frames there
//! under a lease they renew (`records`), so work whose worker died goes back to the queue; a
//! server alone on SQLite expires its last life's leases at start. An accepted bake is never
//! lost and a finished one never redone.

pub mod api;
pub mod bench;
pub mod client;
pub mod farm_bench;
pub mod listen;
pub mod lru;
pub mod objects;
pub mod records;
pub mod store;
pub mod viewer;

use crate::pipeline::{BakeOptions, Planning, Session};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use store::{BakeClaim, BakeOutcome, FrameClaim, FrameState, Renewal, Store, StoreError};

/// Limits and places of a server.
#[derive(Clone)]
pub struct Config {
    /// Directory of the database and the store.
    pub data: PathBuf,
    /// Bakes waiting at most; more are refused with 429.
    pub queue_capacity: usize,
    /// Largest request body, bytes.
    pub max_body: usize,
    /// Largest strand count a request may ask for.
    pub max_strands: u32,
    /// Largest frame side a request may ask for, pixels.
    pub max_frame_side: u32,
    /// Bearer token every mutating request (POST, DELETE) must carry, if set. Never logged.
    pub token: Option<String>,
    /// Bytes of files kept on local disk: cached frames (evicted least recently used first
    /// beyond it); with a shared `store`, everything cached from it.
    pub frame_cache_bytes: u64,
    /// Directory that file references in requested scenes must stay inside (relative paths
    /// start there; no `..`, no absolute path or symlink leading out). None: files refused.
    pub files: Option<PathBuf>,
    /// Largest file a scene may reference, bytes.
    pub max_file_bytes: u64,
    /// Largest strands x control points per strand a request may ask for.
    pub max_control_points: u64,
    /// Event streams open at most; more are refused with 503 and `Retry-After`.
    pub max_streams: usize,
    /// Timeouts, the connection cap and the shutdown deadline (`listen`).
    pub limits: listen::Limits,
    /// Bytes the sessions kept warm for their next frames may hold (least recently used
    /// dropped first); a session over it is not kept.
    pub warm_bytes: u64,
    /// Bytes of the frames answered lately kept in memory (least recently used dropped first).
    pub hot_frame_bytes: u64,
    /// KiB of cached frames read and sent at once; beyond, 503 with `Retry-After`.
    pub max_hit_kib: u32,
    /// Pixels of the frame renders waiting and running at once; beyond, 503 with `Retry-After`
    /// (a single frame larger than this still runs, alone).
    pub max_render_pixels: u64,
    /// Finished jobs, Idempotency-Keys and failed or canceled bakes older than this are
    /// forgotten (`Store::collect`, at start and every hour).
    pub retain: std::time::Duration,
    /// Where the records live: SQLite in `data` (the default) or PostgreSQL.
    pub database: store::Database,
    /// How long a claim on a bake or frame lasts without a renewal (renewed every third of it):
    /// a worker killed or frozen for longer loses its work to another.
    pub lease: std::time::Duration,
    /// The shared tier of the bakes, inputs and frames that every process of a farm reads
    /// (`objects`: a directory or an S3 bucket; None: the files are inside `data` alone).
    /// Content-addressed, written whole.
    pub store: Option<store::Location>,
    /// Whether this process runs the bake and job workers (`hairbake serve --workers 0`: the API
    /// alone; frames asked for over HTTP are still rendered here).
    pub workers: bool,
    /// Bakes and job frames this process's workers run at once (each bake still uses every
    /// core through rayon: more than one pays off only where a bake leaves cores idle).
    pub concurrency: usize,
}

impl std::fmt::Debug for Config {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.debug_struct("Config")
            .field("data", &self.data)
            .field("queue_capacity", &self.queue_capacity)
            .field("max_body", &self.max_body)
            .field("max_strands", &self.max_strands)
            .field("max_frame_side", &self.max_frame_side)
            .field("frame_cache_bytes", &self.frame_cache_bytes)
            .field("files", &self.files)
            .field("max_file_bytes", &self.max_file_bytes)
            .field("max_control_points", &self.max_control_points)
            .field("max_streams", &self.max_streams)
            .field("limits", &self.limits)
            .field("warm_bytes", &self.warm_bytes)
            .field("hot_frame_bytes", &self.hot_frame_bytes)
            .field("max_hit_kib", &self.max_hit_kib)
            .field("max_render_pixels", &self.max_render_pixels)
            .field("retain", &self.retain)
            .field("database", &match &self.database {
                store::Database::Sqlite => "sqlite".to_string(),
                store::Database::Postgres(url) => records::postgres::redacted(url),
            })
            .field("lease", &self.lease)
            .field("store", &self.store.as_ref().map(|s| s.to_string()))
            .field("workers", &self.workers)
            .field("concurrency", &self.concurrency)
            // The token itself is never printed.
            .field("token", &self.token.as_ref().map(|_| "<redacted>"))
            .finish()
    }
}

/// A configuration the service refuses to run with.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum ConfigError {
    #[error("the bearer token must be at least 16 characters")]
    ShortToken,
    #[error("--addr {0}: serving beyond loopback needs a bearer token (--token-file or $HAIRBAKE_TOKEN)")]
    OpenBeyondLoopback(std::net::SocketAddr),
    #[error("--files {0}: not a directory")]
    FilesNotADirectory(String),
}

impl Config {
    /// Checks the configuration for serving on `addr`: a token of at least 16 characters if any,
    /// one at all beyond loopback, and an existing `files` directory.
    pub fn check(&self, addr: std::net::SocketAddr) -> Result<(), ConfigError> {
        if self.token.as_ref().is_some_and(|t| t.len() < 16) {
            return Err(ConfigError::ShortToken);
        }
        if !addr.ip().is_loopback() && self.token.is_none() {
            return Err(ConfigError::OpenBeyondLoopback(addr));
        }
        if let Some(f) = self.files.as_ref().filter(|f| !f.is_dir()) {
            return Err(ConfigError::FilesNotADirectory(f.display().to_string()));
        }
        Ok(())
    }

    pub fn new(data: PathBuf) -> Self {
        Config {
            data,
            queue_capacity: 64,
            max_body: 1 << 20,
            max_strands: 500_000,
            max_frame_side: 4096,
            token: None,
            frame_cache_bytes: 2 << 30,
            files: None,
            max_file_bytes: 1 << 30,
            max_control_points: 10_000_000,
            max_streams: 256,
            limits: listen::Limits::default(),
            warm_bytes: 1 << 30,
            hot_frame_bytes: 256 << 20,
            max_hit_kib: 512 << 10,
            max_render_pixels: 4 * 4096 * 4096,
            retain: std::time::Duration::from_secs(30 * 24 * 3600),
            database: store::Database::Sqlite,
            lease: std::time::Duration::from_secs(30),
            store: None,
            workers: true,
            concurrency: 1,
        }
    }
}

/// Progress of a bake this process runs.
#[derive(Default)]
pub struct Progress {
    pub done: AtomicU64,
    pub total: AtomicU64,
    /// Stops the bake (a DELETE, shutdown, or a lost lease); whether it then ends canceled or
    /// queued again is the records' decision (`BakeOutcome::Stopped`).
    pub cancel: AtomicBool,
}

/// Shared state of a server.
/// Environment plans kept in memory (each two cube maps: 40 KiB at the default 8/16, 1.5 MiB at
/// the largest the planner picks, 64/128, so at most some 25 MiB, outside `warm_bytes`).
const PLAN_CACHE_ENTRIES: usize = 16;

pub struct Shared {
    pub config: Config,
    pub store: Store,
    /// This process's name in the records' leases: host, pid and start time.
    pub owner: String,
    /// The bakes this process runs, with the claims they run under.
    running: Mutex<HashMap<String, (BakeClaim, Arc<Progress>)>>,
    /// The job frames this process renders, by their claims.
    frames: Mutex<Vec<FrameClaim>>,
    stopping: AtomicBool,
    /// Stops the lease keeper (after the workers, in `finish`).
    keeper_stop: AtomicBool,
    pub metrics: Metrics,
    /// Recently used sessions (scene, plan, prefiltered environment, bake), by bake id: a
    /// re-shade then costs only the shading (`Config::warm_bytes`, least recently used
    /// dropped first).
    pub(crate) warm: Mutex<lru::Lru<Arc<Session>>>,
    /// The environment halves of the last few plans (probes and prefiltered maps): a session
    /// built again for a bake whose session was dropped, or for another bake under the same
    /// environment and shading, skips them.
    pub(crate) plans: crate::plan::cache::Memory,
    /// Frames answered lately, in memory (`Config::hot_frame_bytes`): a hit on one costs no
    /// trip to the blocking pool, no file read and no checksum.
    pub(crate) hot: Mutex<lru::Lru<axum::body::Bytes>>,
    /// The parsed requests of bakes read as succeeded, by id, with `Store::unsettled` at the
    /// time of reading: valid while it has not moved (bounded; cleared when full).
    ready: Mutex<HashMap<String, (u64, Arc<BakeJob>)>>,
    /// Open event streams (capped at `Config::max_streams`).
    pub(crate) streams: AtomicUsize,
    /// KiB of cached frames being read and sent (`Config::max_hit_kib` permits).
    pub(crate) hit_budget: Arc<tokio::sync::Semaphore>,
    /// Pixels of the renders waiting and running (`Config::max_render_pixels`).
    pub(crate) render_pixels: Admission,
}

/// Admission of work by its cost against a budget: admitted while the admitted total stays
/// within it, and always when nothing else is admitted (so that one piece larger than the
/// budget runs alone rather than never).
pub struct Admission {
    budget: u64,
    admitted: Arc<Mutex<u64>>,
}

/// An admitted cost, given back when dropped.
pub struct Admitted {
    cost: u64,
    admitted: Arc<Mutex<u64>>,
}

impl Admission {
    pub fn new(budget: u64) -> Self {
        Admission { budget, admitted: Arc::new(Mutex::new(0)) }
    }

    pub fn admit(&self, cost: u64) -> Option<Admitted> {
        let mut total = self.admitted.lock().unwrap_or_else(|e| e.into_inner());
        if *total > 0 && total.saturating_add(cost) > self.budget {
            return None;
        }
        *total += cost;
        Some(Admitted { cost, admitted: self.admitted.clone() })
    }

    /// The cost admitted now.
    pub fn admitted(&self) -> u64 {
        *self.admitted.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl Drop for Admitted {
    fn drop(&mut self) {
        let mut total = self.admitted.lock().unwrap_or_else(|e| e.into_inner());
        *total -= self.cost.min(*total);
    }
}

impl Shared {
    pub(crate) fn warm(&self, id: &str) -> Option<Arc<Session>> {
        self.warm.lock().unwrap_or_else(|e| e.into_inner()).get(id).cloned()
    }

    /// Keeps a session for the next frames of its bake, within `Config::warm_bytes`: the least
    /// recently used go first, and a session larger than the whole budget is not kept.
    pub(crate) fn keep_warm(&self, id: &str, session: Arc<Session>) {
        let bytes = session.approximate_bytes();
        self.warm.lock().unwrap_or_else(|e| e.into_inner()).keep(id, bytes, session, self.config.warm_bytes);
    }

    /// Bytes of the warm sessions.
    pub(crate) fn warm_bytes(&self) -> u64 {
        self.warm.lock().unwrap_or_else(|e| e.into_inner()).total()
    }

    /// A frame answered lately (`name` is `KEY.EXT`), from memory.
    pub(crate) fn hot_frame(&self, name: &str) -> Option<axum::body::Bytes> {
        self.hot.lock().unwrap_or_else(|e| e.into_inner()).get(name).cloned()
    }

    /// Keeps a frame just answered in memory, within `Config::hot_frame_bytes` (least recently
    /// used dropped first; a frame larger than the budget is not kept).
    pub(crate) fn keep_hot(&self, name: &str, bytes: axum::body::Bytes) {
        let len = bytes.len() as u64;
        self.hot.lock().unwrap_or_else(|e| e.into_inner()).keep(name, len, bytes, self.config.hot_frame_bytes);
    }

    /// Bytes of the frames kept in memory.
    pub(crate) fn hot_bytes(&self) -> u64 {
        self.hot.lock().unwrap_or_else(|e| e.into_inner()).total()
    }

    /// The request of bake `id` if it was read as succeeded and nothing since may have changed
    /// that.
    pub(crate) fn ready(&self, id: &str) -> Option<Arc<BakeJob>> {
        let now = self.store.unsettled();
        let ready = self.ready.lock().unwrap_or_else(|e| e.into_inner());
        ready.get(id).filter(|(seen, _)| *seen == now).map(|(_, job)| job.clone())
    }

    /// Remembers bake `id` as succeeded with `job`, as read after `Store::unsettled` was `seen`.
    pub(crate) fn keep_ready(&self, id: &str, seen: u64, job: Arc<BakeJob>) {
        const MOST: usize = 4096;
        let mut ready = self.ready.lock().unwrap_or_else(|e| e.into_inner());
        if ready.len() >= MOST {
            ready.clear();
        }
        ready.insert(id.to_string(), (seen, job));
    }
}

/// Counters for `/metrics`.
#[derive(Default)]
pub struct Metrics {
    pub frame_cache_hits: AtomicU64,
    pub frame_cache_misses: AtomicU64,
    /// Sessions whose environment plan came from `Shared::plans`, and ones planned afresh.
    pub plan_cache_hits: AtomicU64,
    pub plan_cache_misses: AtomicU64,
    /// Sum and count of bake and frame durations, microseconds.
    pub bake_micros: AtomicU64,
    pub bakes_timed: AtomicU64,
    pub frame_micros: AtomicU64,
    pub frames_timed: AtomicU64,
    /// Times the job worker looked for work: once per change to the store (and per 5 s
    /// safety timeout), never in a polling loop.
    pub job_worker_looks: AtomicU64,
    /// Rendered frames served but not cached because the store refused them (a full disk).
    pub frame_store_failures: AtomicU64,
    /// Writes of a bake's or a job frame's state that failed and were retried.
    pub state_write_retries: AtomicU64,
    /// Requests by route and status, and their latency by route.
    pub requests: Mutex<Requests>,
    /// What the hourly collection forgot: finished jobs, Idempotency-Keys, failed or canceled bakes.
    pub collected_jobs: AtomicU64,
    pub collected_keys: AtomicU64,
    pub collected_bakes: AtomicU64,
}

/// Upper bounds of the latency histogram's buckets, seconds (Prometheus `le`).
pub const LATENCY_BUCKETS: [f64; 13] = [0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0];

/// Counts of answered requests, keyed by route pattern (`api::ROUTES`, or `other`).
#[derive(Default)]
pub struct Requests {
    /// (route, method, status) -> requests (a method HTTP does not define counts as `other`,
    /// so that clients cannot grow the table with made-up methods).
    pub by_status: std::collections::BTreeMap<(&'static str, &'static str, u16), u64>,
    /// route -> (count per bucket of `LATENCY_BUCKETS`, then beyond; sum of seconds).
    pub latency: std::collections::BTreeMap<&'static str, ([u64; 14], f64)>,
}

impl Requests {
    pub fn record(&mut self, route: &'static str, method: &str, status: u16, seconds: f64) {
        const METHODS: [&str; 9] = ["get", "head", "post", "put", "delete", "connect", "options", "trace", "patch"];
        let method = METHODS.into_iter().find(|m| m.eq_ignore_ascii_case(method)).unwrap_or("other");
        *self.by_status.entry((route, method, status)).or_default() += 1;
        let (buckets, sum) = self.latency.entry(route).or_insert(([0; 14], 0.0));
        let i = LATENCY_BUCKETS.iter().position(|&b| seconds <= b).unwrap_or(LATENCY_BUCKETS.len());
        buckets[i] += 1;
        *sum += seconds;
    }
}

impl Shared {
    pub fn stopping(&self) -> bool {
        self.stopping.load(Ordering::SeqCst)
    }

    /// Stops taking work: the running bake is stopped (and queued again), the workers leave.
    fn stop(&self) {
        self.stopping.store(true, Ordering::SeqCst);
        for (_, p) in self.running.lock().unwrap_or_else(|e| e.into_inner()).values() {
            p.cancel.store(true, Ordering::SeqCst);
        }
        // Wakes the workers and the event streams.
        self.store.changes.bump();
    }

    /// Bakes waiting (0 if the records cannot say).
    pub fn queue_depth(&self) -> u64 {
        self.store.queued().unwrap_or(0)
    }

    /// The progress of bake `id` if this process runs it.
    pub fn progress(&self, id: &str) -> Option<Arc<Progress>> {
        self.running.lock().unwrap_or_else(|e| e.into_inner()).get(id).map(|(_, p)| p.clone())
    }

    /// Nanoseconds from now to the end of a lease taken now.
    fn lease_end(&self) -> i64 {
        store::now_nanos().saturating_add(self.config.lease.as_nanos().min(i64::MAX as u128) as i64)
    }
}

/// A hash of the sources that make bakes and frames (every module but the service, the
/// measurements and the binary's) and of `Cargo.lock` (`build.rs`): part of every bake id and frame key, so that a
/// store filled by another build never answers a new request with a bake or frame that build made
/// (its bakes are still valid, but the bake and the renderer change between versions).
pub const CODE: &str = env!("HAIRBAKE_CORE_SOURCES");

/// The normalised request a bake id is the hash of. Unknown fields are refused, so that a build
/// reading a request of a later one (a kind of work it does not know, as ladders were) fails it
/// instead of running something else under its id.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BakeJob {
    pub scene: crate::scene::desc::SceneDesc,
    pub rays: u32,
    pub source: crate::bake::Source,
    /// blake3 of every file the scene names, in the order `api::file_refs` lists them: a file
    /// changed on disk makes a new bake id, never a stale bake or frame.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub inputs: Vec<String>,
    /// `CODE` of the build that accepted the request (empty in records stored before it was kept,
    /// and then not written, so their ids read back the same).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub code: String,
    /// For an accuracy ladder of bake `of` (queued like a bake by `POST /v1/bakes/{of}/ladder`,
    /// the rest of the request being that bake's): what to measure. Absent for a bake (and not
    /// written, so bake ids read back the same).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub measure: Option<Measure>,
}

/// An accuracy ladder (`measure::accuracy`) of a stored bake's scene: its result, the rungs'
/// times and errors against the Monte Carlo reference, is `Store::ladder(id)` once it succeeds.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Measure {
    /// The bake whose scene is measured.
    pub of: String,
    /// Samples per point of the reference the rungs are judged against.
    pub truth_samples: u32,
    /// The short ladder (`accuracy::Config::quick`: a look, not a measurement).
    pub quick: bool,
}

impl Measure {
    /// The ladder's configuration: the default one without the animated rungs (a bake is of one
    /// scene), its convergence rungs below `truth_samples`.
    pub fn config(&self) -> crate::measure::accuracy::Config {
        let mut config = crate::measure::accuracy::Config { truth_samples: self.truth_samples, twist: None, ..Default::default() };
        config.reference_samples.retain(|&n| n < self.truth_samples);
        if self.quick { config.quick() } else { config }
    }
}

impl BakeJob {
    pub fn id(&self) -> String {
        let json = serde_json::to_vec(self).expect("serialises");
        crate::bake::file::hex(blake3::hash(&json).as_bytes())
    }

    /// The id of the request alone, whatever build accepted it: what an Idempotency-Key binds
    /// to, so that a client retrying after an upgrade is not told it reused its key.
    pub fn request_id(&self) -> String {
        BakeJob { code: String::new(), ..self.clone() }.id()
    }

    pub fn options(&self) -> BakeOptions {
        BakeOptions { source: self.source, rays: self.rays, ..Default::default() }
    }
}

/// Stores a state change, retrying it 1 s apart (waking early on any change): on a full disk
/// until it is stored or the server stops, so that a frame is not left `running` once space is
/// back, nor a worker spinning; on any other failure (a database restarting, a connection reset)
/// for a lease's time, past which the claim is lost anyway and the work runs elsewhere. Returns
/// whether it was stored.
fn record_state(shared: &Shared, write: impl Fn() -> Result<(), StoreError>) -> bool {
    let give_up = std::time::Instant::now() + shared.config.lease;
    loop {
        match write() {
            Ok(()) => return true,
            Err(e) if !shared.stopping() && (e.storage_full() || std::time::Instant::now() < give_up) => {
                shared.metrics.state_write_retries.fetch_add(1, Ordering::Relaxed);
                let seen = shared.store.changes.current();
                shared.store.changes.wait_past(seen, std::time::Duration::from_secs(1));
            }
            Err(_) => return false,
        }
    }
}

/// Claims queued bakes from the records and runs them, one at a time, until the server stops.
fn worker(shared: Arc<Shared>) {
    while !shared.stopping() {
        // Read before looking, so a change made after the look still wakes the wait.
        let seen = shared.store.changes.current();
        let claim = match shared.store.claim_bake(&shared.owner, store::now_nanos(), shared.lease_end()) {
            Ok(Some(claim)) => claim,
            Ok(None) => {
                shared.store.changes.wait_past(seen, shared.store.poll_interval());
                continue;
            }
            Err(_) => {
                // The records are out of reach (a full disk, a database restarting): try again later.
                shared.store.changes.wait_past(seen, std::time::Duration::from_secs(1));
                continue;
            }
        };
        let id = claim.id.clone();
        let progress = Arc::new(Progress::default());
        shared.running.lock().unwrap_or_else(|e| e.into_inner()).insert(id.clone(), (claim.clone(), progress.clone()));
        // Registered first, then checked: a shutdown either sees this bake or stops it here.
        if shared.stopping() {
            progress.cancel.store(true, Ordering::SeqCst);
        }
        let start = std::time::Instant::now();
        // A panic in a bake fails that bake, not the worker.
        let result = if progress.cancel.load(Ordering::SeqCst) {
            Err(BakeEnd::Stopped)
        } else {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run_bake(&shared, &id, &claim.request, &progress)))
                .unwrap_or_else(|_| Err(BakeEnd::Failed("the bake panicked (a bug: please report it)".into())))
        };
        let seconds = start.elapsed().as_secs_f64();
        shared.metrics.bake_micros.fetch_add(start.elapsed().as_micros() as u64, Ordering::Relaxed);
        shared.metrics.bakes_timed.fetch_add(1, Ordering::Relaxed);
        let unavailable = matches!(result, Err(BakeEnd::Unavailable));
        let outcome = match result {
            Ok(()) => BakeOutcome::Succeeded { seconds },
            // Canceled by a DELETE (unless asked for again meanwhile), or stopped by shutdown or
            // a lost lease: the records decide which from the cancel request they hold.
            Err(BakeEnd::Stopped | BakeEnd::Unavailable) => BakeOutcome::Stopped { seconds },
            Err(BakeEnd::Failed(error)) => BakeOutcome::Failed { error, seconds },
        };
        // On a full disk the final state is retried (1 s apart) while the bake still shows as
        // running; unstored at shutdown it stays running with this process's lease, which the
        // next start (SQLite) or another worker (PostgreSQL, once it expires) takes back.
        record_state(&shared, || shared.store.finish_bake(&claim, &outcome).map(|_| ()));
        // Only now, with the final state stored: a status read in between would otherwise see a
        // running bake without its progress and report 0 after 1 (event streams went backwards).
        shared.running.lock().unwrap_or_else(|e| e.into_inner()).remove(&id);
        if unavailable {
            // Not at once again: the store was out of reach a moment ago.
            let now = shared.store.changes.current();
            shared.store.changes.wait_past(now, std::time::Duration::from_secs(1));
        }
    }
}

/// Renews the leases of the work this process knows it holds every third of a lease, and
/// records the progress of its bakes; a bake whose lease was lost, or that a DELETE on any node
/// asks to stop, is stopped. It runs until `finish` has joined the workers and handed their
/// leases back, so that a frame still rendering at shutdown keeps its claim.
fn lease_keeper(shared: Arc<Shared>) {
    let every = (shared.config.lease / 3).clamp(std::time::Duration::from_millis(10), std::time::Duration::from_secs(10));
    let mut next = std::time::Instant::now() + every;
    while !shared.keeper_stop.load(Ordering::SeqCst) {
        let seen = shared.store.changes.current();
        let now = std::time::Instant::now();
        if now < next {
            shared.store.changes.wait_past(seen, next - now);
            continue;
        }
        next = now + every;
        let until = shared.lease_end();
        let running: Vec<(BakeClaim, Arc<Progress>)> = shared.running.lock().unwrap_or_else(|e| e.into_inner()).values().cloned().collect();
        for (claim, progress) in running {
            let (done, total) = (progress.done.load(Ordering::Relaxed), progress.total.load(Ordering::Relaxed));
            match shared.store.renew_bake(&claim, until, done, total) {
                Ok(Renewal::Held { cancel: false }) | Err(_) => {}
                Ok(Renewal::Held { cancel: true } | Renewal::Lost) => progress.cancel.store(true, Ordering::SeqCst),
            }
        }
        let frames: Vec<FrameClaim> = shared.frames.lock().unwrap_or_else(|e| e.into_inner()).clone();
        for claim in frames {
            // A frame whose lease was lost renders on; its finish is refused.
            let _ = shared.store.renew_frame(&claim, until);
        }
    }
}

/// Renders the pending frames of jobs, highest priority first, as their bakes finish.
fn job_worker(shared: Arc<Shared>) {
    while !shared.stopping() {
        // Read before looking, so a change made after the look still wakes the wait.
        let seen = shared.store.changes.current();
        shared.metrics.job_worker_looks.fetch_add(1, Ordering::Relaxed);
        let claim = match shared.store.claim_frame(&shared.owner, store::now_nanos(), shared.lease_end()) {
            Ok(Some(claim)) => claim,
            Ok(None) => {
                // Woken by any write (a finished bake, a new job, shutdown); the timeout only
                // bounds the damage of a missed wake-up (and, on a shared database, of writes
                // other processes made).
                shared.store.changes.wait_past(seen, shared.store.poll_interval());
                continue;
            }
            Err(_) => {
                // Nothing can be recorded (a full disk): wait for a change instead of spinning.
                shared.metrics.state_write_retries.fetch_add(1, Ordering::Relaxed);
                shared.store.changes.wait_past(seen, std::time::Duration::from_secs(1));
                continue;
            }
        };
        let job = &claim.job;
        shared.frames.lock().unwrap_or_else(|e| e.into_inner()).push(claim.clone());
        let done = |state: FrameState, error: Option<&str>| {
            record_state(&shared, || shared.store.finish_frame(&claim, state, error).map(|_| ()));
            shared.frames.lock().unwrap_or_else(|e| e.into_inner()).retain(|c| c != &claim);
        };
        let request = match shared.store.get(&job.bake) {
            Ok(record) => record.map(|r| r.request),
            Err(_) => {
                // The records are out of reach for a moment: the frame goes back, untouched, and
                // the worker waits a second (its own hand-back bumped the change counter, so
                // waiting on that would return at once).
                done(FrameState::Pending, None);
                let now = shared.store.changes.current();
                shared.store.changes.wait_past(now, std::time::Duration::from_secs(1));
                continue;
            }
        };
        let Some(bake_job) = request.and_then(|r| serde_json::from_str::<BakeJob>(&r).ok()) else {
            done(FrameState::Failed, Some("the bake's request is unreadable"));
            continue;
        };
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            api::frame_bytes(&shared, &job.bake, &bake_job, claim.frame, &job.format, job.width, job.height, true)
        }))
        .unwrap_or(Err(api::FrameError::Panicked));
        let (state, error) = match result {
            Ok(_) => (FrameState::Done, None),
            // The bake was unreadable and is being recomputed: the frame waits for it.
            Err(api::FrameError::Recomputing(_)) => (FrameState::Pending, None),
            // The store is out of reach for now (the shared tier, a full disk): the frame goes
            // back, and this worker waits a second before it looks again. (A failure that
            // waiting cannot mend fails the frame, below.)
            Err(api::FrameError::Store(e)) if e.transient() => {
                done(FrameState::Pending, None);
                let now = shared.store.changes.current();
                shared.store.changes.wait_past(now, std::time::Duration::from_secs(1));
                continue;
            }
            Err(e) => (FrameState::Failed, Some(e.to_string())),
        };
        // Unstored at shutdown, the frame stays `running` under this process's lease, which the
        // stop hands back.
        done(state, error.as_deref());
    }
}

/// How a bake that did not succeed ended.
enum BakeEnd {
    /// Cancelled: by a user's DELETE, or by shutdown (then queued again).
    Stopped,
    /// The shared store was out of reach: queued again, and this worker waits a moment.
    Unavailable,
    Failed(String),
}

fn run_bake(shared: &Shared, id: &str, request: &str, progress: &Progress) -> Result<(), BakeEnd> {
    let job: BakeJob = serde_json::from_str(request).map_err(|e| BakeEnd::Failed(format!("stored request unreadable: {e}")))?;
    if let Some(measure) = &job.measure {
        return run_ladder(shared, id, &job, measure, progress);
    }
    let scene = scene_of(shared, id, &job)?;
    // The occlusion half of the plan, as the CLI's bake: the inner sphere, and the source for auto.
    let session = Session::new(scene, &Planning::Occlusion);
    let choices = session.occlusion_plan().map(|o| o.choices.as_slice()).unwrap_or_default();
    let plan = serde_json::to_string(choices).expect("serialises");
    // The plan is for people reading the status: a failure to record it does not stop the bake.
    let _ = shared.store.set_plan(id, &plan);
    let (bake, _) = session.bake(
        &job.options(),
        None,
        &|done, total| {
            let before = progress.done.swap(done, Ordering::Relaxed);
            progress.total.store(total, Ordering::Relaxed);
            // Event streams wake once per percent, not per callback.
            if total > 0 && before * 100 / total != done * 100 / total {
                shared.store.changes.bump();
            }
        },
        &progress.cancel,
    )
    .map_err(|_| BakeEnd::Stopped)?;
    let bytes = crate::bake::file::encode(&bake);
    store_retrying(shared, progress, "the bake", || shared.store.put_bake(id, &bytes))
}

/// The scene of `job`'s request, built from the store's copies of the files it names (paths
/// relative to the store, so that errors never show the server's own directories). A shared
/// store out of reach stops the work (queued again, tried once it answers); a damaged input
/// fails it.
fn scene_of(shared: &Shared, id: &str, job: &BakeJob) -> Result<crate::scene::Scene, BakeEnd> {
    let inputs = shared.store.fetch_inputs(&job.scene).map_err(|e| if e.transient() { BakeEnd::Unavailable } else { BakeEnd::Failed(format!("fetching the inputs: {e}")) })?;
    let scene = crate::scene::build(&job.scene, shared.store.root(), id).map_err(|e| BakeEnd::Failed(e.to_string()))?;
    drop(inputs);
    Ok(scene)
}

/// Stores a finished result with `put`. On a full disk, or with the shared store out of reach,
/// the result is kept in memory and stored once it can be (never computed twice); a shutdown or
/// cancel meanwhile stops it (queued again).
fn store_retrying(shared: &Shared, progress: &Progress, what: &str, put: impl Fn() -> Result<(), StoreError>) -> Result<(), BakeEnd> {
    loop {
        match put() {
            Ok(()) => return Ok(()),
            Err(e) if e.transient() => {
                shared.metrics.state_write_retries.fetch_add(1, Ordering::Relaxed);
                if shared.stopping() || progress.cancel.load(Ordering::SeqCst) {
                    return Err(BakeEnd::Stopped);
                }
                let seen = shared.store.changes.current();
                shared.store.changes.wait_past(seen, std::time::Duration::from_secs(1));
            }
            Err(e) => return Err(BakeEnd::Failed(format!("storing {what}: {e}"))),
        }
    }
}

/// Runs accuracy ladder `id` (`measure`) on the scene of its request and stores its result: the
/// rungs as `api::ladder_json` writes them. Progress counts the ladder's steps.
fn run_ladder(shared: &Shared, id: &str, job: &BakeJob, measure: &Measure, progress: &Progress) -> Result<(), BakeEnd> {
    let scene = scene_of(shared, id, job)?;
    // A groom's count was checked when the ladder was asked for; a file's is known only now.
    api::ladder_cap(scene.hair.n_points() as u64).map_err(BakeEnd::Failed)?;
    let config = measure.config();
    let total = crate::measure::accuracy::steps(&config) + 1;
    progress.total.store(total, Ordering::Relaxed);
    let step = std::sync::atomic::AtomicU64::new(0);
    let log = |_: &str| {
        let done = (step.fetch_add(1, Ordering::Relaxed)).min(total - 1);
        progress.done.store(done, Ordering::Relaxed);
        shared.store.changes.bump();
    };
    let ladder = match crate::measure::accuracy::ladder_with(&scene, &config, &log, &progress.cancel) {
        Ok(ladder) => ladder,
        Err(crate::measure::accuracy::LadderError::Cancelled) => return Err(BakeEnd::Stopped),
        Err(e) => return Err(BakeEnd::Failed(e.to_string())),
    };
    let bytes = serde_json::to_vec(&api::ladder_json(&ladder, measure)).expect("serialises");
    store_retrying(shared, progress, "the ladder", || shared.store.put_ladder(id, &bytes))
}

/// Why the service could not start or serve.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("starting a worker thread: {0}")]
    Thread(std::io::Error),
    #[error("serving: {0}")]
    Serve(std::io::Error),
    #[error("binding {addr}: {source}")]
    Bind { addr: std::net::SocketAddr, source: std::io::Error },
    #[error("--data {dir} is in use by another hairbake ({holder}): stop it, or serve another directory")]
    Locked { dir: String, holder: String },
    #[error("locking --data {dir}: {source}")]
    Lock { dir: String, source: std::io::Error },
    #[error("a worker needs records that other processes share: --database postgres://USER@HOST/DB (SQLite in --data is one server's own)")]
    WorkerNeedsSharedRecords,
    #[error("--workers 0 with SQLite records: nothing would run the bakes (an API node alone needs --database postgres://USER@HOST/DB, shared with workers)")]
    NoWorkers,
    #[error("--database postgres://... needs --store file:///DIR or s3://BUCKET/PREFIX, a store every process of the farm reaches (bakes made by one are served by the others)")]
    NoSharedStore,
}

/// The exclusive hold of one server on its `--data` directory: an advisory lock on `DIR/lock`
/// (released by the system when the process ends, even by `kill -9`), with the holder's pid
/// written in it so that a second server can say who has it.
pub struct DataLock {
    _file: std::fs::File,
}

impl DataLock {
    pub fn acquire(dir: &std::path::Path) -> Result<DataLock, ServiceError> {
        use std::io::{Read, Seek, Write};
        let fail = |source| ServiceError::Lock { dir: dir.display().to_string(), source };
        std::fs::create_dir_all(dir).map_err(fail)?;
        let path = dir.join("lock");
        let mut file = std::fs::OpenOptions::new().read(true).write(true).create(true).truncate(false).open(&path).map_err(fail)?;
        match file.try_lock() {
            Ok(()) => {
                file.set_len(0).map_err(fail)?;
                file.seek(std::io::SeekFrom::Start(0)).map_err(fail)?;
                writeln!(file, "pid {}", std::process::id()).map_err(fail)?;
                Ok(DataLock { _file: file })
            }
            Err(std::fs::TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                let holder = holder.trim();
                Err(ServiceError::Locked { dir: dir.display().to_string(), holder: if holder.is_empty() { "pid unknown".into() } else { holder.to_string() } })
            }
            Err(std::fs::TryLockError::Error(e)) => Err(fail(e)),
        }
    }
}

/// `hairbake serve`: serves on `addr` until Ctrl-C or SIGTERM, on a runtime of its own; `ready`
/// is told the bound address (port 0 picks one) before the first request is taken.
/// Resolves on SIGTERM or Ctrl-C.
async fn terminated() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut term) => tokio::select! { _ = ctrl_c => {}, _ = term.recv() => {} },
            Err(_) => {
                let _ = ctrl_c.await;
            }
        }
    }
    #[cfg(not(unix))]
    let _ = ctrl_c.await;
}

pub fn serve(addr: std::net::SocketAddr, config: Config, ready: impl FnOnce(std::net::SocketAddr)) -> Result<(), ServiceError> {
    // Before anything listens: a second server on the same directory is refused at once.
    let lock = DataLock::acquire(&config.data)?;
    let runtime = tokio::runtime::Runtime::new().map_err(ServiceError::Serve)?;
    let served = runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(addr).await.map_err(|source| ServiceError::Bind { addr, source })?;
        ready(listener.local_addr().map_err(ServiceError::Serve)?);
        run_locked(listener, config, lock, terminated()).await
    });
    // Past the drain deadline nothing waits: a render still running on the blocking pool is
    // abandoned (its frame was never stored; the next request renders it again).
    runtime.shutdown_timeout(std::time::Duration::from_secs(1));
    served
}

/// Opens the store and starts the worker threads of `config` (none but the lease keeper without
/// `config.workers`).
fn start(config: Config) -> Result<(Arc<Shared>, Threads), ServiceError> {
    match (&config.database, config.workers, &config.store) {
        (store::Database::Sqlite, false, _) => return Err(ServiceError::NoWorkers),
        (store::Database::Postgres(_), _, None) => return Err(ServiceError::NoSharedStore),
        _ => {}
    }
    let store = Store::open_with(&config.data, config.frame_cache_bytes, &config.database, config.store.as_ref())?;
    // Alone on its records (SQLite in a locked `--data`), a server knows that every lease in
    // them is its last life's: those runs were interrupted, and go back to the queue now.
    if config.database == store::Database::Sqlite {
        store.reap(i64::MAX)?;
    }
    let (config_hit_kib, config_render_pixels) = (config.max_hit_kib.max(1) as usize, config.max_render_pixels);
    let (workers, concurrency) = (config.workers, config.concurrency.max(1));
    let shared = Arc::new(Shared {
        config,
        store,
        owner: owner_name(),
        running: Mutex::new(HashMap::new()),
        frames: Mutex::new(Vec::new()),
        stopping: AtomicBool::new(false),
        keeper_stop: AtomicBool::new(false),
        metrics: Metrics::default(),
        warm: Mutex::new(Default::default()),
        plans: crate::plan::cache::Memory::new(PLAN_CACHE_ENTRIES),
        hot: Mutex::new(Default::default()),
        ready: Mutex::new(HashMap::new()),
        streams: AtomicUsize::new(0),
        hit_budget: Arc::new(tokio::sync::Semaphore::new(config_hit_kib)),
        render_pixels: Admission::new(config_render_pixels),
    });
    let spawn = |name: &str, f: fn(Arc<Shared>)| {
        let s = shared.clone();
        std::thread::Builder::new().name(name.into()).spawn(move || f(s)).map_err(ServiceError::Thread)
    };
    let keeper = spawn("hairbake-leases", lease_keeper)?;
    let mut workers_threads = Vec::new();
    if workers {
        for k in 0..concurrency {
            workers_threads.push(spawn(&format!("hairbake-bake-{k}"), worker)?);
            workers_threads.push(spawn(&format!("hairbake-jobs-{k}"), job_worker)?);
        }
    }
    Ok((shared, Threads { keeper, workers: workers_threads }))
}

/// The threads `start` started.
struct Threads {
    keeper: std::thread::JoinHandle<()>,
    workers: Vec<std::thread::JoinHandle<()>>,
}

/// Stops the workers of `start` and waits for them, hands back the leases still held, then
/// stops the lease keeper.
fn finish(shared: &Shared, threads: Threads) {
    shared.stop();
    for t in threads.workers {
        let _ = t.join();
    }
    // A clean stop hands back what it still holds (nothing counted as a crash).
    let _ = shared.store.release(&shared.owner);
    shared.keeper_stop.store(true, Ordering::SeqCst);
    shared.store.changes.bump();
    let _ = threads.keeper.join();
}

/// Runs the workers alone (`hairbake worker`) until SIGTERM or Ctrl-C: then the running bake is
/// stopped and queued again, the frame being rendered finished, and every lease handed back.
/// Needs records that other processes share (PostgreSQL). With `metrics`, serves `/metrics` and
/// `/healthz` there (nothing else). `ready` gets the worker's name in the leases and the metrics
/// address once it runs.
pub fn work(config: Config, metrics: Option<std::net::SocketAddr>, ready: impl FnOnce(&str, Option<std::net::SocketAddr>)) -> Result<(), ServiceError> {
    if config.database == store::Database::Sqlite {
        return Err(ServiceError::WorkerNeedsSharedRecords);
    }
    let _lock = DataLock::acquire(&config.data)?;
    return_large_buffers_to_the_system();
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(ServiceError::Serve)?;
    let listener = match metrics {
        Some(addr) => Some(runtime.block_on(tokio::net::TcpListener::bind(addr)).map_err(|source| ServiceError::Bind { addr, source })?),
        None => None,
    };
    let bound = listener.as_ref().and_then(|l| l.local_addr().ok());
    let (shared, threads) = start(Config { workers: true, ..config })?;
    ready(&shared.owner, bound);
    let limits = shared.config.limits;
    // On the signal the workers stop at once; the metrics still answer while they finish.
    let stopper = shared.clone();
    let signal = async move {
        terminated().await;
        stopper.stop();
    };
    runtime.block_on(async {
        match listener {
            Some(listener) => listen::serve(listener, api::worker_app(shared.clone()), limits, signal).await,
            None => signal.await,
        }
    });
    finish(&shared, threads);
    Ok(())
}

/// This process's name in the records' leases: host, pid and start time (unique across the
/// processes sharing a database, and across restarts of one).
fn owner_name() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").map(|h| h.trim().to_string()).unwrap_or_else(|_| "host".into());
    format!("{host}:{}:{}", std::process::id(), store::now_nanos())
}

/// Serves on `listener` until `shutdown` resolves; then stops the worker, leaving an unfinished
/// bake queued for the next start.
pub async fn run(
    listener: tokio::net::TcpListener,
    config: Config,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), ServiceError> {
    let lock = DataLock::acquire(&config.data)?;
    run_locked(listener, config, lock, shutdown).await
}

/// Makes the allocator give every buffer of 1 MiB or more back to the system when it is
/// freed (glibc's `M_MMAP_THRESHOLD`, which otherwise rises to the largest buffer freed so
/// far). A render's large buffers are freed on whichever blocking and rayon threads ran it;
/// kept in those threads' arenas, they made the resident memory of re-shading at 64 clients
/// grow from 110 to 445 MiB over four rounds, against 32 to 74 MiB with this (see the README).
fn return_large_buffers_to_the_system() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets a parameter of the allocator; any value is valid.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 20);
    }
}

/// `run`, holding `--data` already; the hold ends when this returns.
async fn run_locked(
    listener: tokio::net::TcpListener,
    config: Config,
    _lock: DataLock,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), ServiceError> {
    return_large_buffers_to_the_system();
    let (shared, threads) = start(config)?;
    // The history nothing needs any more, forgotten at start and every hour after.
    let collector = {
        let shared = shared.clone();
        tokio::spawn(async move {
            let mut every = tokio::time::interval(std::time::Duration::from_secs(3600));
            loop {
                every.tick().await;
                let s = shared.clone();
                let _ = tokio::task::spawn_blocking(move || {
                    let cutoff = store::now_nanos().saturating_sub(s.config.retain.as_nanos().min(i64::MAX as u128) as i64);
                    if let Ok(c) = s.store.collect(cutoff) {
                        let m = &s.metrics;
                        m.collected_jobs.fetch_add(c.jobs, Ordering::Relaxed);
                        m.collected_keys.fetch_add(c.keys, Ordering::Relaxed);
                        m.collected_bakes.fetch_add(c.bakes, Ordering::Relaxed);
                    }
                })
                .await;
            }
        })
    };
    let app = api::app(shared.clone());
    // On the signal, stop the worker at once (event streams end with it), then let open
    // requests finish.
    let stopper = shared.clone();
    let signal = async move {
        shutdown.await;
        stopper.stop();
    };
    listen::serve(listener, app, shared.config.limits, signal).await;
    collector.abort();
    shared.stop();
    let done = shared.clone();
    let _ = tokio::task::spawn_blocking(move || finish(&done, threads)).await;
    Ok(())
}

/// A server on a thread of its own, bound to `127.0.0.1:0` (tests and benchmarks); stopped on
/// `stop` or drop.
pub struct Spawned {
    pub addr: std::net::SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<Result<(), ServiceError>>>,
}

impl Spawned {
    pub fn start(config: Config) -> std::io::Result<Spawned> {
        let listener = std::net::TcpListener::bind("127.0.0.1:0")?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let runtime = tokio::runtime::Runtime::new()?;
        let thread = std::thread::Builder::new().name("hairbake-server".into()).spawn(move || {
            let served = runtime.block_on(async move {
                let listener = tokio::net::TcpListener::from_std(listener).map_err(ServiceError::Serve)?;
                run(listener, config, async {
                    let _ = stop_rx.await;
                })
                .await
            });
            runtime.shutdown_timeout(std::time::Duration::from_secs(1));
            served
        })?;
        Ok(Spawned { addr, stop: Some(stop_tx), thread: Some(thread) })
    }

    /// Stops the server (as on SIGTERM) and waits for it; returns how it ended.
    pub fn stop(mut self) -> Result<(), ServiceError> {
        self.finish()
    }

    fn finish(&mut self) -> Result<(), ServiceError> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(result)) => result,
            Some(Err(_)) => Err(ServiceError::Serve(std::io::Error::other("the server thread panicked"))),
            None => Ok(()),
        }
    }
}

impl Drop for Spawned {
    fn drop(&mut self) {
        let _ = self.finish();
    }
}

#[cfg(test)]
mod id_tests {
    use super::{BakeJob, CODE, Config};

    #[test]
    fn a_bake_id_and_a_frame_key_change_with_the_code_that_makes_them() {
        let job = super::api::normalise_request(br#"{"scene": {"hair": {"groom": {"strands": 100}}}}"#, &Config::new(std::env::temp_dir().join("hairbake-id-test"))).unwrap();
        assert_eq!(job.code, CODE);
        assert!(CODE.len() == 16 && CODE.chars().all(|c| c.is_ascii_hexdigit()), "{CODE}");
        let other = BakeJob { code: "another build".into(), ..job.clone() };
        assert_ne!(job.id(), other.id());
        assert_eq!(job.id(), job.clone().id());
        // Without a code the request serialises as it did before the field existed (no "code"
        // key), so a record stored then reads back with the id it was stored under, and that is
        // the request's own id, whatever the build.
        let bare = BakeJob { code: String::new(), ..job.clone() };
        let json = serde_json::to_string(&bare).unwrap();
        assert!(!json.contains("\"code\"") && serde_json::to_string(&job).unwrap().contains("\"code\""), "{json}");
        // Likewise a scene's lights left to the planner (the field came later).
        assert!(!json.contains("\"lights\""), "{json}");
        let off = super::api::normalise_request(br#"{"scene": {"shading": {"lights": "off"}}}"#, &Config::new(std::env::temp_dir().join("hairbake-id-test"))).unwrap();
        assert!(serde_json::to_string(&off).unwrap().contains("\"lights\":\"off\""));
        let back: BakeJob = serde_json::from_str(&json).unwrap();
        assert_eq!((back.code.as_str(), back.id()), ("", bare.id()));
        assert_eq!(job.request_id(), bare.id());
        assert_eq!(job.request_id(), other.request_id());
        // A frame key covers the code too: the same frame of the same bake under another build
        // is another key.
        use super::store::frame_key_for;
        assert_ne!(frame_key_for("b", 1, "png", 8, 8, "one build"), frame_key_for("b", 1, "png", 8, 8, "another"));
        assert_eq!(super::store::frame_key("b", 1, "png", 8, 8), frame_key_for("b", 1, "png", 8, 8, CODE));
    }
}

#[cfg(test)]
mod admission_tests {
    use super::Admission;

    #[test]
    fn admission_keeps_to_its_budget_and_lets_one_oversized_piece_run_alone() {
        let a = Admission::new(100);
        let first = a.admit(60).unwrap();
        let second = a.admit(40).unwrap();
        assert!(a.admit(1).is_none(), "over the budget");
        drop(first);
        assert_eq!(a.admitted(), 40);
        assert!(a.admit(61).is_none());
        let third = a.admit(60).unwrap();
        drop((second, third));
        assert_eq!(a.admitted(), 0);
        // Larger than the whole budget: admitted alone, and nothing beside it.
        let huge = a.admit(1000).unwrap();
        assert!(a.admit(1).is_none());
        drop(huge);
        assert!(a.admit(1).is_some());
    }
}
