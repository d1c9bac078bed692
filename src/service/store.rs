//! Durable state of the service: bake records in SQLite (`hairbake.db`), bake files and rendered
//! frames as content-addressed files (`bakes/<id>.hbake`, `frames/<etag>.<ext>`), each written
//! atomically (`fsutil`). Bake files carry their own checksum and are verified on every read;
//! a frame file is stored with its blake3 next to it and verified too, so a corrupt entry is
//! recomputed, never served.

use super::lru::Lru;
use crate::fsutil::WriteError;
use rusqlite::{Connection, OptionalExtension, params};
use std::path::{Path, PathBuf};
use std::sync::{Condvar, Mutex};

/// What went wrong in the store.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{0}")]
    Sql(#[from] rusqlite::Error),
    #[error("{context}: {source}")]
    Open { context: String, source: Box<dyn std::error::Error + Send + Sync> },
    #[error(transparent)]
    Write(#[from] WriteError),
    /// A page was asked for after a job that does not exist.
    #[error("after: no job {0}")]
    UnknownJob(String),
    #[error("record {0} vanished")]
    Vanished(String),
}

/// What `Store::collect` forgot.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Collected {
    pub jobs: u64,
    pub frames: u64,
    pub keys: u64,
    pub bakes: u64,
}

/// Now, nanoseconds since the epoch (the `created` columns' unit).
pub fn now_nanos() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as i64)
}

/// Ends of the process in a row during one bake after which `recover` fails it.
pub const MAX_CRASHES: u32 = 3;

impl StoreError {
    /// Whether the failure was a full disk (or quota), which passes once space is freed.
    pub fn storage_full(&self) -> bool {
        match self {
            StoreError::Write(w) => w.storage_full,
            StoreError::Sql(rusqlite::Error::SqliteFailure(e, _)) => e.code == rusqlite::ErrorCode::DiskFull,
            _ => false,
        }
    }

    fn open(context: impl Into<String>, source: impl std::error::Error + Send + Sync + 'static) -> StoreError {
        StoreError::Open { context: context.into(), source: Box::new(source) }
    }
}

/// A counter bumped on every write to the store (and on bake progress), so that waiters wake on
/// change instead of polling: the job worker blocks on the condition variable, event streams on
/// the `watch` channel.
pub struct Changes {
    seq: Mutex<u64>,
    cv: Condvar,
    tx: tokio::sync::watch::Sender<u64>,
}

impl Default for Changes {
    fn default() -> Self {
        Changes { seq: Mutex::new(0), cv: Condvar::new(), tx: tokio::sync::watch::Sender::new(0) }
    }
}

impl Changes {
    pub fn bump(&self) {
        let mut seq = self.seq.lock().unwrap_or_else(|e| e.into_inner());
        *seq += 1;
        self.tx.send_replace(*seq);
        self.cv.notify_all();
    }

    pub fn current(&self) -> u64 {
        *self.seq.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Blocks until the counter passes `seen` or `timeout` elapses.
    pub fn wait_past(&self, seen: u64, timeout: std::time::Duration) {
        let seq = self.seq.lock().unwrap_or_else(|e| e.into_inner());
        let _ = self.cv.wait_timeout_while(seq, timeout, |s| *s <= seen);
    }

    pub fn subscribe(&self) -> tokio::sync::watch::Receiver<u64> {
        self.tx.subscribe()
    }
}

/// The cache key of frame `n` of bake `id` as `format` at `w` x `h`, drawn by this build's code
/// (`service::CODE`: a frame cached by another build is not served).
pub fn frame_key(id: &str, n: u32, format: &str, w: u32, h: u32) -> String {
    frame_key_for(id, n, format, w, h, super::CODE)
}

/// `frame_key` as a build of `code` makes it.
pub fn frame_key_for(id: &str, n: u32, format: &str, w: u32, h: u32, code: &str) -> String {
    crate::bake::file::hex(blake3::hash(format!("{id}/{n}/{format}/{w}x{h}/{code}").as_bytes()).as_bytes())
}

/// A render-farm job: frames of one bake in one format and size.
#[derive(Clone, Debug, PartialEq)]
pub struct Job {
    pub id: String,
    pub bake: String,
    pub priority: i64,
    pub format: String,
    pub width: u32,
    pub height: u32,
}

fn job_row(r: &rusqlite::Row) -> rusqlite::Result<Job> {
    Ok(Job { id: r.get(0)?, bake: r.get(1)?, priority: r.get(2)?, format: r.get(3)?, width: r.get(4)?, height: r.get(5)? })
}

/// The state of one frame of a job.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameState {
    Pending,
    Running,
    Done,
    Failed,
}

impl FrameState {
    pub fn as_str(&self) -> &'static str {
        match self {
            FrameState::Pending => "pending",
            FrameState::Running => "running",
            FrameState::Done => "done",
            FrameState::Failed => "failed",
        }
    }

    fn parse(s: &str) -> FrameState {
        match s {
            "pending" => FrameState::Pending,
            "running" => FrameState::Running,
            "done" => FrameState::Done,
            _ => FrameState::Failed,
        }
    }
}

/// The state of a bake.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum State {
    Queued,
    Running,
    Succeeded,
    Failed,
    Canceled,
}

impl State {
    pub fn as_str(&self) -> &'static str {
        match self {
            State::Queued => "queued",
            State::Running => "running",
            State::Succeeded => "succeeded",
            State::Failed => "failed",
            State::Canceled => "canceled",
        }
    }

    fn parse(s: &str) -> State {
        match s {
            "queued" => State::Queued,
            "running" => State::Running,
            "succeeded" => State::Succeeded,
            "canceled" => State::Canceled,
            _ => State::Failed,
        }
    }
}

/// One bake record.
#[derive(Clone, Debug, PartialEq)]
pub struct Record {
    pub id: String,
    /// The normalised request, as JSON.
    pub request: String,
    pub state: State,
    pub error: Option<String>,
    /// Seconds the bake took, once finished.
    pub seconds: Option<f64>,
    /// The occlusion plan the bake followed (JSON), once it ran.
    pub plan: Option<String>,
}

/// The database and the file store. The connection sits behind a std `Mutex`: every statement
/// is a short indexed read or write, far shorter than a context switch to a blocking pool.
pub struct Store {
    db: Mutex<Connection>,
    root: PathBuf,
    /// Bytes of bakes and frames on disk (kept as files come and go).
    bytes: std::sync::atomic::AtomicU64,
    /// Frames are evicted, least recently used first, beyond this many bytes. Bakes never are.
    frame_cap: u64,
    /// The cached frames in order of last use, with their sizes: listed from the directory once,
    /// at open (by modification time, which a hit also moves), then kept up to date.
    frame_index: Mutex<Lru<()>>,
    /// Bumped on every write.
    pub changes: Changes,
    /// Bumped after every write that may take a bake out of `succeeded` (or delete it): what
    /// a caller read as succeeded before a bump may be stale after it (`unsettled`).
    unsettled: std::sync::atomic::AtomicU64,
}

fn dir_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir).map_or(0, |entries| entries.flatten().filter_map(|e| e.metadata().ok()).map(|m| m.len()).sum())
}

impl Store {
    /// Opens (creating if needed) the store in `root`, keeping frames to `frame_cap` bytes.
    pub fn open(root: &Path, frame_cap: u64) -> Result<Store, StoreError> {
        for dir in [root.to_path_buf(), root.join("bakes"), root.join("frames"), root.join("inputs")] {
            std::fs::create_dir_all(&dir).map_err(|e| StoreError::open(format!("creating {}", dir.display()), e))?;
        }
        let db = Connection::open(root.join("hairbake.db")).map_err(|e| StoreError::open("opening the database", e))?;
        db.execute_batch(
            "PRAGMA journal_mode = WAL;
             PRAGMA synchronous = FULL;
             CREATE TABLE IF NOT EXISTS bakes (
                 id TEXT PRIMARY KEY,
                 request TEXT NOT NULL,
                 state TEXT NOT NULL,
                 error TEXT,
                 seconds REAL,
                 created INTEGER NOT NULL
             );
             CREATE TABLE IF NOT EXISTS jobs (
                 id TEXT PRIMARY KEY,
                 bake TEXT NOT NULL,
                 priority INTEGER NOT NULL,
                 format TEXT NOT NULL,
                 width INTEGER NOT NULL,
                 height INTEGER NOT NULL,
                 created INTEGER NOT NULL
             );
             CREATE TABLE IF NOT EXISTS job_frames (
                 job TEXT NOT NULL,
                 frame INTEGER NOT NULL,
                 state TEXT NOT NULL,
                 error TEXT,
                 PRIMARY KEY (job, frame)
             );
             CREATE TABLE IF NOT EXISTS idempotency (
                 key TEXT PRIMARY KEY,
                 id TEXT NOT NULL
             );
             CREATE INDEX IF NOT EXISTS job_frames_by_state ON job_frames (state, job);
             CREATE INDEX IF NOT EXISTS bakes_by_state ON bakes (state);
             CREATE INDEX IF NOT EXISTS jobs_by_bake ON jobs (bake);",
        )
        .map_err(|e| StoreError::open("preparing the database", e))?;
        // Databases made before the plan column, or before the count of runs a crash
        // interrupted, add them.
        // (And idempotency keys before their time of use; keys from before count as old.)
        for (table, column, declaration) in [
            ("bakes", "plan", "plan TEXT"),
            ("bakes", "crashes", "crashes INTEGER NOT NULL DEFAULT 0"),
            ("idempotency", "created", "created INTEGER NOT NULL DEFAULT 0"),
        ] {
            let has: bool = db
                .prepare(&format!("SELECT 1 FROM pragma_table_info('{table}') WHERE name = ?1"))
                .and_then(|mut st| st.exists([column]))
                .map_err(|e| StoreError::open("reading the database schema", e))?;
            if !has {
                db.execute_batch(&format!("ALTER TABLE {table} ADD COLUMN {declaration}")).map_err(|e| StoreError::open("upgrading the database", e))?;
            }
        }
        // Temporary files of writes a crash interrupted are never under a final name: drop them.
        for dir in [root.join("bakes"), root.join("frames"), root.join("inputs")] {
            for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
                if entry.file_name().to_string_lossy().starts_with('.') {
                    let _ = std::fs::remove_file(entry.path());
                }
            }
        }
        let bytes = dir_bytes(&root.join("bakes")) + dir_bytes(&root.join("frames"));
        let frame_index = Mutex::new(list_frames(&root.join("frames")));
        Ok(Store { db: Mutex::new(db), root: root.to_path_buf(), bytes: bytes.into(), frame_cap, frame_index, changes: Changes::default(), unsettled: Default::default() })
    }

    /// How many writes so far may have taken a bake out of `succeeded`. A bake read as
    /// succeeded after this returned `n` is still succeeded while it returns `n` (but for the
    /// moment between such a write and its bump, the same gap as between any read and its use).
    pub fn unsettled(&self) -> u64 {
        self.unsettled.load(std::sync::atomic::Ordering::SeqCst)
    }

    fn unsettle(&self) {
        self.unsettled.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    }

    /// A cached frame was served from memory: it is now the most recently used on disk too
    /// (in the index only; its modification time, the order at the next start, is not moved).
    /// Called on the async runtime, so it never waits: while an eviction holds the index (it
    /// reads the database and deletes files), this use is not recorded.
    pub fn frame_used(&self, key: &str, ext: &str) {
        if let Ok(mut index) = self.frame_index.try_lock() {
            index.get(&format!("{key}.{ext}"));
        }
    }

    fn db(&self) -> std::sync::MutexGuard<'_, Connection> {
        self.db.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub fn get(&self, id: &str) -> Result<Option<Record>, StoreError> {
        self.db()
            .query_row("SELECT id, request, state, error, seconds, plan FROM bakes WHERE id = ?1", params![id], |r| {
                Ok(Record {
                    id: r.get(0)?,
                    request: r.get(1)?,
                    state: State::parse(&r.get::<_, String>(2)?),
                    error: r.get(3)?,
                    seconds: r.get(4)?,
                    plan: r.get(5)?,
                })
            })
            .optional()
            .map_err(StoreError::from)
    }

    /// Inserts a queued record unless one exists; returns the record as stored.
    pub fn insert_queued(&self, id: &str, request: &str) -> Result<(Record, bool), StoreError> {
        let db = self.db();
        let created = now_nanos();
        let inserted = db
            .execute(
                "INSERT OR IGNORE INTO bakes (id, request, state, created) VALUES (?1, ?2, 'queued', ?3)",
                params![id, request, created],
            )
            ?;
        drop(db);
        self.changes.bump();
        let record = self.get(id)?.ok_or_else(|| StoreError::Vanished(id.to_string()))?;
        Ok((record, inserted == 1))
    }

    /// Stores the state a run ended in (the run ended without a crash: its count is reset).
    pub fn set_state(&self, id: &str, state: State, error: Option<&str>, seconds: Option<f64>) -> Result<(), StoreError> {
        self.db()
            .execute("UPDATE bakes SET state = ?2, error = ?3, seconds = ?4, crashes = 0 WHERE id = ?1", params![id, state.as_str(), error, seconds])
            .map(|_| {
                if state != State::Succeeded {
                    self.unsettle();
                }
                self.changes.bump()
            })
            .map_err(StoreError::from)
    }

    /// Records the plan a bake followed.
    pub fn set_plan(&self, id: &str, plan: &str) -> Result<(), StoreError> {
        self.db().execute("UPDATE bakes SET plan = ?2 WHERE id = ?1", params![id, plan]).map(|_| ()).map_err(StoreError::from)
    }

    /// Records a render-farm job and its frames (pending); true if new. Posted again, the job
    /// takes the new priority and its failed frames are pending again.
    pub fn insert_job(&self, job: &Job, frames: std::ops::RangeInclusive<u32>) -> Result<bool, StoreError> {
        let mut db = self.db();
        let tx = db.transaction()?;
        let created = now_nanos();
        let n = tx
            .execute(
                "INSERT OR IGNORE INTO jobs (id, bake, priority, format, width, height, created) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
                params![job.id, job.bake, job.priority, job.format, job.width, job.height, created],
            )
            ?;
        if n == 1 {
            let mut insert = tx.prepare("INSERT INTO job_frames (job, frame, state) VALUES (?1, ?2, 'pending')")?;
            for f in frames {
                insert.execute(params![job.id, f])?;
            }
        } else {
            // Posted again: a retry. Its priority is the new one, and frames that failed (its
            // bake was canceled or failed, and has been queued again) render again.
            tx.execute("UPDATE jobs SET priority = ?2 WHERE id = ?1", params![job.id, job.priority])?;
            tx.execute("UPDATE job_frames SET state = 'pending', error = NULL WHERE job = ?1 AND state = 'failed'", params![job.id])?;
        }
        tx.commit()?;
        self.changes.bump();
        Ok(n == 1)
    }

    pub fn job(&self, id: &str) -> Result<Option<Job>, StoreError> {
        self.db()
            .query_row("SELECT id, bake, priority, format, width, height FROM jobs WHERE id = ?1", params![id], job_row)
            .optional()
            .map_err(StoreError::from)
    }

    /// The frames of a job with their states and errors, in order.
    pub fn job_frames(&self, id: &str) -> Result<Vec<(u32, FrameState, Option<String>)>, StoreError> {
        let db = self.db();
        let mut stmt = db.prepare("SELECT frame, state, error FROM job_frames WHERE job = ?1 ORDER BY frame")?;
        let rows = stmt.query_map(params![id], |r| Ok((r.get(0)?, FrameState::parse(&r.get::<_, String>(1)?), r.get(2)?)))?;
        rows.collect::<Result<Vec<_>, _>>().map_err(StoreError::from)
    }

    /// Jobs in the order they were accepted, `limit` of them after `after` (an id).
    pub fn jobs_page(&self, after: Option<&str>, limit: u32) -> Result<Vec<Job>, StoreError> {
        let db = self.db();
        let start: i64 = match after {
            Some(a) => db
                .query_row("SELECT created FROM jobs WHERE id = ?1", params![a], |r| r.get(0))
                .optional()
                ?
                .ok_or_else(|| StoreError::UnknownJob(a.to_string()))?,
            None => i64::MIN,
        };
        let mut stmt = db
            .prepare("SELECT id, bake, priority, format, width, height FROM jobs WHERE created > ?1 ORDER BY created, id LIMIT ?2")
            ?;
        let rows = stmt.query_map(params![start, limit], job_row)?;
        rows.collect::<Result<Vec<_>, _>>().map_err(StoreError::from)
    }

    /// The next pending frame whose bake is done, highest priority first, then oldest job, then
    /// frame order; also fails the pending frames of jobs whose bake failed or was canceled.
    pub fn next_job_frame(&self) -> Result<Option<(Job, u32)>, StoreError> {
        let db = self.db();
        let failed = db.execute(
            "UPDATE job_frames SET state = 'failed', error = 'the bake did not succeed'
             WHERE state = 'pending' AND job IN
               (SELECT j.id FROM jobs j JOIN bakes b ON b.id = j.bake WHERE b.state IN ('failed', 'canceled'))",
            [],
        )
        ?;
        if failed > 0 {
            self.changes.bump();
        }
        db.query_row(
            "SELECT j.id, j.bake, j.priority, j.format, j.width, j.height, f.frame
             FROM job_frames f JOIN jobs j ON j.id = f.job JOIN bakes b ON b.id = j.bake
             WHERE f.state = 'pending' AND b.state = 'succeeded'
             ORDER BY j.priority DESC, j.created, f.frame LIMIT 1",
            [],
            |r| Ok((job_row(r)?, r.get(6)?)),
        )
        .optional()
        .map_err(StoreError::from)
    }

    pub fn set_job_frame(&self, job: &str, frame: u32, state: FrameState, error: Option<&str>) -> Result<(), StoreError> {
        self.db()
            .execute("UPDATE job_frames SET state = ?3, error = ?4 WHERE job = ?1 AND frame = ?2", params![job, frame, state.as_str(), error])
            .map(|_| self.changes.bump())
            .map_err(StoreError::from)
    }

    /// Forgets the history older than `cutoff` (nanoseconds since the epoch) that nothing needs:
    /// jobs with every frame done or failed (and their frames), Idempotency-Keys, and failed or
    /// canceled bakes no remaining job names. Succeeded bakes stay (they are what the cache
    /// serves) and so does anything queued or running. Returns what went, in that order.
    pub fn collect(&self, cutoff: i64) -> Result<Collected, StoreError> {
        let mut db = self.db();
        let tx = db.transaction()?;
        let finished = "SELECT id FROM jobs j WHERE j.created < ?1
             AND NOT EXISTS (SELECT 1 FROM job_frames f WHERE f.job = j.id AND f.state IN ('pending', 'running'))";
        let frames = tx.execute(&format!("DELETE FROM job_frames WHERE job IN ({finished})"), params![cutoff])?;
        let jobs = tx.execute("DELETE FROM jobs WHERE created < ?1 AND NOT EXISTS (SELECT 1 FROM job_frames f WHERE f.job = jobs.id)", params![cutoff])?;
        let keys = tx.execute("DELETE FROM idempotency WHERE created < ?1", params![cutoff])?;
        let bakes = tx.execute(
            "DELETE FROM bakes WHERE created < ?1 AND state IN ('failed', 'canceled') AND NOT EXISTS (SELECT 1 FROM jobs j WHERE j.bake = bakes.id)",
            params![cutoff],
        )?;
        tx.commit()?;
        if bakes > 0 {
            self.unsettle();
        }
        Ok(Collected { jobs: jobs as u64, frames: frames as u64, keys: keys as u64, bakes: bakes as u64 })
    }

    /// Binds an Idempotency-Key to a request (`BakeJob::request_id`), or returns the request it is
    /// already bound to.
    pub fn idempotent(&self, key: &str, id: &str) -> Result<String, StoreError> {
        let db = self.db();
        db.execute("INSERT OR IGNORE INTO idempotency (key, id, created) VALUES (?1, ?2, ?3)", params![key, id, now_nanos()])?;
        db.query_row("SELECT id FROM idempotency WHERE key = ?1", params![key], |r| r.get(0)).map_err(StoreError::from)
    }

    /// Moves a bake from one of `from` to `to` atomically; false if it was in no state of `from`
    /// (someone else moved it first).
    pub fn transition(&self, id: &str, from: &[State], to: State) -> Result<bool, StoreError> {
        let db = self.db();
        // Queued anew by a request (a retry, a recomputation): its crash count starts again.
        let sql = if to == State::Queued {
            "UPDATE bakes SET state = ?3, error = NULL, crashes = 0 WHERE id = ?1 AND state = ?2"
        } else {
            "UPDATE bakes SET state = ?3, error = NULL WHERE id = ?1 AND state = ?2"
        };
        for f in from {
            let n = db.execute(sql, params![id, f.as_str(), to.as_str()])?;
            if n == 1 {
                drop(db);
                if *f == State::Succeeded {
                    self.unsettle();
                }
                self.changes.bump();
                return Ok(true);
            }
        }
        Ok(false)
    }

    /// After a restart: bakes that were running go back to the queue; returns every queued id in
    /// the order they were accepted.
    pub fn recover(&self) -> Result<Vec<String>, StoreError> {
        let db = self.db();
        // A bake still `running` was interrupted by the end of the process: count it, and one
        // that was running at `MAX_CRASHES` ends in a row (a bake that kills the server) fails
        // instead of looping.
        db.execute("UPDATE bakes SET crashes = crashes + 1 WHERE state = 'running'", [])?;
        db.execute(
            "UPDATE bakes SET state = 'failed', error = ?1 WHERE state = 'running' AND crashes >= ?2",
            params![format!("the server ended {MAX_CRASHES} times in a row while running this bake (crashed or killed); it is not retried on its own: submit it again to retry"), MAX_CRASHES],
        )?;
        db.execute("UPDATE bakes SET state = 'queued' WHERE state = 'running'", [])?;
        db.execute("UPDATE job_frames SET state = 'pending' WHERE state = 'running'", [])?;
        let mut stmt = db.prepare("SELECT id FROM bakes WHERE state = 'queued' ORDER BY created")?;
        let ids = stmt.query_map([], |r| r.get(0))?.collect::<Result<Vec<String>, _>>();
        ids.map_err(StoreError::from)
    }

    /// Number of bakes in each state.
    /// Job frames by state.
    pub fn job_frame_counts(&self) -> Result<Vec<(String, u64)>, StoreError> {
        let db = self.db();
        let mut stmt = db.prepare("SELECT state, COUNT(*) FROM job_frames GROUP BY state")?;
        let rows = stmt.query_map([], |r| Ok((r.get::<_, String>(0)?, r.get::<_, i64>(1)? as u64)))?;
        rows.collect::<Result<Vec<_>, _>>().map_err(StoreError::from)
    }

    pub fn counts(&self) -> Result<Vec<(String, u64)>, StoreError> {
        let db = self.db();
        let mut stmt = db.prepare("SELECT state, COUNT(*) FROM bakes GROUP BY state")?;
        let rows = stmt.query_map([], |r| Ok((r.get::<_, String>(0)?, r.get::<_, i64>(1)? as u64)))?;
        rows.collect::<Result<Vec<_>, _>>().map_err(StoreError::from)
    }

    /// Bytes of bakes and frames stored.
    pub fn bytes_stored(&self) -> u64 {
        self.bytes.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Writes a bake file atomically and counts it.
    pub fn put_bake(&self, id: &str, bytes: &[u8]) -> Result<(), StoreError> {
        let path = self.bake_path(id);
        let old = std::fs::metadata(&path).map_or(0, |m| m.len());
        crate::fsutil::write_atomic(&path, bytes)?;
        self.bytes.fetch_add(bytes.len() as u64, std::sync::atomic::Ordering::Relaxed);
        self.bytes.fetch_sub(old.min(self.bytes_stored()), std::sync::atomic::Ordering::Relaxed);
        Ok(())
    }

    /// Evicts cached frames, least recently used first (sparing `pinned_frames`), until they
    /// fit the cap. The order comes from the in-memory index, so nothing lists the directory.
    fn evict_frames(&self) {
        let mut index = self.frame_index.lock().unwrap_or_else(|e| e.into_inner());
        if index.total() <= self.frame_cap {
            return;
        }
        let pinned = self.pinned_frames().unwrap_or_default();
        // The least recently used unpinned frames whose bytes cover the excess, oldest first.
        let mut excess = index.total() - self.frame_cap;
        let victims: Vec<String> = index
            .oldest_first()
            .filter(|(name, _)| !pinned.contains(name.split('.').next().unwrap_or("")))
            .take_while(|(_, len)| {
                let more = excess > 0;
                excess = excess.saturating_sub(*len);
                more
            })
            .map(|(name, _)| name.to_string())
            .collect();
        let dir = self.root.join("frames");
        for name in victims {
            let path = dir.join(&name);
            let gone = match std::fs::remove_file(&path) {
                Ok(()) => true,
                Err(e) => e.kind() == std::io::ErrorKind::NotFound,
            };
            if gone {
                let _ = std::fs::remove_file(checksum_path(&path));
                if let Some((len, ())) = index.remove(&name) {
                    self.bytes.fetch_sub(len.min(self.bytes_stored()), std::sync::atomic::Ordering::Relaxed);
                }
            }
        }
    }

    /// Keys of the rendered frames of unfinished jobs (some frame still pending or running):
    /// the job still needs them, so eviction leaves them. Once every frame of a job is done or
    /// failed, its frames are ordinary cache entries again.
    fn pinned_frames(&self) -> Result<std::collections::HashSet<String>, StoreError> {
        let db = self.db();
        let mut stmt = db
            .prepare(
                // The jobs still rendering first (through the state index), then their done frames:
                // linear in the frames, where a per-frame EXISTS was quadratic in a job's size.
                "WITH active AS (SELECT DISTINCT job FROM job_frames WHERE state IN ('pending', 'running'))
                 SELECT j.bake, j.format, j.width, j.height, f.frame
                 FROM active a JOIN jobs j ON j.id = a.job JOIN job_frames f ON f.job = a.job
                 WHERE f.state = 'done'",
            )
            ?;
        let rows = stmt
            .query_map([], |r| {
                Ok(frame_key(&r.get::<_, String>(0)?, r.get(4)?, &r.get::<_, String>(1)?, r.get(2)?, r.get(3)?))
            })
            ?;
        rows.collect::<Result<_, _>>().map_err(StoreError::from)
    }

    /// Keeps the bytes of a file a request names, content-addressed: `inputs/<hash>.<ext>`
    /// (relative to the store's root, as the bake reads it), written once. A bake reads this
    /// copy, never the original, so a file changed after the submission cannot reach a bake
    /// under the old content's id.
    pub fn put_input(&self, hash: &str, ext: &str, bytes: &[u8]) -> Result<String, StoreError> {
        let name = if ext.is_empty() { format!("inputs/{hash}") } else { format!("inputs/{hash}.{ext}") };
        let path = self.root.join(&name);
        if !path.is_file() {
            crate::fsutil::write_atomic(&path, bytes)?;
        }
        Ok(name)
    }

    /// The directory the stored requests' input paths are relative to.
    pub fn root(&self) -> &std::path::Path {
        &self.root
    }

    pub fn bake_path(&self, id: &str) -> PathBuf {
        self.root.join("bakes").join(format!("{id}.hbake"))
    }

    /// The size of a cached frame's file, if it is cached.
    pub fn frame_len(&self, key: &str, ext: &str) -> Option<u64> {
        std::fs::metadata(self.root.join("frames").join(format!("{key}.{ext}"))).ok().filter(|m| m.is_file()).map(|m| m.len())
    }

    /// A cached frame, if present and intact (its blake3 is stored beside it).
    pub fn frame(&self, key: &str, ext: &str) -> Option<Vec<u8>> {
        let path = self.root.join("frames").join(format!("{key}.{ext}"));
        let bytes = std::fs::read(&path).ok()?;
        let sum = std::fs::read(checksum_path(&path)).ok()?;
        if blake3::hash(&bytes).as_bytes()[..] == sum[..] {
            // Used: move it to the back of the eviction order (in memory, and on disk for the
            // next start).
            if let Ok(f) = std::fs::File::options().append(true).open(&path) {
                let _ = f.set_modified(std::time::SystemTime::now());
            }
            self.frame_index.lock().unwrap_or_else(|e| e.into_inner()).insert(&format!("{key}.{ext}"), bytes.len() as u64 + sum.len() as u64, ());
            Some(bytes)
        } else {
            None
        }
    }

    /// Stores a frame (checksum first, then the frame: a frame without a matching checksum is
    /// never served).
    pub fn put_frame(&self, key: &str, ext: &str, bytes: &[u8]) -> Result<(), StoreError> {
        let path = self.root.join("frames").join(format!("{key}.{ext}"));
        crate::fsutil::write_atomic(&checksum_path(&path), blake3::hash(bytes).as_bytes())?;
        crate::fsutil::write_atomic(&path, bytes)?;
        self.bytes.fetch_add(bytes.len() as u64 + 32, std::sync::atomic::Ordering::Relaxed);
        self.frame_index.lock().unwrap_or_else(|e| e.into_inner()).insert(&format!("{key}.{ext}"), bytes.len() as u64 + 32, ());
        self.evict_frames();
        Ok(())
    }
}

/// The cached frames in `dir` by last use (their checksums counted with them), oldest
/// modification first.
fn list_frames(dir: &Path) -> Lru<()> {
    let mut found: Vec<(std::time::SystemTime, String, u64)> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_str()?.to_string();
            if name.ends_with(".b3") || name.starts_with('.') {
                return None;
            }
            let m = e.metadata().ok()?;
            let sum = std::fs::metadata(checksum_path(&e.path())).map_or(0, |m| m.len());
            Some((m.modified().ok()?, name, m.len() + sum))
        })
        .collect();
    found.sort();
    let mut index = Lru::default();
    for (_, name, len) in found {
        index.insert(&name, len, ());
    }
    index
}

/// The checksum file of a stored frame: `KEY.EXT.b3` beside `KEY.EXT`.
fn checksum_path(frame: &std::path::Path) -> PathBuf {
    let mut name = frame.as_os_str().to_owned();
    name.push(".b3");
    PathBuf::from(name)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A store in `dir` with a frame cap of `cap` bytes and one succeeded bake, `b`.
    fn with_bake_b(dir: &Path, cap: u64) -> Store {
        let store = Store::open(dir, cap).unwrap();
        store.insert_queued("b", "{}").unwrap();
        store.set_state("b", State::Succeeded, None, None).unwrap();
        store
    }

    #[test]
    fn pinned_frames_are_the_done_frames_of_jobs_still_rendering_at_farm_scale() {
        let dir = tempfile::tempdir().unwrap();
        let store = with_bake_b(dir.path(), 1 << 30);
        // One job of 40,000 frames, all done but one; one finished job of 100.
        let big = Job { id: "big".into(), bake: "b".into(), priority: 0, format: "png".into(), width: 8, height: 8 };
        let done = Job { id: "done".into(), bake: "b".into(), priority: 0, format: "png".into(), width: 16, height: 16 };
        store.insert_job(&big, 0..=39_999).unwrap();
        store.insert_job(&done, 0..=99).unwrap();
        store.db().execute("UPDATE job_frames SET state = 'done' WHERE NOT (job = 'big' AND frame = 0)", []).unwrap();
        let started = std::time::Instant::now();
        let pinned = store.pinned_frames().unwrap();
        eprintln!("pinned_frames over 40,100 job frames: {:?}", started.elapsed());
        assert_eq!(pinned.len(), 39_999);
        assert!(pinned.contains(&frame_key("b", 39_999, "png", 8, 8)) && !pinned.contains(&frame_key("b", 0, "png", 8, 8)));
        assert!(!pinned.contains(&frame_key("b", 1, "png", 16, 16)));
        // Finished, nothing is pinned.
        store.set_job_frame("big", 0, FrameState::Done, None).unwrap();
        assert!(store.pinned_frames().unwrap().is_empty());
    }

    #[test]
    fn collection_forgets_old_finished_history_and_keeps_what_is_needed() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path(), 1 << 30).unwrap();
        for (id, state) in [("ok", State::Succeeded), ("bad", State::Failed), ("gone", State::Canceled), ("wait", State::Queued)] {
            store.insert_queued(id, "{}").unwrap();
            store.set_state(id, state, None, None).unwrap();
        }
        let job = |id: &str, bake: &str| Job { id: id.into(), bake: bake.into(), priority: 0, format: "png".into(), width: 8, height: 8 };
        store.insert_job(&job("old-done", "ok"), 0..=1).unwrap();
        store.insert_job(&job("old-active", "ok"), 0..=1).unwrap();
        store.insert_job(&job("new-done", "ok"), 0..=0).unwrap();
        store.insert_job(&job("old-failed", "bad"), 0..=0).unwrap();
        for (j, f, st) in [("old-done", 0, FrameState::Done), ("old-done", 1, FrameState::Failed), ("old-active", 0, FrameState::Done), ("new-done", 0, FrameState::Done), ("old-failed", 0, FrameState::Failed)] {
            store.set_job_frame(j, f, st, None).unwrap();
        }
        store.idempotent("old-key", "ok").unwrap();
        let cutoff = now_nanos();
        store.idempotent("new-key", "ok").unwrap();
        // Everything above is "old" but the new job and key, made after the cutoff.
        store.db().execute("UPDATE jobs SET created = created - 1000000000000 WHERE id LIKE 'old-%'", []).unwrap();
        store.db().execute("UPDATE bakes SET created = 0", []).unwrap();
        store.db().execute("UPDATE jobs SET created = ?1 WHERE id = 'new-done'", params![cutoff + 1]).unwrap();
        let c = store.collect(cutoff).unwrap();
        assert_eq!(c, Collected { jobs: 2, frames: 3, keys: 1, bakes: 2 });
        assert!(store.job("old-done").unwrap().is_none() && store.job("old-failed").unwrap().is_none());
        assert!(store.job("old-active").unwrap().is_some() && store.job("new-done").unwrap().is_some());
        assert_eq!(store.job_frames("old-active").unwrap().len(), 2);
        // The succeeded bake (the cache's value) and the queued one stay; the failed and the
        // canceled ones, named by no job now, go.
        let left: Vec<String> = ["ok", "bad", "gone", "wait"].iter().filter(|id| store.get(id).unwrap().is_some()).map(|s| s.to_string()).collect();
        assert_eq!(left, ["ok", "wait"]);
        assert_eq!(store.idempotent("old-key", "other").unwrap(), "other", "an old key is free again");
        assert_eq!(store.idempotent("new-key", "other").unwrap(), "ok");
        // Nothing more to collect.
        assert_eq!(store.collect(cutoff).unwrap(), Collected::default());
    }

    #[test]
    fn eviction_spares_the_frames_of_an_unfinished_job() {
        let dir = tempfile::tempdir().unwrap();
        // Room for about two 1000-byte frames (each also keeps a 32-byte checksum).
        let store = with_bake_b(dir.path(), 2_100);
        let job = Job { id: "j".into(), bake: "b".into(), priority: 0, format: "png".into(), width: 8, height: 8 };
        store.insert_job(&job, 0..=2).unwrap();
        let key = |n| frame_key("b", n, "png", 8, 8);
        for n in 0..2 {
            store.put_frame(&key(n), "png", &[n as u8; 1000]).unwrap();
            store.set_job_frame("j", n, FrameState::Done, None).unwrap();
        }
        // Other frames come and go; the job's two stay although they are the oldest.
        for other in 0..4u8 {
            store.put_frame(&format!("other{other}"), "png", &[other; 1000]).unwrap();
            assert_eq!(store.frame(&key(0), "png"), Some(vec![0; 1000]), "after other frame {other}");
            assert_eq!(store.frame(&key(1), "png"), Some(vec![1; 1000]));
        }
        // Finished, the job's frames are ordinary entries again and the oldest go first.
        store.put_frame(&key(2), "png", &[2; 1000]).unwrap();
        store.set_job_frame("j", 2, FrameState::Done, None).unwrap();
        std::thread::sleep(std::time::Duration::from_millis(20));
        store.put_frame("late", "png", &[9; 1000]).unwrap();
        // Frame 2 came while 0 and 1 were pinned and filled the cap: it was evicted at once.
        // Now least recently used first: 0 (read just before 1) goes, 1 and the late frame
        // stay, each with its checksum, and nothing else is left on disk.
        let kept: Vec<u32> = (0..3).filter(|&n| store.frame(&key(n), "png").is_some()).collect();
        assert_eq!(kept, vec![1], "the job's frames kept");
        assert!(store.frame("late", "png").is_some());
        let mut names: Vec<String> = std::fs::read_dir(dir.path().join("frames")).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        names.sort();
        assert_eq!(names, vec![format!("{}.png", key(1)), format!("{}.png.b3", key(1)), "late.png".into(), "late.png.b3".into()]);
        assert_eq!(store.bytes_stored(), 2 * 1032);
    }

    #[test]
    fn job_frames_come_highest_priority_first_then_oldest_job_then_frame_order() {
        let dir = tempfile::tempdir().unwrap();
        let store = with_bake_b(dir.path(), 1 << 20);
        let job = |id: &str, priority: i64| Job { id: id.into(), bake: "b".into(), priority, format: "png".into(), width: 8, height: 8 };
        // Submitted low, high, then another high: the two high jobs first (older first), each in
        // frame order, then the low one.
        store.insert_job(&job("low", 0), 0..=1).unwrap();
        store.insert_job(&job("high", 5), 3..=4).unwrap();
        store.insert_job(&job("high2", 5), 0..=0).unwrap();
        let mut order = Vec::new();
        while let Some((j, f)) = store.next_job_frame().unwrap() {
            store.set_job_frame(&j.id, f, FrameState::Done, None).unwrap();
            order.push(format!("{}:{f}", j.id));
        }
        assert_eq!(order, ["high:3", "high:4", "high2:0", "low:0", "low:1"]);
    }

    #[test]
    fn the_frame_cache_evicts_the_least_recently_used_first() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path(), 2_100).unwrap();
        let pause = || std::thread::sleep(std::time::Duration::from_millis(20));
        store.put_frame("a", "png", &[1; 1000]).unwrap();
        pause();
        store.put_frame("b", "png", &[2; 1000]).unwrap();
        pause();
        // Reading a makes b the least recently used, though a was written first.
        assert!(store.frame("a", "png").is_some());
        pause();
        store.put_frame("c", "png", &[3; 1000]).unwrap();
        assert!(store.frame("b", "png").is_none(), "b was the least recently used");
        assert_eq!(store.frame("a", "png"), Some(vec![1; 1000]));
        assert_eq!(store.frame("c", "png"), Some(vec![3; 1000]));
    }

    #[test]
    fn opening_drops_the_temporary_files_of_interrupted_writes() {
        let dir = tempfile::tempdir().unwrap();
        drop(Store::open(dir.path(), 1 << 20).unwrap());
        std::fs::write(dir.path().join("frames/.abc.png.tmp123.0"), b"half").unwrap();
        std::fs::write(dir.path().join("bakes/.x.hbake.tmp9.1"), b"half").unwrap();
        let store = Store::open(dir.path(), 1 << 20).unwrap();
        assert_eq!(std::fs::read_dir(dir.path().join("frames")).unwrap().count(), 0);
        assert_eq!(std::fs::read_dir(dir.path().join("bakes")).unwrap().count(), 0);
        assert_eq!(store.bytes_stored(), 0);
    }

    #[test]
    fn a_change_wakes_a_waiter() {
        let store = std::sync::Arc::new(Store::open(tempfile::tempdir().unwrap().path(), 1 << 20).unwrap());
        let seen = store.changes.current();
        let s2 = store.clone();
        let t = std::thread::spawn(move || {
            s2.changes.wait_past(seen, std::time::Duration::from_secs(60));
            s2.changes.current()
        });
        store.insert_queued("b", "{}").unwrap();
        assert!(t.join().unwrap() > seen);
    }
}
