//! The task on top of the workcell: stages, observations, rewards, success, and the
//! gymnasium-style environment, and the workcell as the shared `Env` with its vectorised form.

pub mod env;
pub mod filter;
pub mod obs;
pub mod reward;
pub mod vector;

pub use env::{ACT_DIM, EpisodeEnd, EpisodeStart, PnpEnv, ResetOptions, StepInfo, StepOutcome};
pub use vector::{vec_env, VecEnv, WorkcellEnv};
