//! AIRL for pnp (thesis eqs. 2.21-2.23, 4.1.1): the discriminator D = exp(f) / (exp(f) + pi),
//! reward nets per task phase, the generator replay buffer, diagnostics and full-resume
//! checkpoints: data in, stats out, with the generator's log-probabilities passed in as a
//! function. The gRPC service that runs it for the cluster is `pnp_cluster::discriminator`; the
//! in-process round loop with a PPO generator is `pnp_cluster::rounds`. Checked against
//! imitation 1.0.1.

pub mod airl;
pub mod checkpoint;
pub mod eval;
pub mod trainer;
pub mod transitions;

pub use airl::{DiscStats, GeneratorReward};
pub use trainer::{Airl, AirlConfig};
pub use transitions::{ReplayBuffer, Transitions};
