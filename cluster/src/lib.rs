//! The pnp service roles, wired from the parts of the other crates (docs/cluster.md):
//!
//! - [`learner`]: the coordinator. Serves the control API and the actor service, keeps the run
//!   registry, hands actors their work phase by phase, assembles rollouts, labels rewards, runs
//!   PPO, broadcasts weights, checkpoints, and talks to the discriminator service for AIRL.
//! - [`actor`]: steps workcells for whatever the learner assigns (expert demonstrations, PPO
//!   rollouts, evaluation) and streams chunks over iceoryx2 or gRPC.
//! - [`ctl`]: the control-API client behind `pnp ctl`.
//! - [`embedded`]: `pnp train`: the three roles as processes on one host, one run to its end.
//!
//! It is a crate of its own because the learner's coordinator needs the discriminator's client
//! and the discriminator crate already depends on the learner's PPO.

pub mod actor;
pub mod bc;
pub mod bench;
pub mod ctl;
pub mod embedded;
pub mod learner;
pub mod load;
pub mod soak;
pub mod token;

/// Default addresses (loopback unless told otherwise).
pub const DEFAULT_CONTROL_ADDR: &str = "127.0.0.1:50051";
pub const DEFAULT_ACTOR_ADDR: &str = "127.0.0.1:50052";
pub const DEFAULT_DISCRIMINATOR_ADDR: &str = "127.0.0.1:50053";
