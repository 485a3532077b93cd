//! The task on top of the workcell: stages, observations, rewards, success, and the
//! gymnasium-style environment with its vectorised form.

pub mod env;
pub mod filter;
pub mod obs;
pub mod reward;
pub mod vec_env;

pub use env::{ACT_DIM, EpisodeEnd, EpisodeStart, PnpEnv, ResetOptions, StepInfo, StepOutcome};
pub use vec_env::VecEnv;
