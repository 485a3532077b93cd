//! AIRL for pnp (thesis eqs. 2.21-2.23, 4.1.1): the discriminator D = exp(f) / (exp(f) + pi),
//! reward nets per task phase, the generator replay buffer, diagnostics, the round loop with a
//! PPO generator, full-resume checkpoints, and the AIRL gRPC service ([`service`]). Checked
//! against imitation 1.0.1.

pub mod airl;
pub mod bench;
pub mod checkpoint;
pub mod demos;
pub mod eval;
pub mod rounds;
pub mod service;
pub mod trainer;
pub mod transitions;

pub use airl::{DiscStats, GeneratorReward};
pub use trainer::{Airl, AirlConfig};
pub use transitions::{ReplayBuffer, Transitions};
