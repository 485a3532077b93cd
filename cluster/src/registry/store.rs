//! [`RunStore`]: the registry and the artifact store under one root, kept in step.
//!
//! ```text
//! <root>/registry.sqlite (+ -wal, -shm)
//! <root>/<run-id>/manifest.json
//! <root>/<run-id>/spec.json
//! <root>/<run-id>/<phase>/...
//! ```

use std::path::{Path, PathBuf};

use super::artifacts::{ArtifactEntry, ArtifactError, ArtifactStore};
use super::db::{Registry, RegistryError, RunRecord};
use pnp_common::runspec::{Phase, RunSpec};

/// The registry's file name under the root.
pub const REGISTRY_FILE: &str = "registry.sqlite";
/// The run spec as registered, the first artifact of every run.
pub const SPEC_ARTIFACT: &str = "spec.json";

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error(transparent)]
    Registry(#[from] RegistryError),
    #[error(transparent)]
    Artifact(#[from] ArtifactError),
    #[error("artifact {path} is in the manifest but not in the registry")]
    Unrecorded { path: PathBuf },
}

impl StoreError {
    /// Whether the storage refused a write (full, read-only, over quota).
    pub fn storage_fault(&self) -> Option<pnp_common::atomic_file::StorageFault> {
        match self {
            StoreError::Registry(e) => e.storage_fault(),
            StoreError::Artifact(e) => e.storage_fault(),
            StoreError::Unrecorded { .. } => None,
        }
    }
}

/// Registry plus per-run artifact folders. One per thread, like [`Registry`].
pub struct RunStore {
    pub registry: Registry,
    pub artifacts: ArtifactStore,
}

impl RunStore {
    /// Opens `<root>/registry.sqlite` (creating root and registry if needed).
    pub fn open(root: impl AsRef<Path>) -> Result<Self, StoreError> {
        let root = root.as_ref();
        Ok(Self { registry: Registry::open(root.join(REGISTRY_FILE))?, artifacts: ArtifactStore::new(root) })
    }

    /// Registers a run and saves its spec as `spec.json` in its folder.
    pub fn create_run(&self, spec: &RunSpec) -> Result<RunRecord, StoreError> {
        let run = self.registry.create_run(spec)?;
        self.save(&run.id, None, SPEC_ARTIFACT, spec.to_json().as_bytes())?;
        Ok(run)
    }

    /// Writes a new artifact (file, then manifest: the commit) and records it in the registry.
    /// If the process dies between the two, the manifest has it and the registry does not;
    /// [`RunStore::load`] then says so, and saving the same bytes again records it.
    pub fn save(&self, run_id: &str, phase: Option<Phase>, name: &str, bytes: &[u8]) -> Result<ArtifactEntry, StoreError> {
        self.registry.run(run_id)?;
        let entry = match self.artifacts.write(run_id, name, bytes) {
            Ok(e) => e,
            // Committed by an attempt that died before the registry heard of it: same bytes,
            // record it now; other bytes stay refused.
            Err(ArtifactError::AlreadyExists { path }) => match self.artifacts.manifest(run_id)?.get(name) {
                Some(e) if e.sha256 == super::artifacts::sha256_hex(bytes) && self.registry.artifact(run_id, name)?.is_none() => e,
                _ => return Err(ArtifactError::AlreadyExists { path }.into()),
            },
            Err(e) => return Err(e.into()),
        };
        self.registry.record_artifact(run_id, phase, &entry)?;
        Ok(entry)
    }

    /// Sets a damaged artifact aside in the store and forgets it in the registry (the store
    /// first: it is the commit point). Returns where the file now is, if it still exists.
    pub fn set_aside(&self, run_id: &str, name: &str) -> Result<Option<std::path::PathBuf>, StoreError> {
        let aside = self.artifacts.set_aside(run_id, name)?;
        self.registry.forget_artifact(run_id, name)?;
        Ok(aside)
    }

    /// Reads an artifact, checking its SHA-256 against the manifest and the registry.
    pub fn load(&self, run_id: &str, name: &str) -> Result<Vec<u8>, StoreError> {
        let Some(record) = self.registry.artifact(run_id, name)? else {
            // Tell a missing artifact from one the registry never heard of.
            self.artifacts.read(run_id, name)?;
            return Err(StoreError::Unrecorded { path: self.artifacts.path_of(run_id, name) });
        };
        Ok(self.artifacts.read_checked(run_id, name, Some(&record.entry.sha256))?)
    }

    /// The spec a run was registered with, read back from its folder (checksummed).
    /// Records in the registry every artifact the manifest committed but the registry missed
    /// (a crash between the manifest's rename and the registry insert), after checking its
    /// bytes against the manifest. The manifest is the commit point: nothing it holds is lost.
    /// Returns the names recorded.
    pub fn reconcile(&self, run_id: &str) -> Result<Vec<String>, StoreError> {
        let mut recorded = Vec::new();
        for entry in self.artifacts.manifest(run_id)?.entries() {
            if self.registry.artifact(run_id, &entry.name)?.is_some() {
                continue;
            }
            self.artifacts.read_checked(run_id, &entry.name, Some(&entry.sha256))?;
            let phase = entry.name.split('/').next().and_then(|p| p.parse::<Phase>().ok());
            self.registry.record_artifact(run_id, phase, &entry)?;
            recorded.push(entry.name.clone());
        }
        Ok(recorded)
    }

    pub fn load_spec(&self, run_id: &str) -> Result<RunSpec, StoreError> {
        let bytes = self.load(run_id, SPEC_ARTIFACT)?;
        let path = self.artifacts.path_of(run_id, SPEC_ARTIFACT);
        serde_json::from_slice(&bytes)
            .map_err(|e| ArtifactError::Manifest { path, message: format!("not a run spec: {e}") }.into())
    }
}
