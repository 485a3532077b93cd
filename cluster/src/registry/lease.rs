//! One learner per runs directory: an exclusive OS file lock on `<runs>/.learner.lock`, held
//! for as long as the learner runs, with the holder written into the file so that a second
//! learner can name it. The kernel releases the lock when the holder's process dies, so a
//! crashed learner's runs are taken over by the next one (and resumed), never by a second live
//! one.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// The lock file's name inside the runs directory.
pub const LEASE_FILE: &str = ".learner.lock";

#[derive(Debug, thiserror::Error)]
pub enum LeaseError {
    #[error(
        "another learner holds the runs directory {}: {holder}. One learner owns a runs directory at a time: stop that one (its runs resume when the next learner starts), or give this one its own --runs",
        dir.display()
    )]
    Held { dir: PathBuf, holder: String },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// The lease; dropping it (or the process ending) releases it.
#[derive(Debug)]
pub struct LearnerLease {
    _file: File,
}

impl LearnerLease {
    /// Says whether a learner holds the directory now, without taking the lease or writing
    /// anything (`pnp train` asks before it touches the registry).
    pub fn check(dir: &Path) -> Result<(), LeaseError> {
        let path = dir.join(LEASE_FILE);
        let io = |source| LeaseError::Io { path: path.clone(), source };
        let mut file = match OpenOptions::new().read(true).write(true).open(&path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
            Err(e) => return Err(io(e)),
        };
        match file.try_lock() {
            Ok(()) => Ok(()),
            Err(std::fs::TryLockError::WouldBlock) => Err(Self::held(dir, &mut file)),
            Err(std::fs::TryLockError::Error(e)) => Err(io(e)),
        }
    }

    fn held(dir: &Path, file: &mut File) -> LeaseError {
        let mut holder = String::new();
        let _ = file.read_to_string(&mut holder);
        let holder = holder.trim();
        let holder = if holder.is_empty() { "a learner that has not written its name yet".to_string() } else { holder.to_string() };
        LeaseError::Held { dir: dir.to_path_buf(), holder }
    }

    /// Takes the runs directory's lease for `owner` (a host and pid, for the message a second
    /// learner prints), or says who holds it. Never waits.
    pub fn acquire(dir: &Path, owner: &str) -> Result<Self, LeaseError> {
        let path = dir.join(LEASE_FILE);
        let io = |source| LeaseError::Io { path: path.clone(), source };
        let mut file = OpenOptions::new().create(true).truncate(false).read(true).write(true).open(&path).map_err(io)?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => return Err(Self::held(dir, &mut file)),
            Err(std::fs::TryLockError::Error(e)) => return Err(io(e)),
        }
        let since = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
        file.set_len(0).map_err(io)?;
        file.seek(SeekFrom::Start(0)).map_err(io)?;
        writeln!(file, "learner {owner}, since unix time {since}").map_err(io)?;
        file.sync_data().map_err(io)?;
        Ok(Self { _file: file })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lease_on_one_directory_is_refused_naming_the_holder_and_free_again_after_a_drop() {
        let dir = tempfile::tempdir().unwrap();
        let first = LearnerLease::acquire(dir.path(), "host-a:1234").unwrap();
        let e = LearnerLease::acquire(dir.path(), "host-b:99").unwrap_err();
        assert!(matches!(e, LeaseError::Held { .. }), "{e}");
        assert!(e.to_string().contains("host-a:1234") && e.to_string().contains(&dir.path().display().to_string()), "{e}");
        assert!(matches!(LearnerLease::check(dir.path()), Err(LeaseError::Held { .. })));
        drop(first);
        LearnerLease::check(dir.path()).unwrap();
        let second = LearnerLease::acquire(dir.path(), "host-b:99").unwrap();
        drop(second);
        let text = std::fs::read_to_string(dir.path().join(LEASE_FILE)).unwrap();
        assert!(text.contains("host-b:99"), "{text}");
    }
}
