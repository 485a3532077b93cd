//! PPO on libtorch for pnp (thesis eqs. 2.4-2.5): rollout buffer and GAE, the clipped-surrogate
//! update with its diagnostics, schedules, normalization, exact-resume checkpoints, small tasks
//! with known answers, and benchmarks against Stable-Baselines3.
//!
//! The algorithm is a set of synchronous functions of tensors and config ([`gae`], [`ppo`]);
//! processes, sockets and timers belong to the services around it.

pub mod bench;
pub mod bc;
pub mod buffer;
pub mod checkpoint;
pub mod config;
pub mod gae;
pub mod normalize;
pub mod parity;
pub mod ppo;
pub mod rollout;
pub mod schedule;
pub mod spec;
pub mod tasks;
pub mod train;

pub use buffer::{EnvSteps, RolloutBuffer};
pub use config::{NetConfig, PpoConfig};
pub use ppo::{Counters, Ppo, UpdateStats};
pub use schedule::Schedule;
