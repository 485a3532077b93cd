//! The run registry and the artifact store.
//!
//! - [`Registry`]: runs, phases and artifact records in embedded SQLite (WAL, `user_version`
//!   migrations), with validated state transitions ([`RunStatus`], [`PhaseStatus`]) and the
//!   stale runs a restarted learner resumes.
//! - [`ArtifactStore`]: per-run folders of write-once files, each written atomically with its
//!   SHA-256 in the run's manifest; reads verify it.
//! - [`RunStore`]: both under one root (`runs/`), kept in step.
//! - [`LearnerLease`]: one learner per runs directory (an OS file lock).
//!
//! `docs/runs.md` describes the schema and the layout.

pub mod artifacts;
pub mod db;
pub mod lease;
pub mod status;
pub mod store;

pub use artifacts::{sha256_hex, ArtifactEntry, ArtifactError, ArtifactStore, Manifest};
pub use lease::{LearnerLease, LeaseError, LEASE_FILE};
pub use db::{ArtifactRecord, PhaseRecord, Registry, RegistryError, RunRecord, SCHEMA_VERSION};
pub use status::{PhaseStatus, RunStatus};
pub use store::{RunStore, StoreError};
