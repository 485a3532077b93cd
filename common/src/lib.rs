//! What more than one pnp process needs: observation layouts, file formats, and (as they arrive)
//! the neural nets and transports.

pub mod atomic_file;
pub mod layout;

pub use atomic_file::write_atomic;
pub use layout::{LayoutMismatch, ObsLayout};
