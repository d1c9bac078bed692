//! The shared tier of the file store (`--store`): the bakes, inputs and frames that every API
//! node and worker of a farm reads, through the `object_store` crate.
//!
//! - `file:///DIR`: a directory every process reaches (a volume, NFS);
//! - `s3://BUCKET/PREFIX`: any S3-compatible service, configured by the usual environment
//!   (`AWS_ENDPOINT_URL`, `AWS_REGION`, `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`,
//!   `AWS_SESSION_TOKEN`, `AWS_ALLOW_HTTP` for a plain-HTTP endpoint).
//!
//! Names are the store's relative paths (`bakes/<id>.hbake`, `inputs/<blake3>.<ext>`,
//! `frames/<key>.<ext>` and its `.b3`): named by the content (inputs) or by everything that
//! makes it (bakes, frames: the same name is the same bytes from this build's deterministic
//! code), so writing one again writes the same bytes; a reader verifies what it gets (`store`).
//! An object is written whole (a reader sees the old one or the new, never a part); the
//! directory tier syncs each write to disk before it counts as written.
//!
//! `object_store` is async, while the store is called from worker threads, from the blocking
//! pool and now and then from a runtime thread. So calls run on a runtime of this module's own,
//! on a thread of its own, and are waited for on a channel: `block_on` would panic on a runtime
//! thread, and a runtime dropped inside another one panics too.

use super::records::StoreError;
use object_store::{ObjectStore, ObjectStoreExt, path::Path as ObjectPath};
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;

/// The object that marks a tier as a farm's store (`Objects::check_marker`).
pub const MARKER: &str = "hairbake-store";

/// No object larger is read (a bake of the largest groom the limits allow is far smaller):
/// a foreign or damaged object cannot make a reader allocate without bound.
pub const MAX_OBJECT_BYTES: u64 = 1 << 31;

/// Where the shared tier is.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Location {
    /// A directory, absolute.
    File(std::path::PathBuf),
    /// A bucket and a key prefix (without slashes at either end; may be empty).
    S3 { bucket: String, prefix: String },
}

impl std::str::FromStr for Location {
    type Err = String;

    /// `file:///DIR` (absolute) or `s3://BUCKET[/PREFIX]`.
    fn from_str(s: &str) -> Result<Location, String> {
        if let Some(dir) = s.strip_prefix("file://") {
            let dir = std::path::Path::new(dir);
            if !dir.is_absolute() {
                return Err(format!("{s}: a file store is file:///ABSOLUTE/DIR"));
            }
            Ok(Location::File(dir.to_path_buf()))
        } else if let Some(rest) = s.strip_prefix("s3://") {
            let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
            let valid = |c: char| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-' || c == '.';
            if !(3..=63).contains(&bucket.len()) || !bucket.chars().all(valid) {
                return Err(format!("{s}: the bucket must be 3 to 63 lowercase letters, digits, '-' or '.'"));
            }
            let prefix = prefix.trim_matches('/');
            if prefix.split('/').any(|part| part == "." || part == "..") || (!prefix.is_empty() && prefix.split('/').any(str::is_empty)) {
                return Err(format!("{s}: the prefix must be plain names separated by single '/'"));
            }
            Ok(Location::S3 { bucket: bucket.to_string(), prefix: prefix.to_string() })
        } else {
            Err(format!("{s}: expected file:///DIR or s3://BUCKET/PREFIX"))
        }
    }
}

impl std::fmt::Display for Location {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Location::File(dir) => write!(f, "file://{}", dir.display()),
            Location::S3 { bucket, prefix } if prefix.is_empty() => write!(f, "s3://{bucket}"),
            Location::S3 { bucket, prefix } => write!(f, "s3://{bucket}/{prefix}"),
        }
    }
}

type Job = Pin<Box<dyn Future<Output = ()> + Send>>;

/// `e` as a store error: those that waiting cannot mend (refused credentials, a bad path, an
/// operation the service does not offer) are permanent, the rest (network, server errors,
/// timeouts past the client's retries) transient.
fn classify(location: &Location, e: object_store::Error) -> StoreError {
    use object_store::Error as E;
    let permanent = matches!(
        e,
        E::PermissionDenied { .. } | E::Unauthenticated { .. } | E::InvalidPath { .. } | E::NotSupported { .. } | E::NotImplemented { .. } | E::UnknownConfigurationKey { .. }
    );
    StoreError::Objects { message: format!("{location}: {e}"), permanent }
}

/// The shared tier, open. Every call blocks its caller until the object store answers.
pub struct Objects {
    store: Arc<dyn ObjectStore>,
    prefix: String,
    location: Location,
    jobs: tokio::sync::mpsc::UnboundedSender<Job>,
}

impl std::fmt::Debug for Objects {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Objects({})", self.location)
    }
}

impl Objects {
    /// Opens the tier at `location` (a directory is created; a bucket must exist) and probes
    /// it (`probe`), so that a wrong endpoint, key or bucket fails at start, not at the first
    /// bake.
    pub fn open(location: &Location) -> Result<Objects, StoreError> {
        let fail = |e: object_store::Error| StoreError::damaged(format!("opening {location}: {e}"));
        let (store, prefix): (Arc<dyn ObjectStore>, String) = match location {
            Location::File(dir) => {
                std::fs::create_dir_all(dir).map_err(|e| StoreError::open(format!("creating {}", dir.display()), e))?;
                // Synced, as `fsutil::write_atomic` syncs: a bake recorded as stored survives
                // the machine's crash.
                (Arc::new(object_store::local::LocalFileSystem::new_with_prefix(dir).map_err(fail)?.with_fsync(true)), String::new())
            }
            Location::S3 { bucket, prefix } => {
                // TLS through rustls with ring, set once per process: aws-lc (rustls' default)
                // is a C build of minutes. Ring has no post-quantum key exchange, hence its
                // deprecation; TLS 1.3 with X25519 is what S3 endpoints offer either way.
                #[allow(deprecated)]
                let provider = rustls::crypto::ring::default_provider();
                let _ = provider.install_default();
                let s3 = object_store::aws::AmazonS3Builder::from_env().with_bucket_name(bucket).build().map_err(fail)?;
                (Arc::new(s3), prefix.clone())
            }
        };
        let (jobs, mut queue) = tokio::sync::mpsc::unbounded_channel::<Job>();
        // The runtime is made and dropped on its own thread, never in the caller's (a runtime
        // dropped inside another panics). Two worker threads: signing and TLS cost CPU.
        let (built_tx, built) = std::sync::mpsc::sync_channel(1);
        std::thread::Builder::new()
            .name("hairbake-objects".into())
            .spawn(move || {
                let runtime = match tokio::runtime::Builder::new_multi_thread().worker_threads(2).thread_name("hairbake-objects").enable_all().build() {
                    Ok(r) => r,
                    Err(e) => {
                        let _ = built_tx.send(Err(e));
                        return;
                    }
                };
                let _ = built_tx.send(Ok(()));
                runtime.block_on(async move {
                    while let Some(job) = queue.recv().await {
                        tokio::spawn(job);
                    }
                });
            })
            .map_err(|e| StoreError::open("starting the object store's thread", e))?;
        built.recv().map_err(|e| StoreError::open("starting the object store's runtime", e))?.map_err(|e| StoreError::open("starting the object store's runtime", e))?;
        let objects = Objects { store, prefix, location: location.clone(), jobs };
        objects.probe().map_err(|e| match e {
            StoreError::Objects { message, permanent } => StoreError::Objects { message: format!("opening {message}"), permanent },
            other => other,
        })?;
        Ok(objects)
    }

    /// Checks the tier is reachable, writable and readable with these credentials (a read
    /// alone would not do: S3 answers a missing bucket's objects as missing) by writing and
    /// reading back `probes/last`.
    pub fn probe(&self) -> Result<(), StoreError> {
        let written = format!("hairbake probe {}", super::records::now_nanos());
        match self.put("probes/last", written.as_bytes()).and_then(|()| self.get("probes/last")) {
            Ok(Some(_)) => Ok(()),
            Ok(None) => Err(StoreError::damaged(format!("{}: an object just written cannot be read back", self.location))),
            Err(e) => Err(e),
        }
    }

    /// Where the tier is, as given.
    pub fn location(&self) -> &Location {
        &self.location
    }

    fn path(&self, name: &str) -> ObjectPath {
        if self.prefix.is_empty() { ObjectPath::from(name) } else { ObjectPath::from(format!("{}/{name}", self.prefix)) }
    }

    /// Runs `f` on the tier's runtime and waits for its answer. (Never called from that
    /// runtime's own threads, which would wait for themselves.)
    fn call<T: Send + 'static>(&self, f: impl Future<Output = Result<T, object_store::Error>> + Send + 'static) -> Result<T, StoreError> {
        debug_assert!(std::thread::current().name() != Some("hairbake-objects"), "a call from the objects runtime would deadlock");
        let stopped = || StoreError::damaged(format!("{}: the object store's thread has stopped", self.location));
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        let job: Job = Box::pin(async move {
            let _ = tx.send(f.await);
        });
        self.jobs.send(job).map_err(|_| stopped())?;
        rx.recv().map_err(|_| stopped())?.map_err(|e| classify(&self.location, e))
    }

    /// The object `name`, or `None` when there is none. Refuses objects over `MAX_OBJECT_BYTES`.
    pub fn get(&self, name: &str) -> Result<Option<Vec<u8>>, StoreError> {
        let (store, path) = (self.store.clone(), self.path(name));
        let got = self.call(async move {
            match store.get(&path).await {
                Ok(r) if r.meta.size > MAX_OBJECT_BYTES => Ok(Err(r.meta.size)),
                Ok(r) => r.bytes().await.map(|b| Ok(Some(Vec::from(b)))),
                Err(object_store::Error::NotFound { .. }) => Ok(Ok(None)),
                Err(e) => Err(e),
            }
        })?;
        got.map_err(|size| StoreError::damaged(format!("{}: {name} is {size} bytes, over the limit of {MAX_OBJECT_BYTES}", self.location)))
    }

    /// Whether any object's name starts with `prefix` (a directory's worth, such as `bakes/`).
    pub fn any_under(&self, prefix: &str) -> Result<bool, StoreError> {
        use futures_util::StreamExt;
        let (store, path) = (self.store.clone(), self.path(prefix.trim_end_matches('/')));
        self.call(async move {
            match store.list(Some(&path)).next().await {
                None => Ok(false),
                Some(Ok(_)) => Ok(true),
                Some(Err(object_store::Error::NotFound { .. })) => Ok(false),
                Some(Err(e)) => Err(e),
            }
        })
    }

    /// Checks the tier is the farm's store, by its marker object (`MARKER`): present, it is;
    /// absent from a tier that holds bakes (a store from before the marker), or from one the
    /// records say nothing was stored in yet, it is written; absent while the records list
    /// succeeded bakes and the tier holds none, the tier is refused (an NFS share not mounted
    /// leaves an empty directory; a wrong bucket or prefix is empty too), so that a wrong store
    /// never makes every bake look missing and be made again.
    pub fn check_marker(&self, records_hold_bakes: bool) -> Result<(), StoreError> {
        if self.size(MARKER)?.is_some() {
            return Ok(());
        }
        if records_hold_bakes && !self.any_under("bakes/")? {
            return Err(StoreError::damaged(format!(
                "{}: no {MARKER} and no bakes here, yet the records list succeeded bakes: is this the farm's store (mounted; the right bucket and prefix)?",
                self.location
            )));
        }
        self.put(MARKER, b"hairbake store 1\n")
    }

    /// Whether the marker is still there (a tier that lost it since it was opened: unmounted,
    /// emptied, or repointed).
    pub fn marked(&self) -> Result<bool, StoreError> {
        Ok(self.size(MARKER)?.is_some())
    }

    /// The size of the object `name`, `None` when there is none.
    pub fn size(&self, name: &str) -> Result<Option<u64>, StoreError> {
        let (store, path) = (self.store.clone(), self.path(name));
        self.call(async move {
            match store.head(&path).await {
                Ok(meta) => Ok(Some(meta.size)),
                Err(object_store::Error::NotFound { .. }) => Ok(None),
                Err(e) => Err(e),
            }
        })
    }

    /// Writes the object `name` (whole: a reader sees the old object or this one, never a part).
    pub fn put(&self, name: &str, bytes: &[u8]) -> Result<(), StoreError> {
        let (store, path, payload) = (self.store.clone(), self.path(name), object_store::PutPayload::from(bytes.to_vec()));
        self.call(async move { store.put(&path, payload).await.map(|_| ()) })
    }
}

/// A prefix of its own for one test in the bucket `HAIRBAKE_TEST_S3` names (`s3://BUCKET`;
/// the endpoint and keys in the usual AWS_* variables: `.ci/s3` starts a loopback server and
/// prints them); `None`, with a message, when it is not set.
pub fn test_location() -> Option<Location> {
    let Ok(url) = std::env::var("HAIRBAKE_TEST_S3") else {
        eprintln!("S3 skipped: HAIRBAKE_TEST_S3 is not set (.ci/run starts a loopback S3 server with .ci/s3 and sets it)");
        return None;
    };
    let Ok(Location::S3 { bucket, prefix }) = url.parse() else { panic!("HAIRBAKE_TEST_S3={url}: expected s3://BUCKET[/PREFIX]") };
    static COUNT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = COUNT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let own = format!("t{}-{}-{n}", std::process::id(), super::records::now_nanos());
    Some(Location::S3 { bucket, prefix: if prefix.is_empty() { own } else { format!("{prefix}/{own}") } })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_location_is_a_file_directory_or_a_bucket_and_prefix() {
        assert_eq!("file:///srv/hb".parse::<Location>(), Ok(Location::File("/srv/hb".into())));
        assert_eq!("s3://farm-bakes".parse::<Location>(), Ok(Location::S3 { bucket: "farm-bakes".into(), prefix: String::new() }));
        assert_eq!("s3://farm-bakes/show/a/".parse::<Location>(), Ok(Location::S3 { bucket: "farm-bakes".into(), prefix: "show/a".into() }));
        assert_eq!("s3://farm-bakes/show/a".parse::<Location>().unwrap().to_string(), "s3://farm-bakes/show/a");
        for (bad, says) in [
            ("file://relative/dir", "file:///ABSOLUTE/DIR"),
            ("s3://UPPER", "the bucket must be"),
            ("s3://ab", "the bucket must be"),
            ("s3://bucket/a/../b", "the prefix must be"),
            ("s3://bucket/a//b", "the prefix must be"),
            ("gs://bucket", "expected file:///DIR or s3://BUCKET/PREFIX"),
        ] {
            let e = bad.parse::<Location>().unwrap_err();
            assert!(e.contains(says) && e.contains(bad), "{bad}: {e}");
        }
    }

    #[test]
    fn a_file_tier_reads_what_it_wrote_and_answers_none_for_a_missing_object() {
        let dir = tempfile::tempdir().unwrap();
        let objects = Objects::open(&Location::File(dir.path().join("tier"))).unwrap();
        assert_eq!(objects.get("bakes/x.hbake").unwrap(), None);
        assert_eq!(objects.size("bakes/x.hbake").unwrap(), None);
        objects.put("bakes/x.hbake", b"bytes").unwrap();
        assert_eq!(objects.get("bakes/x.hbake").unwrap(), Some(b"bytes".to_vec()));
        assert_eq!(objects.size("bakes/x.hbake").unwrap(), Some(5));
        // The layout is the store's: another process reads the directory as files.
        assert_eq!(std::fs::read(dir.path().join("tier/bakes/x.hbake")).unwrap(), b"bytes");
    }

    #[test]
    fn an_s3_tier_reads_what_it_wrote_and_answers_none_for_a_missing_object() {
        let Some(location) = test_location() else { return };
        let objects = Objects::open(&location).unwrap();
        assert_eq!(objects.get("bakes/x.hbake").unwrap(), None);
        objects.put("bakes/x.hbake", b"bytes").unwrap();
        assert_eq!(objects.get("bakes/x.hbake").unwrap(), Some(b"bytes".to_vec()));
        assert_eq!((objects.size("bakes/x.hbake").unwrap(), objects.size("bakes/y.hbake").unwrap()), (Some(5), None));
        // Another prefix in the same bucket is another store.
        let other = test_location().unwrap();
        assert_eq!(Objects::open(&other).unwrap().get("bakes/x.hbake").unwrap(), None);
    }

    #[test]
    fn a_missing_bucket_is_named_at_open() {
        let Some(Location::S3 { prefix, .. }) = test_location() else { return };
        let location = Location::S3 { bucket: "no-such-bucket-here".into(), prefix };
        let e = Objects::open(&location).unwrap_err().to_string();
        assert!(e.contains("opening s3://no-such-bucket-here/") && e.contains("NoSuchBucket"), "{e}");
    }

    #[test]
    fn a_call_from_a_runtime_thread_does_not_panic() {
        let dir = tempfile::tempdir().unwrap();
        let objects = Arc::new(Objects::open(&Location::File(dir.path().to_path_buf())).unwrap());
        let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
        let other = dir.path().join("other");
        let o = objects.clone();
        rt.block_on(async move {
            o.put("inputs/a", b"1").unwrap();
            assert_eq!(o.get("inputs/a").unwrap(), Some(b"1".to_vec()));
        });
        // Opened and dropped inside a runtime too (its own runtime lives on its own thread).
        rt.block_on(async move {
            drop(objects);
            drop(Objects::open(&Location::File(other)).unwrap());
        });
    }
}
