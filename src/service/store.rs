//! Durable state of the service: bake records in SQLite (`hairbake.db`), bake files and rendered
//! frames as content-addressed files (`bakes/<id>.hbake`, `frames/<etag>.<ext>`), each written
//! atomically (`fsutil`). Bake files carry their own checksum and are verified on every read;
//! a frame file is stored with its blake3 next to it and verified too, so a corrupt entry is
//! recomputed, never served.

use rusqlite::{Connection, OptionalExtension, params};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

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
}

fn dir_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir).map_or(0, |entries| entries.flatten().filter_map(|e| e.metadata().ok()).map(|m| m.len()).sum())
}

impl Store {
    /// Opens (creating if needed) the store in `root`, keeping frames to `frame_cap` bytes.
    pub fn open(root: &Path, frame_cap: u64) -> Result<Store, String> {
        for dir in [root.to_path_buf(), root.join("bakes"), root.join("frames")] {
            std::fs::create_dir_all(&dir).map_err(|e| format!("creating {}: {e}", dir.display()))?;
        }
        let db = Connection::open(root.join("hairbake.db")).map_err(|e| format!("opening the database: {e}"))?;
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
             CREATE TABLE IF NOT EXISTS idempotency (
                 key TEXT PRIMARY KEY,
                 id TEXT NOT NULL
             );",
        )
        .map_err(|e| format!("preparing the database: {e}"))?;
        let bytes = dir_bytes(&root.join("bakes")) + dir_bytes(&root.join("frames"));
        Ok(Store { db: Mutex::new(db), root: root.to_path_buf(), bytes: bytes.into(), frame_cap })
    }

    fn db(&self) -> std::sync::MutexGuard<'_, Connection> {
        self.db.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub fn get(&self, id: &str) -> Result<Option<Record>, String> {
        self.db()
            .query_row("SELECT id, request, state, error, seconds FROM bakes WHERE id = ?1", params![id], |r| {
                Ok(Record {
                    id: r.get(0)?,
                    request: r.get(1)?,
                    state: State::parse(&r.get::<_, String>(2)?),
                    error: r.get(3)?,
                    seconds: r.get(4)?,
                })
            })
            .optional()
            .map_err(|e| e.to_string())
    }

    /// Inserts a queued record unless one exists; returns the record as stored.
    pub fn insert_queued(&self, id: &str, request: &str) -> Result<(Record, bool), String> {
        let db = self.db();
        let created = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as i64);
        let inserted = db
            .execute(
                "INSERT OR IGNORE INTO bakes (id, request, state, created) VALUES (?1, ?2, 'queued', ?3)",
                params![id, request, created],
            )
            .map_err(|e| e.to_string())?;
        drop(db);
        let record = self.get(id)?.ok_or("record vanished")?;
        Ok((record, inserted == 1))
    }

    pub fn set_state(&self, id: &str, state: State, error: Option<&str>, seconds: Option<f64>) -> Result<(), String> {
        self.db()
            .execute("UPDATE bakes SET state = ?2, error = ?3, seconds = ?4 WHERE id = ?1", params![id, state.as_str(), error, seconds])
            .map(|_| ())
            .map_err(|e| e.to_string())
    }

    /// Binds an Idempotency-Key to a bake id, or returns the id it is already bound to.
    pub fn idempotent(&self, key: &str, id: &str) -> Result<String, String> {
        let db = self.db();
        db.execute("INSERT OR IGNORE INTO idempotency (key, id) VALUES (?1, ?2)", params![key, id]).map_err(|e| e.to_string())?;
        db.query_row("SELECT id FROM idempotency WHERE key = ?1", params![key], |r| r.get(0)).map_err(|e| e.to_string())
    }

    /// Moves a bake from one of `from` to `to` atomically; false if it was in no state of `from`
    /// (someone else moved it first).
    pub fn transition(&self, id: &str, from: &[State], to: State) -> Result<bool, String> {
        let db = self.db();
        for f in from {
            let n = db
                .execute("UPDATE bakes SET state = ?3, error = NULL WHERE id = ?1 AND state = ?2", params![id, f.as_str(), to.as_str()])
                .map_err(|e| e.to_string())?;
            if n == 1 {
                return Ok(true);
            }
        }
        Ok(false)
    }

    /// After a restart: bakes that were running go back to the queue; returns every queued id in
    /// the order they were accepted.
    pub fn recover(&self) -> Result<Vec<String>, String> {
        let db = self.db();
        db.execute("UPDATE bakes SET state = 'queued' WHERE state = 'running'", []).map_err(|e| e.to_string())?;
        let mut stmt = db.prepare("SELECT id FROM bakes WHERE state = 'queued' ORDER BY created").map_err(|e| e.to_string())?;
        let ids = stmt.query_map([], |r| r.get(0)).map_err(|e| e.to_string())?.collect::<Result<Vec<String>, _>>();
        ids.map_err(|e| e.to_string())
    }

    /// Number of bakes in each state.
    pub fn counts(&self) -> Result<Vec<(String, u64)>, String> {
        let db = self.db();
        let mut stmt = db.prepare("SELECT state, COUNT(*) FROM bakes GROUP BY state").map_err(|e| e.to_string())?;
        let rows = stmt.query_map([], |r| Ok((r.get::<_, String>(0)?, r.get::<_, i64>(1)? as u64))).map_err(|e| e.to_string())?;
        rows.collect::<Result<Vec<_>, _>>().map_err(|e| e.to_string())
    }

    /// Bytes of bakes and frames stored.
    pub fn bytes_stored(&self) -> u64 {
        self.bytes.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Writes a bake file atomically and counts it.
    pub fn put_bake(&self, id: &str, bytes: &[u8]) -> Result<(), String> {
        let path = self.bake_path(id);
        let old = std::fs::metadata(&path).map_or(0, |m| m.len());
        crate::fsutil::write_atomic(&path, bytes)?;
        self.bytes.fetch_add(bytes.len() as u64, std::sync::atomic::Ordering::Relaxed);
        self.bytes.fetch_sub(old.min(self.bytes_stored()), std::sync::atomic::Ordering::Relaxed);
        Ok(())
    }

    /// Evicts the least recently used frames until the frames fit the cap.
    fn evict_frames(&self) {
        let dir = self.root.join("frames");
        let mut frames: Vec<(std::time::SystemTime, PathBuf, u64)> = std::fs::read_dir(&dir)
            .map(|e| {
                e.flatten()
                    .filter_map(|e| {
                        let m = e.metadata().ok()?;
                        Some((m.modified().ok()?, e.path(), m.len()))
                    })
                    .collect()
            })
            .unwrap_or_default();
        let mut total: u64 = frames.iter().map(|f| f.2).sum();
        if total <= self.frame_cap {
            return;
        }
        frames.sort();
        for (_, path, len) in frames {
            if total <= self.frame_cap {
                break;
            }
            if std::fs::remove_file(&path).is_ok() {
                total -= len;
                self.bytes.fetch_sub(len.min(self.bytes_stored()), std::sync::atomic::Ordering::Relaxed);
            }
        }
    }

    pub fn bake_path(&self, id: &str) -> PathBuf {
        self.root.join("bakes").join(format!("{id}.hbake"))
    }

    /// A cached frame, if present and intact (its blake3 is stored beside it).
    pub fn frame(&self, key: &str, ext: &str) -> Option<Vec<u8>> {
        let path = self.root.join("frames").join(format!("{key}.{ext}"));
        let bytes = std::fs::read(&path).ok()?;
        let sum = std::fs::read(path.with_extension(format!("{ext}.b3"))).ok()?;
        if blake3::hash(&bytes).as_bytes()[..] == sum[..] {
            // Used: move it to the back of the eviction order.
            if let Ok(f) = std::fs::File::options().append(true).open(&path) {
                let _ = f.set_modified(std::time::SystemTime::now());
            }
            Some(bytes)
        } else {
            None
        }
    }

    /// Stores a frame (checksum first, then the frame: a frame without a matching checksum is
    /// never served).
    pub fn put_frame(&self, key: &str, ext: &str, bytes: &[u8]) -> Result<(), String> {
        let path = self.root.join("frames").join(format!("{key}.{ext}"));
        crate::fsutil::write_atomic(&path.with_extension(format!("{ext}.b3")), blake3::hash(bytes).as_bytes())?;
        crate::fsutil::write_atomic(&path, bytes)?;
        self.bytes.fetch_add(bytes.len() as u64 + 32, std::sync::atomic::Ordering::Relaxed);
        self.evict_frames();
        Ok(())
    }
}
