//! Exact-resume checkpoints of a PPO agent: weights, Adam moments and step, normalization
//! statistics, counters, the random-number stream's position, config and architecture, the
//! observation layout. One safetensors file, written atomically and checksummed.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use anyhow::{bail, Context};
use serde::{Deserialize, Serialize};

use crate::config::PpoConfig;
use crate::normalize::{ObsNormalizer, RewardNormalizer};
use crate::ppo::{Counters, Ppo};
use pnp_common::rng::{LearnerRng, RngState};
use pnp_common::nets::checkpoint::{copy_into_var_store, decode_tensors, encode_tensors};
use pnp_common::nets::ActorCriticArch;
use pnp_common::ObsLayout;

pub const PPO_CHECKPOINT_VERSION: u32 = 1;

/// The non-tensor part, stored as JSON in the file's metadata under `state`.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct PpoState {
    version: u32,
    config: PpoConfig,
    arch: ActorCriticArch,
    layout_name: String,
    layout_hash: String,
    layout_dim: usize,
    counters: Counters,
    total_timesteps: u64,
    rng: RngState,
    obs_norm: Option<ObsNormalizer>,
    reward_norm: Option<RewardNormalizer>,
}

impl Ppo {
    /// Writes everything a resumed run needs to continue bit for bit.
    pub fn save_checkpoint(&self, path: &Path, layout: &ObsLayout) -> anyhow::Result<()> {
        let bytes = self.checkpoint_bytes(layout).with_context(|| format!("saving PPO checkpoint {}", path.display()))?;
        pnp_common::write_atomic(path, &bytes)?;
        Ok(())
    }

    /// The bytes of [`save_checkpoint`](Self::save_checkpoint)'s file.
    pub fn checkpoint_bytes(&self, layout: &ObsLayout) -> anyhow::Result<Vec<u8>> {
        if layout.dim() != self.obs_dim() {
            bail!("layout `{}` has {} features, the policy takes {}", layout.name, layout.dim(), self.obs_dim());
        }
        let mut tensors = BTreeMap::new();
        for (k, v) in self.vs.variables() {
            tensors.insert(format!("net/{k}"), v);
        }
        for (k, v) in self.optimizer.state_tensors() {
            tensors.insert(format!("optim/{k}"), v);
        }
        let state = PpoState {
            version: PPO_CHECKPOINT_VERSION,
            config: self.config.clone(),
            arch: self.arch.clone(),
            layout_name: layout.name.clone(),
            layout_hash: layout.hash(),
            layout_dim: layout.dim(),
            counters: self.counters.clone(),
            total_timesteps: self.total_timesteps,
            rng: self.rng.state(),
            obs_norm: self.obs_norm.clone(),
            reward_norm: self.reward_norm.clone(),
        };
        let mut meta = HashMap::new();
        meta.insert("format".to_string(), "pnp-ppo-checkpoint".to_string());
        meta.insert("state".to_string(), serde_json::to_string(&state)?);
        Ok(encode_tensors(&tensors, meta))
    }

    /// The policy and value nets as net-file bytes (`actor_critic`): the payload of a policy
    /// weight blob.
    pub fn encode_nets(&self, layout: &ObsLayout) -> anyhow::Result<Vec<u8>> {
        if layout.dim() != self.obs_dim() {
            bail!("encoding nets: layout `{}` has {} features, the policy takes {}", layout.name, layout.dim(), self.obs_dim());
        }
        Ok(pnp_common::nets::encode_net(pnp_common::nets::NET_ACTOR_CRITIC, &self.arch, layout, &self.vs))
    }

    /// A policy file (`<phase>/policy.pt`): [`Ppo::encode_nets`] with the action mode its
    /// actions are meant in, so that `pnp eval` uses it wherever the file goes.
    pub fn encode_policy_file(&self, layout: &ObsLayout, action_mode: &str) -> anyhow::Result<Vec<u8>> {
        if layout.dim() != self.obs_dim() {
            bail!("encoding nets: layout `{}` has {} features, the policy takes {}", layout.name, layout.dim(), self.obs_dim());
        }
        Ok(pnp_common::nets::checkpoint::encode_net_with(pnp_common::nets::NET_ACTOR_CRITIC, &self.arch, layout, &self.vs, Some(action_mode)))
    }

    /// Replaces the policy and value weights with those of an actor-critic net file (a stage 1
    /// policy to start stage 2 from); the optimizer state and counters are kept. Refuses another
    /// layout or architecture.
    pub fn load_nets_bytes(&mut self, origin: &Path, bytes: &[u8], layout: &ObsLayout) -> anyhow::Result<()> {
        let loaded = pnp_common::nets::load_actor_critic_bytes(origin, bytes, layout, tch::Device::Cpu)?;
        if loaded.arch != self.arch {
            bail!("{}: architecture {:?} differs from this agent's {:?}", origin.display(), loaded.arch, self.arch);
        }
        let tensors = pnp_common::nets::checkpoint::var_store_tensors(&loaded.vs);
        copy_into_var_store(origin, &tensors, &mut self.vs)?;
        Ok(())
    }

    /// Writes the policy and value nets alone as a net file (`actor_critic`), what actors load
    /// with `pnp_common::nets::load_actor_critic`.
    pub fn save_nets(&self, path: &Path, layout: &ObsLayout) -> anyhow::Result<()> {
        if layout.dim() != self.obs_dim() {
            bail!("saving nets {}: layout `{}` has {} features, the policy takes {}", path.display(), layout.name, layout.dim(), self.obs_dim());
        }
        pnp_common::nets::save_net(path, pnp_common::nets::NET_ACTOR_CRITIC, &self.arch, layout, &self.vs)?;
        Ok(())
    }

    /// Rebuilds an agent from a checkpoint made for `layout`; refuses another layout, version or
    /// a damaged file, naming which.
    pub fn load_checkpoint(path: &Path, layout: &ObsLayout, device: tch::Device) -> anyhow::Result<Self> {
        let bytes = std::fs::read(path).with_context(|| format!("reading PPO checkpoint {}", path.display()))?;
        Self::load_checkpoint_bytes(path, &bytes, layout, device)
    }

    /// As [`load_checkpoint`](Self::load_checkpoint), from the file's bytes (`path` names them).
    pub fn load_checkpoint_bytes(path: &Path, bytes: &[u8], layout: &ObsLayout, device: tch::Device) -> anyhow::Result<Self> {
        let (tensors, meta) = decode_tensors(path, bytes)?;
        if meta.get("format").map(String::as_str) != Some("pnp-ppo-checkpoint") {
            bail!("{} is not a PPO checkpoint (format {:?})", path.display(), meta.get("format"));
        }
        let state: PpoState = serde_json::from_str(meta.get("state").context("PPO checkpoint has no `state`")?)
            .with_context(|| format!("parsing the state of PPO checkpoint {}", path.display()))?;
        if state.version != PPO_CHECKPOINT_VERSION {
            bail!("{}: PPO checkpoint version {}, this build reads {}", path.display(), state.version, PPO_CHECKPOINT_VERSION);
        }
        layout
            .check("PPO checkpoint", &state.layout_name, &state.layout_hash, state.layout_dim)
            .with_context(|| format!("loading {}", path.display()))?;
        let mut ppo = Ppo::new(state.config, state.arch.obs_dim as usize, state.arch.act_dim as usize, 0, state.total_timesteps, device)?;
        if ppo.arch != state.arch {
            bail!("{}: architecture in the file does not rebuild from its config", path.display());
        }
        let net: BTreeMap<String, tch::Tensor> =
            tensors.iter().filter_map(|(k, v)| k.strip_prefix("net/").map(|k| (k.to_string(), v.shallow_clone()))).collect();
        copy_into_var_store(path, &net, &mut ppo.vs)?;
        let optim: BTreeMap<String, tch::Tensor> =
            tensors.iter().filter_map(|(k, v)| k.strip_prefix("optim/").map(|k| (k.to_string(), v.to_device(device)))).collect();
        ppo.optimizer.load_state_tensors(&optim).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        ppo.counters = state.counters;
        ppo.rng = LearnerRng::from_state(&state.rng).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        ppo.obs_norm = state.obs_norm;
        ppo.reward_norm = state.reward_norm;
        Ok(ppo)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Checkpoints written before PPO's second version counter was dropped (2026-12-22) still
    /// load: their counters carry `policy_version`, which is read past.
    #[test]
    fn counters_of_older_checkpoints_load() {
        let old: Counters = serde_json::from_str(r#"{"num_timesteps":4096,"num_updates":2,"policy_version":2}"#).unwrap();
        assert_eq!(old, Counters { num_timesteps: 4096, num_updates: 2 });
    }
}
