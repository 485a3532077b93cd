//! What more than one pnp process needs: observation layouts, file formats, the run spec, the
//! neural nets (feature `torch`) and where they run. The transports are `pnp-transport`'s
//! (docs/decisions/020-transport-crate-and-wire-formats.md).

pub mod action;
pub mod assignment;
pub mod atomic_file;
pub mod dataset;
pub mod env;
pub mod device;
pub mod layout;
pub mod nets;
#[cfg(feature = "torch")]
pub mod optim;
pub mod rng;
pub mod runspec;

pub use atomic_file::write_atomic;
pub use device::{DeviceError, DeviceName};
pub use dataset::{DatasetError, DemoDataset, DemoMeta, DemoPhase, Episode, Outcome, Transition};
pub use layout::{LayoutMismatch, ObsLayout};
