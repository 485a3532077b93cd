//! The neural nets shared by the learner, the discriminator and the actors: an MLP builder, the
//! Gaussian policy and value net (PPO), the AIRL reward nets, running input normalization, and
//! net files that record architecture, observation layout and version.

pub mod activation;
#[cfg(feature = "torch")]
pub mod checkpoint;
#[cfg(feature = "torch")]
pub mod flat;
#[cfg(feature = "torch")]
pub mod mlp;
#[cfg(feature = "torch")]
pub mod policy;
#[cfg(feature = "torch")]
pub mod reward;
#[cfg(feature = "torch")]
pub mod running_norm;

#[cfg(feature = "torch")]
pub use checkpoint::{
    decode_net, encode_net, load_actor_critic, load_actor_critic_bytes, load_net, load_reward_net, load_reward_net_bytes, read_net_file, save_net, LoadedActorCritic, NetFileError, NetHeader, NET_ACTOR_CRITIC,
    NET_FILE_VERSION, NET_REWARD,
};
pub use activation::Activation;
#[cfg(feature = "torch")]
pub use mlp::{InitRng, Mlp, MlpArch, WeightInit};
#[cfg(feature = "torch")]
pub use policy::{ActorCriticArch, GaussianPolicy, ValueNet, THESIS_HIDDEN};
#[cfg(feature = "torch")]
pub use reward::{RewardNet, RewardNetArch, RewardNetKind};
#[cfg(feature = "torch")]
pub use running_norm::RunningNorm;

#[cfg(all(test, feature = "torch"))]
mod tests;
