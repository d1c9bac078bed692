//! Durable state of the service: the records (`records`: SQLite in `DIR/hairbake.db` by default,
//! or PostgreSQL), bake files and rendered frames as content-addressed files (`bakes/<id>.hbake`,
//! `frames/<etag>.<ext>`), each written atomically (`fsutil`). Bake files carry their own
//! checksum and are verified on every read; a frame file is stored with its blake3 next to it and
//! verified too, so a corrupt entry is recomputed, never served.

use super::lru::Lru;
pub use super::records::{
    BakeClaim, BakeOutcome, Cancel, Changes, Collected, FrameClaim, FrameState, Job, MAX_CRASHES, Record, Records, Renewal, State, StoreError,
    Submitted, now_nanos,
};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// The cache key of frame `n` of bake `id` as `format` at `w` x `h`, drawn by this build's code
/// (`service::CODE`: a frame cached by another build is not served).
pub fn frame_key(id: &str, n: u32, format: &str, w: u32, h: u32) -> String {
    frame_key_for(id, n, format, w, h, super::CODE)
}

/// `frame_key` as a build of `code` makes it.
pub fn frame_key_for(id: &str, n: u32, format: &str, w: u32, h: u32, code: &str) -> String {
    crate::bake::file::hex(blake3::hash(format!("{id}/{n}/{format}/{w}x{h}/{code}").as_bytes()).as_bytes())
}

/// Where the records live.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub enum Database {
    /// SQLite in `DIR/hairbake.db`: one server alone on its `--data`.
    #[default]
    Sqlite,
    /// PostgreSQL at this connection string, shared by many API nodes and workers.
    Postgres(String),
}

impl std::str::FromStr for Database {
    type Err = String;

    /// `sqlite` (the default), or a `postgres://` / `postgresql://` URL.
    fn from_str(s: &str) -> Result<Database, String> {
        if s == "sqlite" {
            Ok(Database::Sqlite)
        } else if s.starts_with("postgres://") || s.starts_with("postgresql://") {
            Ok(Database::Postgres(s.to_string()))
        } else {
            Err(format!("{}: expected `sqlite` or a postgres://USER@HOST/DB URL", super::records::postgres::redacted(s)))
        }
    }
}

/// The records and the file store. Derefs to the records (`Records`).
pub struct Store {
    records: Box<dyn Records>,
    root: PathBuf,
    /// Bytes of bakes and frames on disk (kept as files come and go).
    bytes: std::sync::atomic::AtomicU64,
    /// Frames are evicted, least recently used first, beyond this many bytes. Bakes never are.
    frame_cap: u64,
    /// The cached frames in order of last use, with their sizes: listed from the directory once,
    /// at open (by modification time, which a hit also moves), then kept up to date.
    frame_index: Mutex<Lru<()>>,
    /// Bumped on every write.
    pub changes: Arc<Changes>,
}

impl std::ops::Deref for Store {
    type Target = dyn Records + 'static;

    fn deref(&self) -> &(dyn Records + 'static) {
        &*self.records
    }
}

fn dir_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir).map_or(0, |entries| entries.flatten().filter_map(|e| e.metadata().ok()).map(|m| m.len()).sum())
}

impl Store {
    /// Opens (creating if needed) the store in `root` with its records in SQLite there, keeping
    /// frames to `frame_cap` bytes.
    pub fn open(root: &Path, frame_cap: u64) -> Result<Store, StoreError> {
        Store::open_with(root, frame_cap, &Database::Sqlite, root)
    }

    /// `open` with the records in `database` (SQLite: in `data`), the files in `root` (shared with
    /// other processes when it is not `data`).
    pub fn open_with(root: &Path, frame_cap: u64, database: &Database, data: &Path) -> Result<Store, StoreError> {
        for dir in [data.to_path_buf(), root.to_path_buf(), root.join("bakes"), root.join("frames"), root.join("inputs")] {
            std::fs::create_dir_all(&dir).map_err(|e| StoreError::open(format!("creating {}", dir.display()), e))?;
        }
        let changes = Arc::new(Changes::default());
        let records: Box<dyn Records> = match database {
            Database::Sqlite => Box::new(super::records::sqlite::Sqlite::open(&data.join("hairbake.db"), changes.clone())?),
            Database::Postgres(url) => Box::new(super::records::postgres::Postgres::open(url, changes.clone())?),
        };
        // Temporary files of writes a crash interrupted are never under a final name: drop them.
        // A store of this process alone (inside its locked `--data`) drops them all; a shared
        // one only those an hour old, so that another process's write in flight is left alone.
        let shared = root != data;
        let stale = |entry: &std::fs::DirEntry| {
            !shared || entry.metadata().and_then(|m| m.modified()).is_ok_and(|t| t.elapsed().is_ok_and(|age| age > std::time::Duration::from_secs(3600)))
        };
        for dir in [root.join("bakes"), root.join("frames"), root.join("inputs")] {
            for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
                if entry.file_name().to_string_lossy().starts_with('.') && stale(&entry) {
                    let _ = std::fs::remove_file(entry.path());
                }
            }
        }
        let bytes = dir_bytes(&root.join("bakes")) + dir_bytes(&root.join("frames"));
        let frame_index = Mutex::new(list_frames(&root.join("frames")));
        Ok(Store { records, root: root.to_path_buf(), bytes: bytes.into(), frame_cap, frame_index, changes })
    }

    /// How many writes so far may have taken a bake out of `succeeded` (`Changes::unsettled`).
    pub fn unsettled(&self) -> u64 {
        self.changes.unsettled()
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
        Ok(self.records.pinned_frames()?.into_iter().map(|p| frame_key(&p.bake, p.frame, &p.format, p.width, p.height)).collect())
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
        store.submit("b", "{}", 1).unwrap();
        let claim = store.claim_bake("test", now_nanos(), i64::MAX).unwrap().unwrap();
        store.finish_bake(&claim, &BakeOutcome::Succeeded { seconds: 0.0 }).unwrap();
        store
    }

    /// Renders frame `n` of job `j` (claims frames in order until it gets it) and ends it `state`.
    fn finish(store: &Store, j: &str, n: u32, state: FrameState) {
        let claim = store.claim_frame("test", now_nanos(), i64::MAX).unwrap().unwrap();
        assert_eq!((claim.job.id.as_str(), claim.frame), (j, n));
        assert!(store.finish_frame(&claim, state, None).unwrap());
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
            finish(&store, "j", n, FrameState::Done);
        }
        // Other frames come and go; the job's two stay although they are the oldest.
        for other in 0..4u8 {
            store.put_frame(&format!("other{other}"), "png", &[other; 1000]).unwrap();
            assert_eq!(store.frame(&key(0), "png"), Some(vec![0; 1000]), "after other frame {other}");
            assert_eq!(store.frame(&key(1), "png"), Some(vec![1; 1000]));
        }
        // Finished, the job's frames are ordinary entries again and the oldest go first.
        store.put_frame(&key(2), "png", &[2; 1000]).unwrap();
        finish(&store, "j", 2, FrameState::Done);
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
    fn a_shared_store_leaves_the_fresh_temporary_files_of_other_writers() {
        let dir = tempfile::tempdir().unwrap();
        let (store, data) = (dir.path().join("store"), dir.path().join("data"));
        drop(Store::open_with(&store, 1 << 20, &Database::Sqlite, &data).unwrap());
        let fresh = store.join("bakes/.x.hbake.tmp1.0");
        let old = store.join("bakes/.y.hbake.tmp2.0");
        std::fs::write(&fresh, b"half").unwrap();
        std::fs::write(&old, b"half").unwrap();
        let f = std::fs::File::options().append(true).open(&old).unwrap();
        f.set_modified(std::time::SystemTime::now() - std::time::Duration::from_secs(7200)).unwrap();
        drop(Store::open_with(&store, 1 << 20, &Database::Sqlite, &data).unwrap());
        assert!(fresh.exists() && !old.exists());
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
        store.submit("b", "{}", 1).unwrap();
        assert!(t.join().unwrap() > seen);
    }

    #[test]
    fn a_database_is_sqlite_or_a_postgres_url() {
        assert_eq!("sqlite".parse::<Database>(), Ok(Database::Sqlite));
        assert_eq!("postgres://u@h/db".parse::<Database>(), Ok(Database::Postgres("postgres://u@h/db".into())));
        let e = "mysql://u:pw@h/db".parse::<Database>().unwrap_err();
        assert!(e.contains("expected `sqlite` or a postgres://") && !e.contains("pw"), "{e}");
    }
}
