//! The discriminator service: AIRL as the gRPC server of `pnp.v1.DiscriminatorService`
//! (`proto/pnp/v1/discriminator.proto` is the API reference), and the blocking client the
//! learner calls.
//!
//! - [`state`]: one phase of one run as plain synchronous code: the [`Airl`](pnp_discriminator::Airl)
//!   trainer of that phase, its checkpoints on disk, the reward-net blob. No tokio, no tonic.
//! - [`server`]: the tonic service around it ([`DiscServer`]): request checks (protocol
//!   version, token, run id, phase), one mutex per phase (calls on one phase are serialized),
//!   torch work on tokio's blocking pool, reward nets published on a `watch` channel, health
//!   and reflection.
//! - [`client`]: [`DiscClient`], a blocking wrapper with its own small runtime.
//!
//! State on disk (`DiscServerOptions::state_dir`):
//!
//! ```text
//! <state>/<run_id>/<phase>/demos.safetensors   the phase's pnp-demos file, as OpenPhase sent it
//! <state>/<run_id>/<phase>/airl-000007.ckpt    full-resume AIRL checkpoint of reward net v7
//! ```
//!
//! Checkpoints are written once each (atomically, after every TrainDiscriminator), numbered by
//! the reward-net version they hold (which is also stored inside, under the file's checksum);
//! the newest two are kept. On OpenPhase the newest one that loads wins; a damaged one is
//! reported in the log and the one before it is used. Generator samples pushed after the last
//! TrainDiscriminator are not in any checkpoint: a restarted service has the replay buffer of
//! the last training.

pub mod client;
pub mod server;
pub mod state;

pub use client::{DiscClient, DiscClientError, OpenPhaseInfo, PushResult, TrainResult};
pub use server::{DiscServer, DiscServerOptions, DiscServerStats, DiscShutdown};
pub use state::{airl_config_from_spec, Refusal, RefusalCode};

use pnp_common::DemoPhase;
use pnp_proto::v1 as pb;
use pnp_proto::NetKind;

/// The wire enum of a phase.
pub fn phase_to_proto(phase: DemoPhase) -> pb::AirlPhase {
    match phase {
        DemoPhase::Pick => pb::AirlPhase::Pick,
        DemoPhase::Place => pb::AirlPhase::Place,
    }
}

/// The phase of a wire enum value; `None` for UNSPECIFIED and unknown numbers.
pub fn phase_from_proto(v: i32) -> Option<DemoPhase> {
    match pb::AirlPhase::try_from(v).ok()? {
        pb::AirlPhase::Pick => Some(DemoPhase::Pick),
        pb::AirlPhase::Place => Some(DemoPhase::Place),
        pb::AirlPhase::Unspecified => None,
    }
}

/// The weight-blob kind of a phase's reward net.
pub fn reward_net_kind(phase: DemoPhase) -> NetKind {
    match phase {
        DemoPhase::Pick => NetKind::RewardPick,
        DemoPhase::Place => NetKind::RewardPlace,
    }
}

/// The `pnp.v1.NetKind` number of a blob kind.
pub fn net_kind_to_proto(kind: NetKind) -> pb::NetKind {
    match kind {
        NetKind::Policy => pb::NetKind::Policy,
        NetKind::RewardPick => pb::NetKind::RewardPick,
        NetKind::RewardPlace => pb::NetKind::RewardPlace,
    }
}
