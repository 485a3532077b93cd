//! The pnp service roles, wired from the parts of the other crates (docs/cluster.md):
//!
//! - [`learner`]: the coordinator. Serves the control API and the actor service, keeps the run
//!   registry, hands actors their work phase by phase, assembles rollouts, labels rewards, runs
//!   PPO, broadcasts weights, checkpoints, and talks to the discriminator service for AIRL.
//! - [`actor`]: steps workcells for whatever the learner assigns (expert demonstrations, PPO
//!   rollouts, evaluation) and streams chunks over iceoryx2 or gRPC.
//! - [`discriminator`]: the AIRL service (`pnp.v1.DiscriminatorService`) around
//!   `pnp_discriminator`'s trainer, and the learner's client of it.
//! - [`registry`]: the run registry (SQLite) and the artifact store under `runs/`.
//! - [`ctl`]: the control-API client behind `pnp ctl`.
//! - [`embedded`]: `pnp train`: the three roles as processes on one host, one run to its end.
//! - [`rounds`]: the AIRL round loop in one process (PPO and AIRL with no service between them),
//!   for the tests and examples on the reaching task; [`bench_learner`]: `pnp bench learner`.
//!
//! The service layer (decision 040): the algorithm crates `pnp-learner` and `pnp-discriminator`
//! are siblings that take data and return stats; every process, socket, database and loop that
//! uses both lives here.

pub mod actor;
pub mod bc;
pub mod bench;
pub mod bench_learner;
pub mod ctl;
pub mod discriminator;
pub mod embedded;
pub mod learner;
pub mod load;
pub mod registry;
pub mod rounds;
pub mod soak;
pub mod token;

/// Default addresses (loopback unless told otherwise).
pub const DEFAULT_CONTROL_ADDR: &str = "127.0.0.1:50051";
pub const DEFAULT_ACTOR_ADDR: &str = "127.0.0.1:50052";
pub const DEFAULT_DISCRIMINATOR_ADDR: &str = "127.0.0.1:50053";
