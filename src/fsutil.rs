//! Writing files so that a crash never leaves a half-written file under the final name: write a
//! temporary file in the same directory, fsync it, rename it over the target, fsync the directory.

use std::io::Write;
use std::path::{Path, PathBuf};

/// Why an atomic write failed (the target is left as it was), and whether the disk (or the
/// user's quota) was full: a condition that passes once space is freed, unlike the others.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct WriteError {
    pub message: String,
    pub storage_full: bool,
}

impl WriteError {
    /// From an I/O error, full when its kind (or errno: ENOSPC, EDQUOT) says so.
    pub fn io(e: std::io::Error) -> Self {
        WriteError { storage_full: is_storage_full(&e), message: e.to_string() }
    }
}

/// The bytes of `path`, at most `limit` of them: a longer file, or an endless one (a device
/// such as `/dev/zero`, whose metadata says 0 bytes), is an `InvalidData` error after reading at
/// most `limit + 1` bytes, never an unbounded read.
pub fn read_limited(path: &Path, limit: u64) -> std::io::Result<Vec<u8>> {
    use std::io::Read;
    let file = std::fs::File::open(path)?;
    let hint = file.metadata().map(|m| m.len()).unwrap_or(0);
    let too_long = || std::io::Error::new(std::io::ErrorKind::InvalidData, format!("longer than the limit of {limit} bytes"));
    if hint > limit {
        return Err(too_long());
    }
    let mut bytes = Vec::with_capacity(hint as usize);
    file.take(limit.saturating_add(1)).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > limit {
        return Err(too_long());
    }
    Ok(bytes)
}

/// Whether an I/O error means no space is left (disk or quota full).
pub fn is_storage_full(e: &std::io::Error) -> bool {
    use std::io::ErrorKind;
    matches!(e.kind(), ErrorKind::StorageFull | ErrorKind::QuotaExceeded) || matches!(e.raw_os_error(), Some(28 | 122))
}

impl From<&str> for WriteError {
    fn from(s: &str) -> Self {
        WriteError { message: s.to_string(), storage_full: false }
    }
}

impl From<String> for WriteError {
    fn from(s: String) -> Self {
        WriteError { message: s, storage_full: false }
    }
}

/// A temporary name for writing `path`: unique per process and per call, so concurrent writers
/// of the same target never share one.
pub fn temp_path(path: &Path) -> PathBuf {
    static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp{}.{n}", std::process::id()))
}

/// Replaces `path` with what `write` produces into a temporary file, atomically. On any error
/// the temporary file is removed and `path` is left as it was.
pub fn replace_with(path: &Path, write: impl FnOnce(&Path) -> Result<(), WriteError>) -> Result<(), WriteError> {
    let tmp = temp_path(path);
    let result = write(&tmp)
        .and_then(|()| std::fs::File::open(&tmp).and_then(|f| f.sync_all()).map_err(WriteError::io))
        .and_then(|()| std::fs::rename(&tmp, path).map_err(WriteError::io));
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    // Make the rename itself durable.
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// Atomically replaces `path` with `bytes`.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    replace_with(path, |tmp| {
        let mut f = std::fs::File::create(tmp).map_err(WriteError::io)?;
        f.write_all(bytes).map_err(WriteError::io)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_write_leaves_the_old_file_and_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.bin");
        write_atomic(&path, b"old").unwrap();
        let e = replace_with(&path, |tmp| {
            std::fs::write(tmp, b"half").unwrap();
            Err("disk full".into())
        });
        assert_eq!(e, Err("disk full".into()));
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        write_atomic(&path, b"new").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new");
        // Bounded reads: a file at the limit reads, one byte more does not, nor an endless device.
        assert_eq!(read_limited(&path, 3).unwrap(), b"new");
        let e = read_limited(&path, 2).unwrap_err();
        assert!(e.kind() == std::io::ErrorKind::InvalidData && e.to_string().contains("limit of 2 bytes"), "{e}");
        if Path::new("/dev/zero").exists() {
            let e = read_limited(Path::new("/dev/zero"), 1 << 20).unwrap_err();
            assert!(e.to_string().contains("limit of 1048576 bytes"), "{e}");
        }
    }

    #[test]
    fn a_full_disk_is_told_apart_from_other_write_errors() {
        assert!(WriteError::io(std::io::Error::from(std::io::ErrorKind::StorageFull)).storage_full);
        assert!(WriteError::io(std::io::Error::from_raw_os_error(28)).storage_full);
        assert!(!WriteError::io(std::io::Error::from(std::io::ErrorKind::PermissionDenied)).storage_full);
        assert!(!WriteError::from("encoder failed").storage_full);
    }
}
