//! The artifact store: one folder per run (`<root>/<run-id>/`), files written once and
//! atomically, each with its SHA-256 in the run's `manifest.json` (itself written atomically).
//!
//! A write is committed when the manifest that names it is renamed into place. Until then the
//! file is an orphan: not readable through the store, and free to be written again. A committed
//! artifact is never overwritten (checkpoints take a step number in their name), so no failed or
//! interrupted write can damage what was saved. Reading checks the SHA-256 and refuses a damaged,
//! missing or unlisted file with an error that names it.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use pnp_common::write_atomic;

/// The manifest's file name inside a run folder.
pub const MANIFEST: &str = "manifest.json";
/// The lock file that serializes manifest updates (between threads and processes).
pub const LOCK: &str = ".lock";
const MANIFEST_FORMAT: &str = "pnp-run-manifest";
const MANIFEST_VERSION: u32 = 1;

/// One committed artifact.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArtifactEntry {
    /// Path relative to the run folder, `/`-separated (`airl-pick/policy-000050.pt`).
    pub name: String,
    /// Lower-case hex SHA-256 of the bytes.
    pub sha256: String,
    pub bytes: u64,
    pub written_unix_ms: i64,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ManifestEntry {
    sha256: String,
    bytes: u64,
    written_unix_ms: i64,
}

/// `manifest.json`: every committed artifact of one run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub run_id: String,
    artifacts: BTreeMap<String, ManifestEntry>,
}

impl Manifest {
    fn empty(run_id: &str) -> Self {
        Self { format: MANIFEST_FORMAT.into(), version: MANIFEST_VERSION, run_id: run_id.into(), artifacts: BTreeMap::new() }
    }

    /// The entries, sorted by name.
    pub fn entries(&self) -> Vec<ArtifactEntry> {
        self.artifacts
            .iter()
            .map(|(name, e)| ArtifactEntry { name: name.clone(), sha256: e.sha256.clone(), bytes: e.bytes, written_unix_ms: e.written_unix_ms })
            .collect()
    }

    pub fn get(&self, name: &str) -> Option<ArtifactEntry> {
        self.artifacts.get(name).map(|e| ArtifactEntry {
            name: name.into(),
            sha256: e.sha256.clone(),
            bytes: e.bytes,
            written_unix_ms: e.written_unix_ms,
        })
    }

    /// The last entry, by name, of those starting with `prefix`: with zero-padded step
    /// numbers in the names (`airl-pick/ppo-000123.pt`), the newest checkpoint.
    pub fn latest(&self, prefix: &str) -> Option<ArtifactEntry> {
        let (name, _) = self.artifacts.range(prefix.to_string()..).take_while(|(n, _)| n.starts_with(prefix)).last()?;
        self.get(name)
    }

    pub fn len(&self) -> usize {
        self.artifacts.len()
    }

    pub fn is_empty(&self) -> bool {
        self.artifacts.is_empty()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ArtifactError {
    #[error("artifact {path} is missing")]
    Missing { path: PathBuf },
    #[error("artifact {path} is damaged: SHA-256 {found}, the manifest recorded {expected}")]
    Damaged { path: PathBuf, expected: String, found: String },
    #[error("artifact {path} is not in the run's manifest (never committed, or from an interrupted write)")]
    NotInManifest { path: PathBuf },
    #[error("artifact {path} already exists: saved artifacts are never overwritten (give the new one its own name)")]
    AlreadyExists { path: PathBuf },
    #[error("artifact name `{name}` {why}")]
    InvalidName { name: String, why: &'static str },
    #[error("manifest {path} is unreadable: {message}")]
    Manifest { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Write(#[from] pnp_common::atomic_file::WriteError),
}

impl ArtifactError {
    /// Whether the storage refused a write (full, read-only, over quota).
    pub fn storage_fault(&self) -> Option<pnp_common::atomic_file::StorageFault> {
        match self {
            ArtifactError::Write(w) => w.storage_fault(),
            ArtifactError::Io { source, .. } => pnp_common::atomic_file::StorageFault::of(source),
            _ => None,
        }
    }
}

/// Lower-case hex SHA-256.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

pub(crate) fn now_unix_ms() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis() as i64).unwrap_or(0)
}

/// Names are relative paths of portable components; `manifest.json` and dot files are the
/// store's own.
pub fn check_artifact_name(name: &str) -> Result<(), ArtifactError> {
    let bad = |why| Err(ArtifactError::InvalidName { name: name.into(), why });
    if name.is_empty() || name.len() > 200 {
        return bad("must be 1-200 characters");
    }
    if name == MANIFEST {
        return bad("is the store's own manifest");
    }
    for part in name.split('/') {
        if part.is_empty() || part == "." || part == ".." {
            return bad("must be a relative path without empty, `.` or `..` parts");
        }
        if part.starts_with('.') {
            return bad("must not have parts starting with `.` (the store's temporary and lock files)");
        }
        if !part.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-' | '+')) {
            return bad("may hold only letters, digits, `.`, `_`, `-`, `+` and `/`");
        }
    }
    Ok(())
}

/// Per-run folders under one root.
#[derive(Debug, Clone)]
pub struct ArtifactStore {
    root: PathBuf,
}

/// Holds the run folder's lock file locked; unlocked on drop (and by the OS if the process dies).
struct ManifestLock(File);

impl Drop for ManifestLock {
    fn drop(&mut self) {
        let _ = self.0.unlock();
    }
}

impl ArtifactStore {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `<root>/<run-id>/`.
    pub fn run_dir(&self, run_id: &str) -> PathBuf {
        self.root.join(run_id)
    }

    /// Where an artifact lives on disk (whether or not it exists).
    pub fn path_of(&self, run_id: &str, name: &str) -> PathBuf {
        let mut p = self.run_dir(run_id);
        p.extend(name.split('/'));
        p
    }

    fn manifest_path(&self, run_id: &str) -> PathBuf {
        self.run_dir(run_id).join(MANIFEST)
    }

    fn lock(&self, run_id: &str) -> Result<ManifestLock, ArtifactError> {
        let dir = self.run_dir(run_id);
        std::fs::create_dir_all(&dir).map_err(|source| ArtifactError::Io { path: dir.clone(), source })?;
        let path = dir.join(LOCK);
        let file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(|source| ArtifactError::Io { path: path.clone(), source })?;
        file.lock().map_err(|source| ArtifactError::Io { path, source })?;
        Ok(ManifestLock(file))
    }

    /// The run's manifest; an empty one when the run has none yet.
    pub fn manifest(&self, run_id: &str) -> Result<Manifest, ArtifactError> {
        let path = self.manifest_path(run_id);
        let text = match std::fs::read(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Manifest::empty(run_id)),
            Err(source) => return Err(ArtifactError::Io { path, source }),
        };
        let m: Manifest =
            serde_json::from_slice(&text).map_err(|e| ArtifactError::Manifest { path: path.clone(), message: e.to_string() })?;
        if m.format != MANIFEST_FORMAT || m.version != MANIFEST_VERSION || m.run_id != run_id {
            return Err(ArtifactError::Manifest {
                path,
                message: format!(
                    "expected format {MANIFEST_FORMAT} version {MANIFEST_VERSION} of run `{run_id}`, found {} version {} of run `{}`",
                    m.format, m.version, m.run_id
                ),
            });
        }
        Ok(m)
    }

    /// Writes a new artifact: the file atomically, then the manifest naming it with its SHA-256
    /// (the commit). Refuses a name already committed.
    pub fn write(&self, run_id: &str, name: &str, bytes: &[u8]) -> Result<ArtifactEntry, ArtifactError> {
        check_artifact_name(name)?;
        let _lock = self.lock(run_id)?;
        let mut manifest = self.manifest(run_id)?;
        let path = self.path_of(run_id, name);
        if manifest.artifacts.contains_key(name) {
            return Err(ArtifactError::AlreadyExists { path });
        }
        write_atomic(&path, bytes)?;
        let entry = ArtifactEntry { name: name.into(), sha256: sha256_hex(bytes), bytes: bytes.len() as u64, written_unix_ms: now_unix_ms() };
        manifest.artifacts.insert(
            name.into(),
            ManifestEntry { sha256: entry.sha256.clone(), bytes: entry.bytes, written_unix_ms: entry.written_unix_ms },
        );
        let json = serde_json::to_vec_pretty(&manifest).expect("a manifest serializes");
        write_atomic(&self.manifest_path(run_id), &json)?;
        Ok(entry)
    }

    /// Reads a committed artifact, checking its SHA-256 against the manifest.
    pub fn read(&self, run_id: &str, name: &str) -> Result<Vec<u8>, ArtifactError> {
        self.read_checked(run_id, name, None)
    }

    /// Reads a committed artifact, checking its SHA-256 against the manifest and, when given,
    /// against `expected_sha256` (the registry's record).
    pub fn read_checked(&self, run_id: &str, name: &str, expected_sha256: Option<&str>) -> Result<Vec<u8>, ArtifactError> {
        check_artifact_name(name)?;
        let path = self.path_of(run_id, name);
        let manifest = self.manifest(run_id)?;
        let Some(entry) = manifest.get(name) else {
            return Err(ArtifactError::NotInManifest { path });
        };
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err(ArtifactError::Missing { path }),
            Err(source) => return Err(ArtifactError::Io { path, source }),
        };
        let found = sha256_hex(&bytes);
        for expected in [Some(entry.sha256.as_str()), expected_sha256].into_iter().flatten() {
            if found != expected {
                return Err(ArtifactError::Damaged { path, expected: expected.into(), found });
            }
        }
        Ok(bytes)
    }

    /// Sets a damaged artifact aside: it leaves the manifest (the commit), then its file is
    /// renamed to `<name>.damaged-<unix ms>` beside it, kept for inspection and never read by
    /// the store again. Returns the new path (`None` when the file was already gone). A crash
    /// between the two leaves an unlisted file, which the store ignores.
    pub fn set_aside(&self, run_id: &str, name: &str) -> Result<Option<PathBuf>, ArtifactError> {
        check_artifact_name(name)?;
        let _lock = self.lock(run_id)?;
        let mut manifest = self.manifest(run_id)?;
        let path = self.path_of(run_id, name);
        if manifest.artifacts.remove(name).is_none() {
            return Err(ArtifactError::NotInManifest { path });
        }
        let json = serde_json::to_vec_pretty(&manifest).expect("a manifest serializes");
        write_atomic(&self.manifest_path(run_id), &json)?;
        let aside = path.with_file_name(format!("{}.damaged-{}", path.file_name().and_then(|n| n.to_str()).unwrap_or("artifact"), now_unix_ms()));
        match std::fs::rename(&path, &aside) {
            Ok(()) => Ok(Some(aside)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(source) => Err(ArtifactError::Io { path, source }),
        }
    }

    /// Checks every committed artifact of the run; the first damaged or missing one is the error.
    pub fn verify(&self, run_id: &str) -> Result<Vec<ArtifactEntry>, ArtifactError> {
        let entries = self.manifest(run_id)?.entries();
        for e in &entries {
            self.read(run_id, &e.name)?;
        }
        Ok(entries)
    }
}
