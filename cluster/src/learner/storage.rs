//! Storage that takes no more writes under the runs directory (a full disk, a read-only file
//! system, a quota). A run that meets it is paused, not failed: every write is atomic, so what
//! was saved is intact, and the run goes on from its newest checkpoint once there is room.

use pnp_common::atomic_file::{StorageFault, WriteError};
use crate::discriminator::DiscClientError;
use crate::registry::{ArtifactError, RegistryError, StoreError};

/// The storage fault anywhere in `e`'s chain: the learner's own writes, the registry's, or the
/// discriminator's (which marks its refusals as storage faults).
pub fn fault_of(e: &anyhow::Error) -> Option<StorageFault> {
    e.chain().find_map(|c| {
        if let Some(w) = c.downcast_ref::<WriteError>() {
            w.storage_fault()
        } else if let Some(r) = c.downcast_ref::<RegistryError>() {
            r.storage_fault()
        } else if let Some(a) = c.downcast_ref::<ArtifactError>() {
            a.storage_fault()
        } else if let Some(s) = c.downcast_ref::<StoreError>() {
            s.storage_fault()
        } else if let Some(io) = c.downcast_ref::<std::io::Error>() {
            StorageFault::of(io)
        } else if let Some(d) = c.downcast_ref::<DiscClientError>() {
            d.storage
        } else {
            None
        }
    })
}

/// Refuses a runs directory this process cannot write, naming why (a read-only file system,
/// a full disk), before anything is opened in it.
pub fn check_writable(dir: &std::path::Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).and_then(|()| tempfile::NamedTempFile::new_in(dir).map(drop)).map_err(|e| match StorageFault::of(&e) {
        Some(fault) => anyhow::anyhow!("the runs directory {} cannot be written: {fault} ({e})", dir.display()),
        None => anyhow::anyhow!("the runs directory {} cannot be written: {e}", dir.display()),
    })
}
