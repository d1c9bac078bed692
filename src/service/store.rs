//! Durable state of the service: the records (`records`: SQLite in `DIR/hairbake.db` by default,
//! or PostgreSQL), bake files, input copies and rendered frames as named files (`bakes/<id>.hbake`,
//! `inputs/<blake3>.<ext>`, `frames/<key>.<ext>`), locally each written atomically (`fsutil`),
//! in a shared tier each written whole (`objects`). Bake files carry their own checksum and are
//! verified on every read; a frame file is stored with its blake3 next to it and verified too,
//! an input by the hash in its name, so a corrupt entry is recomputed, never served.

use super::lru::Lru;
pub use super::objects::{Location, Objects};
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

/// How long a probe of the shared tier answers for (`Store::probe_shared`).
const PROBE_EVERY: std::time::Duration = std::time::Duration::from_secs(10);

/// The records and the file store. Derefs to the records (`Records`).
///
/// The files live in two tiers. The local tier (`root`) holds every file this process reads:
/// without a shared tier it is the whole store, in `--data` (frames evicted beyond the cap,
/// bakes and inputs never); with one (`--store`, `objects`) it is a cache of it in
/// `--data/cache`, everything in it evicted least recently used first beyond the cap, and
/// every miss fetched from the shared tier and verified before it is kept.
pub struct Store {
    records: Box<dyn Records>,
    root: PathBuf,
    shared: Option<Objects>,
    /// Bytes of the local tier's files (kept as files come and go).
    bytes: std::sync::atomic::AtomicU64,
    /// Evictable files are evicted, least recently used first, beyond this many bytes.
    cap: u64,
    /// The evictable files (names relative to `root`: `frames/KEY.EXT`, with a shared tier also
    /// `bakes/ID.hbake` and `inputs/HASH.EXT`) in order of last use, with their sizes: listed
    /// from the directories once, at open (by modification time, which a use also moves), then
    /// kept up to date.
    index: Mutex<Lru<()>>,
    /// Inputs a scene being built reads: never evicted meanwhile (`Store::fetch_inputs`).
    in_use: Mutex<std::collections::HashMap<String, usize>>,
    /// The last probe of the shared tier, and when (`probe_shared`).
    probed: Mutex<Option<(std::time::Instant, Result<(), String>)>>,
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

/// The inputs (store-relative `inputs/...` paths) a stored scene reads.
pub fn input_names(scene: &crate::scene::desc::SceneDesc) -> Vec<String> {
    let mut scene = scene.clone();
    let mut names: Vec<String> = super::api::file_refs(&mut scene).into_iter().map(|(_, p)| p.clone()).filter(|p| p.starts_with("inputs/")).collect();
    names.sort();
    names.dedup();
    names
}

/// Inputs held in the local tier until this is dropped (`Store::fetch_inputs`).
pub struct InUse<'a> {
    store: &'a Store,
    names: Vec<String>,
}

impl Drop for InUse<'_> {
    fn drop(&mut self) {
        let mut in_use = self.store.in_use.lock().unwrap_or_else(|e| e.into_inner());
        for name in &self.names {
            if let Some(n) = in_use.get_mut(name) {
                *n -= 1;
                if *n == 0 {
                    in_use.remove(name);
                }
            }
        }
    }
}

impl Store {
    /// Opens (creating if needed) the store in `root` with its records in SQLite there, keeping
    /// frames to `frame_cap` bytes.
    pub fn open(root: &Path, frame_cap: u64) -> Result<Store, StoreError> {
        Store::open_with(root, frame_cap, &Database::Sqlite, None)
    }

    /// `open` with the records in `database` (SQLite: in `data`) and, with `shared`, the files
    /// in that shared tier, cached in `data/cache` up to `cap` bytes.
    pub fn open_with(data: &Path, cap: u64, database: &Database, shared: Option<&Location>) -> Result<Store, StoreError> {
        let root = if shared.is_some() { data.join("cache") } else { data.to_path_buf() };
        for dir in [data.to_path_buf(), root.clone(), root.join("bakes"), root.join("ladders"), root.join("frames"), root.join("inputs")] {
            std::fs::create_dir_all(&dir).map_err(|e| StoreError::open(format!("creating {}", dir.display()), e))?;
        }
        let shared = shared.map(Objects::open).transpose()?;
        let changes = Arc::new(Changes::default());
        let records: Box<dyn Records> = match database {
            Database::Sqlite => Box::new(super::records::sqlite::Sqlite::open(&data.join("hairbake.db"), changes.clone())?),
            Database::Postgres(url) => Box::new(super::records::postgres::Postgres::open(url, changes.clone())?),
        };
        // The shared tier must be the one these records were kept with.
        if let Some(shared) = &shared {
            let succeeded = records.counts()?.iter().any(|(state, n)| state == "succeeded" && *n > 0);
            shared.check_marker(succeeded)?;
        }
        // Temporary files of writes a crash interrupted are never under a final name: drop them
        // (the local tier is this process's alone, inside its locked `--data`).
        for dir in [root.join("bakes"), root.join("ladders"), root.join("frames"), root.join("inputs")] {
            for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
                if entry.file_name().to_string_lossy().starts_with('.') {
                    let _ = std::fs::remove_file(entry.path());
                }
            }
        }
        let evictable: &[&str] = if shared.is_some() { &["bakes", "ladders", "frames", "inputs"] } else { &["frames"] };
        let index = list_files(&root, evictable);
        let bytes = index.total() + if shared.is_some() { 0 } else { dir_bytes(&root.join("bakes")) + dir_bytes(&root.join("ladders")) };
        Ok(Store { records, root, shared, bytes: bytes.into(), cap, index: Mutex::new(index), in_use: Mutex::default(), probed: Mutex::default(), changes })
    }

    /// The shared tier, if there is one.
    pub fn shared(&self) -> Option<&Location> {
        self.shared.as_ref().map(Objects::location)
    }

    /// Checks the shared tier, if any, takes a write and reads it back (`Objects::probe`), at
    /// most once in `PROBE_EVERY` (the answer is kept meanwhile: readiness probes come often).
    pub fn probe_shared(&self) -> Result<(), String> {
        let Some(shared) = &self.shared else { return Ok(()) };
        let mut last = self.probed.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((at, answer)) = &*last
            && at.elapsed() < PROBE_EVERY
        {
            return answer.clone();
        }
        let answer = shared.probe().map_err(|e| e.to_string());
        *last = Some((std::time::Instant::now(), answer.clone()));
        answer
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
        if let Ok(mut index) = self.index.try_lock() {
            index.get(&format!("frames/{key}.{ext}"));
        }
    }

    /// Bytes of the files in the local tier.
    pub fn bytes_stored(&self) -> u64 {
        self.bytes.load(std::sync::atomic::Ordering::Relaxed)
    }

    fn add_bytes(&self, added: u64, removed: u64) {
        use std::sync::atomic::Ordering::Relaxed;
        let _ = self.bytes.fetch_update(Relaxed, Relaxed, |b| Some((b + added).saturating_sub(removed)));
    }

    /// Counts `name` (of `len` bytes, in the local tier) as the most recently used evictable
    /// file, then evicts beyond the cap.
    fn indexed(&self, name: &str, len: u64) {
        let old = {
            let mut index = self.index.lock().unwrap_or_else(|e| e.into_inner());
            let old = index.remove(name).map_or(0, |(len, ())| len);
            index.insert(name, len, ());
            old
        };
        self.add_bytes(len, old);
        self.evict();
    }

    /// Writes a local file atomically.
    fn put_local(&self, name: &str, bytes: &[u8]) -> Result<(), StoreError> {
        Ok(crate::fsutil::write_atomic(&self.root.join(name), bytes)?)
    }

    /// Writes a bake: to the shared tier first (other processes read it there once its record
    /// says succeeded), then to the local one (a cache of it there, so a failure is no failure).
    pub fn put_bake(&self, id: &str, bytes: &[u8]) -> Result<(), StoreError> {
        self.put_tiered(&format!("bakes/{id}.hbake"), bytes)
    }

    /// Writes the result of accuracy ladder `id` (its JSON), as `put_bake` writes a bake.
    pub fn put_ladder(&self, id: &str, bytes: &[u8]) -> Result<(), StoreError> {
        self.put_tiered(&format!("ladders/{id}.json"), bytes)
    }

    /// The result of accuracy ladder `id`, `None` if it has none; read as `bake` reads a bake,
    /// a copy that is not JSON taken as damaged.
    pub fn ladder(&self, id: &str) -> Result<Option<Vec<u8>>, StoreError> {
        self.tiered(&format!("ladders/{id}.json"), |b| serde_json::from_slice::<serde::de::IgnoredAny>(b).is_ok())
    }

    /// `put_bake` of any file kept in both tiers.
    fn put_tiered(&self, name: &str, bytes: &[u8]) -> Result<(), StoreError> {
        let name = name.to_string();
        match &self.shared {
            Some(shared) => {
                shared.put(&name, bytes)?;
                if self.put_local(&name, bytes).is_ok() {
                    self.indexed(&name, bytes.len() as u64);
                }
            }
            None => {
                let old = std::fs::metadata(self.root.join(&name)).map_or(0, |m| m.len());
                self.put_local(&name, bytes)?;
                self.add_bytes(bytes.len() as u64, old);
            }
        }
        Ok(())
    }

    /// The bytes of bake `id`'s file, `None` if it has none. From the local tier, or else (or
    /// when the local copy is damaged) the shared one, whose copy is kept locally when intact.
    /// (Whatever comes back is checked again by its decoder.)
    pub fn bake(&self, id: &str) -> Result<Option<Vec<u8>>, StoreError> {
        self.tiered(&format!("bakes/{id}.hbake"), crate::bake::file::intact)
    }

    /// `bake` of any file kept in both tiers, `intact` telling a whole copy from a damaged one.
    fn tiered(&self, name: &str, intact: impl Fn(&[u8]) -> bool) -> Result<Option<Vec<u8>>, StoreError> {
        let name = name.to_string();
        // Only a file that is not there is missing; any other failure to read is an error
        // (never a reason to bake again).
        let local = match std::fs::read(self.root.join(&name)) {
            Ok(bytes) => Some(bytes),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(StoreError::open(format!("reading {name}"), e)),
        };
        let Some(shared) = &self.shared else { return Ok(local) };
        if let Some(bytes) = local.filter(|b| intact(b)) {
            self.touch(&name);
            return Ok(Some(bytes));
        }
        let fetched = shared.get(&name)?;
        if let Some(bytes) = fetched.as_ref().filter(|b| intact(b))
            && self.put_local(&name, bytes).is_ok()
        {
            self.indexed(&name, bytes.len() as u64);
        }
        // Missing only if the tier is still the farm's store: one that lost its marker was
        // unmounted or repointed, and every bake would look missing.
        if fetched.is_none() && !shared.marked()? {
            return Err(StoreError::Objects {
                message: format!("{}: its {} marker is gone (unmounted, emptied or repointed?): a bake missing from it is not taken as lost", shared.location(), super::objects::MARKER),
                permanent: false,
            });
        }
        Ok(fetched)
    }

    /// A local file was used: it is now the most recently used.
    fn touch(&self, name: &str) {
        if let Ok(f) = std::fs::File::options().append(true).open(self.root.join(name)) {
            let _ = f.set_modified(std::time::SystemTime::now());
        }
        self.index.lock().unwrap_or_else(|e| e.into_inner()).get(name);
    }

    /// Evicts evictable files, least recently used first (sparing the inputs in use and,
    /// without a shared tier, `pinned_frames`), until they fit the cap. The order comes from the
    /// in-memory index, so nothing lists the directory.
    fn evict(&self) {
        let mut index = self.index.lock().unwrap_or_else(|e| e.into_inner());
        if index.total() <= self.cap {
            return;
        }
        // A job's frames are kept for it where no shared tier keeps them.
        let pinned = if self.shared.is_none() { self.pinned_frames().unwrap_or_default() } else { Default::default() };
        let in_use: std::collections::HashSet<String> = self.in_use.lock().unwrap_or_else(|e| e.into_inner()).keys().cloned().collect();
        let spared = |name: &str| {
            in_use.contains(name) || name.strip_prefix("frames/").is_some_and(|f| pinned.contains(f.split('.').next().unwrap_or("")))
        };
        // The least recently used unspared files whose bytes cover the excess, oldest first.
        let mut excess = index.total() - self.cap;
        let victims: Vec<String> = index
            .oldest_first()
            .filter(|(name, _)| !spared(name))
            .take_while(|(_, len)| {
                let more = excess > 0;
                excess = excess.saturating_sub(*len);
                more
            })
            .map(|(name, _)| name.to_string())
            .collect();
        for name in victims {
            let path = self.root.join(&name);
            let gone = match std::fs::remove_file(&path) {
                Ok(()) => true,
                Err(e) => e.kind() == std::io::ErrorKind::NotFound,
            };
            if gone {
                if name.starts_with("frames/") {
                    let _ = std::fs::remove_file(checksum_path(&path));
                }
                if let Some((len, ())) = index.remove(&name) {
                    self.add_bytes(0, len);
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
    /// (relative to the store's root, as the bake reads it), written once (in the shared tier
    /// too, if there is one). A bake reads this copy, never the original, so a file changed
    /// after the submission cannot reach a bake under the old content's id.
    pub fn put_input(&self, hash: &str, ext: &str, bytes: &[u8]) -> Result<String, StoreError> {
        let name = if ext.is_empty() { format!("inputs/{hash}") } else { format!("inputs/{hash}.{ext}") };
        // Once per process: a local copy means this process stored it (or fetched and checked
        // it) already. (No HEAD first: without list rights S3 answers a missing key 403.)
        if !self.root.join(&name).is_file() {
            if let Some(shared) = &self.shared {
                shared.put(&name, bytes)?;
            }
            self.put_local(&name, bytes)?;
            if self.shared.is_some() {
                self.indexed(&name, bytes.len() as u64);
            }
        }
        Ok(name)
    }

    /// Brings the inputs `scene` reads into the local tier (from the shared one, each checked
    /// against the hash in its name) and keeps them there until the answer is dropped: build
    /// the scene from `root()` meanwhile. An input the shared tier lacks is left missing, for
    /// the scene's build to name.
    pub fn fetch_inputs(&self, scene: &crate::scene::desc::SceneDesc) -> Result<InUse<'_>, StoreError> {
        let names = input_names(scene);
        {
            // Pinned under the index's lock, which an eviction holds from its choice to its
            // deletions: an input is either gone before the check below or kept after it.
            let _index = self.index.lock().unwrap_or_else(|e| e.into_inner());
            let mut in_use = self.in_use.lock().unwrap_or_else(|e| e.into_inner());
            for name in &names {
                *in_use.entry(name.clone()).or_default() += 1;
            }
        }
        let held = InUse { store: self, names };
        let Some(shared) = &self.shared else { return Ok(held) };
        for name in &held.names {
            if self.root.join(name).is_file() {
                self.touch(name);
                continue;
            }
            let Some(bytes) = shared.get(name)? else { continue };
            let stem = name.trim_start_matches("inputs/").split('.').next().unwrap_or("");
            if crate::bake::file::hex(blake3::hash(&bytes).as_bytes()) != stem {
                return Err(StoreError::damaged(format!("{}: {name} does not match its hash (damaged in the shared store)", shared.location())));
            }
            self.put_local(name, &bytes)?;
            self.indexed(name, bytes.len() as u64);
        }
        Ok(held)
    }

    /// The directory the stored requests' input paths are relative to (after `fetch_inputs`).
    pub fn root(&self) -> &std::path::Path {
        &self.root
    }

    /// The size of a stored frame, if there is one: in the local tier, or else the shared one.
    pub fn frame_len(&self, key: &str, ext: &str) -> Result<Option<u64>, StoreError> {
        let name = format!("frames/{key}.{ext}");
        if let Some(len) = std::fs::metadata(self.root.join(&name)).ok().filter(|m| m.is_file()).map(|m| m.len()) {
            return Ok(Some(len));
        }
        self.shared.as_ref().map_or(Ok(None), |shared| shared.size(&name))
    }

    /// A stored frame, if present and intact (its blake3 is stored beside it): from the local
    /// tier, or else the shared one (then kept locally). A shared tier out of reach is an error,
    /// not a miss.
    pub fn frame(&self, key: &str, ext: &str) -> Result<Option<Vec<u8>>, StoreError> {
        let name = format!("frames/{key}.{ext}");
        let path = self.root.join(&name);
        let local = std::fs::read(&path).ok().zip(std::fs::read(checksum_path(&path)).ok());
        if let Some((bytes, sum)) = local
            && blake3::hash(&bytes).as_bytes()[..] == sum[..]
        {
            self.touch(&name);
            return Ok(Some(bytes));
        }
        let Some(shared) = &self.shared else { return Ok(None) };
        let Some(sum) = shared.get(&format!("{name}.b3"))? else { return Ok(None) };
        let Some(bytes) = shared.get(&name)? else { return Ok(None) };
        if blake3::hash(&bytes).as_bytes()[..] != sum[..] {
            // Damaged, or half of two renders written at once: rendered (and written) again.
            return Ok(None);
        }
        if self.put_local_frame(&name, &bytes).is_ok() {
            self.indexed(&name, bytes.len() as u64 + 32);
        }
        Ok(Some(bytes))
    }

    /// Writes a frame and its checksum locally (checksum first, then the frame: a frame
    /// without a matching checksum is never served).
    fn put_local_frame(&self, name: &str, bytes: &[u8]) -> Result<(), StoreError> {
        let path = self.root.join(name);
        crate::fsutil::write_atomic(&checksum_path(&path), blake3::hash(bytes).as_bytes())?;
        crate::fsutil::write_atomic(&path, bytes)?;
        Ok(())
    }

    /// Stores a frame, in the shared tier too if there is one (checksum first there as well).
    pub fn put_frame(&self, key: &str, ext: &str, bytes: &[u8]) -> Result<(), StoreError> {
        let name = format!("frames/{key}.{ext}");
        if let Some(shared) = &self.shared {
            shared.put(&format!("{name}.b3"), blake3::hash(bytes).as_bytes())?;
            shared.put(&name, bytes)?;
        }
        self.put_local_frame(&name, bytes)?;
        self.indexed(&name, bytes.len() as u64 + 32);
        Ok(())
    }
}

/// The files of `dirs` under `root` by last use (frames with their checksums counted with
/// them), oldest modification first, named relative to `root`.
fn list_files(root: &Path, dirs: &[&str]) -> Lru<()> {
    let mut found: Vec<(std::time::SystemTime, String, u64)> = dirs
        .iter()
        .flat_map(|dir| std::fs::read_dir(root.join(dir)).into_iter().flatten().flatten().map(move |e| (dir, e)))
        .filter_map(|(dir, e)| {
            let name = e.file_name().to_str()?.to_string();
            if (*dir == "frames" && name.ends_with(".b3")) || name.starts_with('.') {
                return None;
            }
            let m = e.metadata().ok()?;
            let sum = if *dir == "frames" { std::fs::metadata(checksum_path(&e.path())).map_or(0, |m| m.len()) } else { 0 };
            Some((m.modified().ok()?, format!("{dir}/{name}"), m.len() + sum))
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
            assert_eq!(store.frame(&key(0), "png").unwrap(), Some(vec![0; 1000]), "after other frame {other}");
            assert_eq!(store.frame(&key(1), "png").unwrap(), Some(vec![1; 1000]));
        }
        // Finished, the job's frames are ordinary entries again and the oldest go first.
        store.put_frame(&key(2), "png", &[2; 1000]).unwrap();
        finish(&store, "j", 2, FrameState::Done);
        std::thread::sleep(std::time::Duration::from_millis(20));
        store.put_frame("late", "png", &[9; 1000]).unwrap();
        // Frame 2 came while 0 and 1 were pinned and filled the cap: it was evicted at once.
        // Now least recently used first: 0 (read just before 1) goes, 1 and the late frame
        // stay, each with its checksum, and nothing else is left on disk.
        let kept: Vec<u32> = (0..3).filter(|&n| store.frame(&key(n), "png").unwrap().is_some()).collect();
        assert_eq!(kept, vec![1], "the job's frames kept");
        assert!(store.frame("late", "png").unwrap().is_some());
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
        assert!(store.frame("a", "png").unwrap().is_some());
        pause();
        store.put_frame("c", "png", &[3; 1000]).unwrap();
        assert!(store.frame("b", "png").unwrap().is_none(), "b was the least recently used");
        assert_eq!(store.frame("a", "png").unwrap(), Some(vec![1; 1000]));
        assert_eq!(store.frame("c", "png").unwrap(), Some(vec![3; 1000]));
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

    /// The shared tiers the tests run on: a directory, and the loopback S3 of `.ci/s3` when
    /// there is one (`objects::test_location`).
    fn tiers(dir: &Path) -> Vec<Location> {
        std::iter::once(Location::File(dir.join("tier"))).chain(super::super::objects::test_location()).collect()
    }

    /// Two processes' stores (data `a` and `b` in `dir`) on the shared tier `at`, caching `cap`
    /// bytes each, and the tier itself, to look at and to damage.
    fn two_on(dir: &Path, at: &Location, cap: u64) -> (Store, Store, Objects) {
        let a = Store::open_with(&dir.join("a"), cap, &Database::Sqlite, Some(at)).unwrap();
        let b = Store::open_with(&dir.join("b"), cap, &Database::Sqlite, Some(at)).unwrap();
        (a, b, Objects::open(at).unwrap())
    }

    /// Bytes that pass as a bake file's (`bake::file::intact`: its blake3 at the end).
    fn bake_bytes(tag: u8) -> Vec<u8> {
        let mut bytes = vec![tag; 400];
        let sum = *blake3::hash(&bytes).as_bytes();
        bytes.extend(sum);
        bytes
    }

    /// A scene that reads the input `name` (as its skin).
    fn reading(name: &str) -> crate::scene::desc::SceneDesc {
        crate::scene::desc::SceneDesc { skin: crate::scene::desc::SkinDesc::Obj(crate::scene::desc::FileRef { path: name.into() }), ..Default::default() }
    }

    #[test]
    fn a_shared_tier_serves_one_process_what_another_stored() {
        let dir = tempfile::tempdir().unwrap();
        for (k, at) in tiers(dir.path()).iter().enumerate() {
            let dir = dir.path().join(k.to_string());
            let (a, b, tier) = two_on(&dir, at, 1 << 20);
            let bake = bake_bytes(1);
            a.put_bake("x", &bake).unwrap();
            a.put_frame("k", "png", b"frame").unwrap();
            let input = a.put_input(&crate::bake::file::hex(blake3::hash(b"obj").as_bytes()), "obj", b"obj").unwrap();
            // The tier keeps the store's layout.
            assert_eq!(tier.get("bakes/x.hbake").unwrap(), Some(bake.clone()), "{at}");
            assert_eq!(tier.get("frames/k.png.b3").unwrap(), Some(blake3::hash(b"frame").as_bytes().to_vec()));
            assert_eq!(tier.get(&input).unwrap(), Some(b"obj".to_vec()));
            // The other process reads each from the tier, then from its own cache.
            assert_eq!(b.bake("x").unwrap(), Some(bake.clone()));
            assert_eq!(b.frame("k", "png").unwrap(), Some(b"frame".to_vec()));
            assert_eq!(std::fs::read(dir.join("b/cache/bakes/x.hbake")).unwrap(), bake);
            assert_eq!(b.frame_len("k", "png").unwrap(), Some(5));
            assert!(!b.root().join(&input).exists());
            let held = b.fetch_inputs(&reading(&input)).unwrap();
            assert_eq!(std::fs::read(b.root().join(&input)).unwrap(), b"obj");
            drop(held);
            // What neither stored is missing, not an error.
            assert_eq!(b.bake("y").unwrap(), None);
            assert_eq!(b.frame("other", "png").unwrap(), None);
            assert_eq!(b.bytes_stored(), bake.len() as u64 + 5 + 32 + 3);
        }
    }

    #[test]
    fn a_damaged_copy_is_fetched_again_and_a_damaged_object_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        for (k, at) in tiers(dir.path()).iter().enumerate() {
            let dir = dir.path().join(k.to_string());
            let (a, b, tier) = two_on(&dir, at, 1 << 20);
            let bake = bake_bytes(2);
            a.put_bake("x", &bake).unwrap();
            // A's own copy damaged: read again from the tier, and the copy repaired.
            let local = dir.join("a/cache/bakes/x.hbake");
            let mut bad = bake.clone();
            bad[40] ^= 1;
            std::fs::write(&local, &bad).unwrap();
            assert_eq!(a.bake("x").unwrap(), Some(bake.clone()), "{at}");
            assert_eq!(std::fs::read(&local).unwrap(), bake);
            // Damaged in the tier: handed back as it is (its decoder names the damage), never cached.
            tier.put("bakes/x.hbake", &bad).unwrap();
            assert_eq!(b.bake("x").unwrap(), Some(bad));
            assert!(!dir.join("b/cache/bakes/x.hbake").exists());
            // A frame whose checksum does not match is not served.
            a.put_frame("k", "png", b"frame").unwrap();
            tier.put("frames/k.png", b"frame!").unwrap();
            assert_eq!(b.frame("k", "png").unwrap(), None);
            // An input whose bytes do not match the hash in its name is refused, naming it.
            let input = a.put_input(&crate::bake::file::hex(blake3::hash(b"obj").as_bytes()), "obj", b"obj").unwrap();
            tier.put(&input, b"jbo").unwrap();
            let e = b.fetch_inputs(&reading(&input)).err().expect("refused").to_string();
            assert!(e.contains(&input) && e.contains("does not match its hash"), "{e}");
        }
    }

    #[test]
    fn the_local_tier_is_capped_and_refetches_what_it_evicted_but_spares_inputs_in_use() {
        let dir = tempfile::tempdir().unwrap();
        for (k, at) in tiers(dir.path()).iter().enumerate() {
            let dir = dir.path().join(k.to_string());
            let (a, b, _) = two_on(&dir, at, 2_500);
            let input = a.put_input(&crate::bake::file::hex(blake3::hash(&[7u8; 1000]).as_bytes()), "obj", &[7u8; 1000]).unwrap();
            let held = b.fetch_inputs(&reading(&input)).unwrap();
            for k in 0..4u8 {
                a.put_frame(&format!("f{k}"), "png", &[k; 1000]).unwrap();
                assert_eq!(b.frame(&format!("f{k}"), "png").unwrap(), Some(vec![k; 1000]), "{at}");
                assert!(b.bytes_stored() <= 2_500, "{} bytes cached", b.bytes_stored());
                assert!(b.root().join(&input).is_file(), "the input in use stayed");
            }
            drop(held);
            // No longer in use, the input is the least recently used and goes first.
            b.frame("f0", "png").unwrap().unwrap();
            assert!(!b.root().join(&input).exists());
            // Every frame is still served: evicted ones from the tier again.
            for k in 0..4u8 {
                assert_eq!(b.frame(&format!("f{k}"), "png").unwrap(), Some(vec![k; 1000]));
            }
            assert!(b.bytes_stored() <= 2_500);
            // A restart lists what the cache holds.
            let held_bytes = b.bytes_stored();
            drop(b);
            let b = Store::open_with(&dir.join("b"), 2_500, &Database::Sqlite, Some(at)).unwrap();
            assert_eq!(b.bytes_stored(), held_bytes);
        }
    }

    #[test]
    fn a_shared_tier_out_of_reach_is_an_error_for_now_not_a_miss() {
        let dir = tempfile::tempdir().unwrap();
        let at = Location::File(dir.path().join("tier"));
        let (a, b, _) = two_on(dir.path(), &at, 1 << 20);
        a.put_bake("x", &bake_bytes(3)).unwrap();
        a.put_frame("k", "png", b"frame").unwrap();
        // The tier's directory replaced by a file: every read and write fails.
        std::fs::rename(dir.path().join("tier"), dir.path().join("away")).unwrap();
        std::fs::write(dir.path().join("tier"), b"not a directory").unwrap();
        for e in [b.bake("x").unwrap_err(), b.frame("k", "png").unwrap_err(), b.put_bake("y", &bake_bytes(4)).unwrap_err()] {
            assert!(e.transient() && e.to_string().contains(&dir.path().join("tier").display().to_string()), "{e}");
        }
        assert!(b.probe_shared().is_err());
        // Back, it answers again (the bake and frame were never taken for missing).
        std::fs::remove_file(dir.path().join("tier")).unwrap();
        std::fs::rename(dir.path().join("away"), dir.path().join("tier")).unwrap();
        assert_eq!(b.bake("x").unwrap(), Some(bake_bytes(3)));
        assert_eq!(b.frame("k", "png").unwrap(), Some(b"frame".to_vec()));
    }

    #[test]
    fn a_tier_that_is_not_the_records_store_is_refused_and_one_that_loses_its_marker_loses_no_bake() {
        let dir = tempfile::tempdir().unwrap();
        let (data, tier) = (dir.path().join("a"), dir.path().join("tier"));
        let at = Location::File(tier.clone());
        let store = Store::open_with(&data, 1 << 20, &Database::Sqlite, Some(&at)).unwrap();
        assert!(tier.join("hairbake-store").is_file(), "a new store is marked");
        store.submit("b", "{}", 1).unwrap();
        let claim = store.claim_bake("test", now_nanos(), i64::MAX).unwrap().unwrap();
        store.put_bake("b", &bake_bytes(5)).unwrap();
        store.finish_bake(&claim, &BakeOutcome::Succeeded { seconds: 0.0 }).unwrap();
        // The marker gone at run time: a bake missing from the tier is an error for now, not lost.
        std::fs::remove_file(tier.join("hairbake-store")).unwrap();
        let e = store.bake("other").unwrap_err();
        assert!(e.transient() && e.to_string().contains("marker is gone"), "{e}");
        drop(store);
        // Reopened on an empty directory (the share not mounted): refused, naming it.
        let empty = Location::File(dir.path().join("empty"));
        let e = Store::open_with(&data, 1 << 20, &Database::Sqlite, Some(&empty)).err().expect("refused").to_string();
        assert!(e.contains("is this the farm's store") && e.contains(&dir.path().join("empty").display().to_string()), "{e}");
        // On the real tier, which holds bakes (a store from before the marker), it is marked again.
        let store = Store::open_with(&data, 1 << 20, &Database::Sqlite, Some(&at)).unwrap();
        assert!(tier.join("hairbake-store").is_file());
        assert_eq!(store.bake("b").unwrap(), Some(bake_bytes(5)));
        assert_eq!(store.bake("other").unwrap(), None);
    }

    #[test]
    fn a_shared_tier_out_of_reach_fails_at_open_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("plain-file");
        std::fs::write(&file, b"x").unwrap();
        let e = Store::open_with(&dir.path().join("a"), 1 << 20, &Database::Sqlite, Some(&Location::File(file.clone()))).err().expect("refused").to_string();
        assert!(e.contains(&file.display().to_string()), "{e}");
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
