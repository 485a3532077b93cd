//! The actor's world: the palletizing workcell in rapier3d (robot, gripper, pallets, wear,
//! contacts), the task on top of it (stages, observations, rewards, success), the rule-based
//! expert and its demonstrations, and the evaluation and benchmark loops.

pub mod bench;
pub mod cell;
pub mod config;
pub mod dagger;
pub mod demos;
pub mod eval;
pub mod expert;
pub mod glb;
pub mod render;
pub mod replay;
pub mod robot;
pub mod task;
pub mod trace;

pub use config::WorkcellConfig;

/// Errors of the workcell and its task layer.
#[derive(Debug, thiserror::Error)]
pub enum CellError {
    #[error(transparent)]
    Config(#[from] config::ConfigError),
    #[error(transparent)]
    Robot(#[from] robot::ArmError),
    #[error("unreachable pose: {0}")]
    Unreachable(String),
    #[error("bad reset: {0}")]
    BadReset(String),
    #[error("bad action: {0}")]
    BadAction(String),
}
