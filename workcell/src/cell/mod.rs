//! The physical workcell: layout, pallets, gripper and the rapier world that holds them.

pub mod gripper;
pub mod layout;
pub mod pallet;
pub mod parts;
pub mod workcell;

pub use gripper::GripState;
pub use workcell::{ResetSpec, StartState, StepContacts, Workcell};
