//! Atomic file writes: write to a temporary file in the same folder, fsync, then rename over the
//! target, so a reader sees the old file or the new one, never half of one.

use std::io::Write;
use std::path::{Path, PathBuf};

/// A write that did not happen; the file at `path`, if any, is as it was.
#[derive(Debug, thiserror::Error)]
#[error("writing {path}: {error}")]
pub struct WriteError {
    pub path: PathBuf,
    pub error: std::io::Error,
}

impl WriteError {
    /// Whether the storage refused the write (full, read-only, over quota) rather than the
    /// data or the path being wrong.
    pub fn storage_fault(&self) -> Option<StorageFault> {
        StorageFault::of(&self.error)
    }
}

/// Storage that takes no more writes: the cases where a run should pause and go on once there
/// is room, not fail.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StorageFault {
    Full,
    ReadOnly,
    Quota,
}

impl StorageFault {
    pub fn of(e: &std::io::Error) -> Option<Self> {
        use std::io::ErrorKind;
        match e.kind() {
            ErrorKind::StorageFull => Some(Self::Full),
            ErrorKind::ReadOnlyFilesystem => Some(Self::ReadOnly),
            ErrorKind::QuotaExceeded => Some(Self::Quota),
            _ => None,
        }
    }
}

impl StorageFault {
    /// A short name, for wire formats (`full`, `read-only`, `quota`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Full => "full",
            Self::ReadOnly => "read-only",
            Self::Quota => "quota",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        [Self::Full, Self::ReadOnly, Self::Quota].into_iter().find(|f| f.as_str() == s)
    }
}

impl std::fmt::Display for StorageFault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Full => "the disk is full",
            Self::ReadOnly => "the file system is read-only",
            Self::Quota => "the disk quota is exceeded",
        })
    }
}

/// Writes `bytes` to `path` atomically, creating the parent folder if needed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    let wrap = |error| WriteError { path: path.to_path_buf(), error };
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir).map_err(wrap)?;
    let mut tmp = tempfile::NamedTempFile::new_in(&dir).map_err(wrap)?;
    // Through the file itself: tempfile's own writer adds the temporary's path to each error,
    // which names a file that is then gone.
    tmp.as_file_mut().write_all(bytes).map_err(wrap)?;
    tmp.as_file().sync_all().map_err(wrap)?;
    tmp.persist(path).map_err(|e| wrap(e.error))?;
    // Make the rename itself durable.
    if let Ok(d) = std::fs::File::open(&dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_whole_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sub/f.bin");
        write_atomic(&p, b"first version").unwrap();
        write_atomic(&p, b"2nd").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"2nd");
        assert_eq!(std::fs::read_dir(p.parent().unwrap()).unwrap().count(), 1, "no temporary left behind");
    }

    #[test]
    fn a_full_device_is_a_storage_fault_and_the_old_file_stays() {
        // /dev/full takes no bytes (ENOSPC): the kind a full disk gives.
        let full = std::fs::OpenOptions::new().write(true).open("/dev/full").and_then(|mut f| f.write_all(b"x")).unwrap_err();
        assert_eq!(StorageFault::of(&full), Some(StorageFault::Full));
        assert_eq!(StorageFault::of(&std::io::Error::from(std::io::ErrorKind::NotFound)), None);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f.bin");
        write_atomic(&p, b"kept").unwrap();
        let e = WriteError { path: p.clone(), error: full };
        assert_eq!(e.to_string(), format!("writing {}: No space left on device (os error 28)", p.display()));
        assert_eq!(std::fs::read(&p).unwrap(), b"kept");
    }
}
