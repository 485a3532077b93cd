//! Policy inference in the actor: the actor-critic net of a policy weight blob, on CPU, no
//! gradients. The sampling noise is the actor's (its own seeded stream), so one actor with the
//! same seed and weights takes the same actions.

use std::path::Path;

use anyhow::Context;
use pnp_common::nets::flat;
use pnp_common::nets::{load_actor_critic_bytes, LoadedActorCritic};
use pnp_common::ObsLayout;
use pnp_transport::ReceivedWeights;
use tch::{Device, Kind, Tensor};

pub struct Policy {
    pub version: u64,
    net: LoadedActorCritic,
    obs_dim: usize,
    act_dim: usize,
}

impl Policy {
    pub fn from_weights(w: &ReceivedWeights, layout: &ObsLayout) -> anyhow::Result<Policy> {
        let origin = format!("policy weights v{}", w.version);
        let net = load_actor_critic_bytes(Path::new(&origin), w.payload(), layout, Device::Cpu).with_context(|| format!("loading {origin}"))?;
        let (obs_dim, act_dim) = (net.arch.obs_dim as usize, net.arch.act_dim as usize);
        Ok(Policy { version: w.version, net, obs_dim, act_dim })
    }

    fn tensor(&self, v: &[f32], cols: usize) -> Tensor {
        Tensor::from_slice(v).view([(v.len() / cols) as i64, cols as i64]).to_kind(Kind::Float)
    }

    /// Samples actions for a batch of observations, `(actions [n, act_dim], log_probs [n])`,
    /// with the unit-normal noise given (`[n * act_dim]`, the actor's exploration noise).
    pub fn sample_with_noise(&self, obs: &[f32], noise: &[f32]) -> (Vec<f32>, Vec<f32>) {
        tch::no_grad(|| {
            let (a, lp) = self.net.policy.sample_with_noise(&self.tensor(obs, self.obs_dim), &self.tensor(noise, self.act_dim));
            (flat::to_vec(&a), flat::to_vec(&lp))
        })
    }

    /// The mean action (deterministic evaluation), unclipped.
    pub fn mean(&self, obs: &[f32]) -> Vec<f32> {
        tch::no_grad(|| flat::to_vec(&self.net.policy.mean(&self.tensor(obs, self.obs_dim))))
    }
}

