//! Full-resume checkpoints of the AIRL trainer (imitation saves only the nets): per phase the
//! reward net (weights and normalization statistics), the discriminator's Adam state, the
//! replay buffer, the position in the shuffled expert data, and the shared random-number
//! stream. The expert demonstrations themselves live in their dataset file; the checkpoint
//! records a SHA-256 of each phase's and refuses demonstrations that differ.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use anyhow::{bail, Context};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tch::Tensor;

use crate::trainer::{Airl, AirlConfig};
use crate::transitions::{ReplayBuffer, Transitions};
use pnp_common::nets::flat;
use pnp_common::nets::checkpoint::{copy_into_var_store, decode_tensors, encode_tensors};
use pnp_common::ObsLayout;
use pnp_common::rng::{LearnerRng, RngState};

pub const AIRL_CHECKPOINT_VERSION: u32 = 1;

#[derive(Debug, Clone, Serialize, Deserialize)]
struct PhaseState {
    expert_sha256: String,
    expert_order: Vec<usize>,
    expert_cursor: usize,
    disc_steps: u64,
    replay_capacity: usize,
    replay_next: usize,
    replay_len: usize,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct AirlState {
    version: u32,
    config: AirlConfig,
    layout_name: String,
    layout_hash: String,
    layout_dim: usize,
    rng: RngState,
    phases: BTreeMap<String, PhaseState>,
}

/// SHA-256 over a transition set's numbers (little-endian f32) and its shapes.
pub fn transitions_sha256(t: &Transitions) -> String {
    let mut h = Sha256::new();
    h.update((t.obs_dim as u64).to_le_bytes());
    h.update((t.act_dim as u64).to_le_bytes());
    for v in [&t.obs, &t.acts, &t.next_obs, &t.dones] {
        for x in v.iter() {
            h.update(x.to_le_bytes());
        }
    }
    hex::encode(h.finalize())
}

fn flat(v: &[f32], rows: usize) -> Tensor {
    if rows == 0 { Tensor::zeros([0], (tch::Kind::Float, tch::Device::Cpu)) } else { Tensor::from_slice(v).view([rows as i64, -1]) }
}


impl Airl {
    /// Writes one phase's reward net alone as a net file (`reward`), what Stage 2 loads with
    /// `pnp_common::nets::load_reward_net`.
    pub fn save_reward_net(&self, phase: &str, path: &Path, layout: &ObsLayout) -> anyhow::Result<()> {
        let p = self.phase(phase)?;
        if layout.dim() as i64 != self.config.reward_net.obs_dim {
            bail!("saving reward net {}: layout `{}` has {} features, the net takes {}", path.display(), layout.name, layout.dim(), self.config.reward_net.obs_dim);
        }
        pnp_common::nets::save_net(path, pnp_common::nets::NET_REWARD, &p.reward_net.arch, layout, &p.vs)?;
        Ok(())
    }

    /// Writes everything needed to continue bit for bit (given the same demonstrations).
    pub fn save_checkpoint(&self, path: &Path, layout: &ObsLayout) -> anyhow::Result<()> {
        pnp_common::write_atomic(path, &self.checkpoint_bytes(layout, BTreeMap::new())?)?;
        Ok(())
    }

    /// The bytes [`Airl::save_checkpoint`] writes, with `extra` tensors added (names outside
    /// `phase/`, for example the discriminator service's reward-net version): they are covered
    /// by the file's checksum and come back from [`Airl::load_checkpoint_bytes`].
    pub fn checkpoint_bytes(&self, layout: &ObsLayout, extra: BTreeMap<String, Tensor>) -> anyhow::Result<Vec<u8>> {
        if let Some(name) = extra.keys().find(|k| k.starts_with("phase/")) {
            bail!("extra checkpoint tensor `{name}`: the `phase/` prefix belongs to the trainer's own state");
        }
        let mut tensors = extra;
        let mut phases = BTreeMap::new();
        for (key, p) in &self.phases {
            for (k, v) in p.vs.variables() {
                tensors.insert(format!("phase/{key}/net/{k}"), v);
            }
            for (k, v) in p.optimizer.state_tensors() {
                tensors.insert(format!("phase/{key}/optim/{k}"), v);
            }
            if let Some(o) = &p.offset {
                for (k, v) in o.vs.variables() {
                    tensors.insert(format!("phase/{key}/offset/{k}"), v);
                }
                for (k, v) in o.optimizer.state_tensors() {
                    tensors.insert(format!("phase/{key}/offset_optim/{k}"), v);
                }
            }
            let d = &p.replay.data;
            tensors.insert(format!("phase/{key}/replay/obs"), flat(&d.obs, d.len()));
            tensors.insert(format!("phase/{key}/replay/acts"), flat(&d.acts, d.len()));
            tensors.insert(format!("phase/{key}/replay/next_obs"), flat(&d.next_obs, d.len()));
            tensors.insert(format!("phase/{key}/replay/dones"), flat(&d.dones, d.len()));
            phases.insert(
                key.clone(),
                PhaseState {
                    expert_sha256: transitions_sha256(&p.expert),
                    expert_order: p.expert_order.clone(),
                    expert_cursor: p.expert_cursor,
                    disc_steps: p.disc_steps,
                    replay_capacity: p.replay.capacity,
                    replay_next: p.replay.next,
                    replay_len: d.len(),
                },
            );
        }
        let state = AirlState {
            version: AIRL_CHECKPOINT_VERSION,
            config: self.config.clone(),
            layout_name: layout.name.clone(),
            layout_hash: layout.hash(),
            layout_dim: layout.dim(),
            rng: self.rng.state(),
            phases,
        };
        let meta = HashMap::from([
            ("format".to_string(), "pnp-airl-checkpoint".to_string()),
            ("state".to_string(), serde_json::to_string(&state)?),
        ]);
        Ok(encode_tensors(&tensors, meta))
    }

    /// Restores a trainer saved by [`Airl::save_checkpoint`] with the same demonstrations
    /// (`demos`, by phase) and observation layout; says what differs otherwise.
    pub fn load_checkpoint(path: &Path, layout: &ObsLayout, demos: Vec<(String, Transitions)>, device: tch::Device) -> anyhow::Result<Self> {
        let bytes = std::fs::read(path).with_context(|| format!("reading AIRL checkpoint {}", path.display()))?;
        Ok(Self::load_checkpoint_bytes(path, &bytes, layout, demos, device)?.0)
    }

    /// [`Airl::load_checkpoint`] on bytes already read (`path` names them in errors); also gives
    /// back the extra tensors saved with [`Airl::checkpoint_bytes`] (on the CPU).
    pub fn load_checkpoint_bytes(
        path: &Path,
        bytes: &[u8],
        layout: &ObsLayout,
        demos: Vec<(String, Transitions)>,
        device: tch::Device,
    ) -> anyhow::Result<(Self, BTreeMap<String, Tensor>)> {
        let (tensors, meta) = decode_tensors(path, bytes)?;
        if meta.get("format").map(String::as_str) != Some("pnp-airl-checkpoint") {
            bail!("{} is not an AIRL checkpoint (format {:?})", path.display(), meta.get("format"));
        }
        let state: AirlState = serde_json::from_str(meta.get("state").context("AIRL checkpoint has no `state`")?)?;
        if state.version != AIRL_CHECKPOINT_VERSION {
            bail!("{}: AIRL checkpoint version {}, this build reads {}", path.display(), state.version, AIRL_CHECKPOINT_VERSION);
        }
        layout
            .check("AIRL checkpoint", &state.layout_name, &state.layout_hash, state.layout_dim)
            .with_context(|| format!("loading {}", path.display()))?;
        let given: Vec<String> = demos.iter().map(|(k, _)| k.clone()).collect();
        let saved: Vec<String> = state.phases.keys().cloned().collect();
        let mut given_sorted = given.clone();
        given_sorted.sort();
        if given_sorted != saved {
            bail!("{}: checkpoint has phases {saved:?}, demonstrations were given for {given:?}", path.display());
        }
        for (key, t) in &demos {
            let sha = transitions_sha256(t);
            if sha != state.phases[key].expert_sha256 {
                bail!("{}: the demonstrations of phase `{key}` differ from those the checkpoint was trained on", path.display());
            }
        }
        let mut airl = Airl::new(state.config.clone(), demos, 0, device)?;
        for (key, ps) in &state.phases {
            let sub = |prefix: &str| -> BTreeMap<String, Tensor> {
                let pre = format!("phase/{key}/{prefix}/");
                tensors.iter().filter_map(|(k, v)| k.strip_prefix(&pre).map(|k| (k.to_string(), v.to_device(device)))).collect()
            };
            let p = airl.phases.get_mut(key).expect("phase built from the same keys");
            copy_into_var_store(path, &sub("net"), &mut p.vs)?;
            p.optimizer.load_state_tensors(&sub("optim")).map_err(|e| anyhow::anyhow!("{}: phase `{key}`: {e}", path.display()))?;
            if let Some(o) = &mut p.offset {
                copy_into_var_store(path, &sub("offset"), &mut o.vs)?;
                o.optimizer.load_state_tensors(&sub("offset_optim")).map_err(|e| anyhow::anyhow!("{}: phase `{key}` logit offset: {e}", path.display()))?;
            }
            let r = sub("replay");
            let get = |k: &str| r.get(k).map(flat::to_vec).with_context(|| format!("{}: phase `{key}` replay lacks `{k}`", path.display()));
            let mut replay = ReplayBuffer::new(ps.replay_capacity, p.expert.obs_dim, p.expert.act_dim);
            replay.data = Transitions { obs_dim: p.expert.obs_dim, act_dim: p.expert.act_dim, obs: get("obs")?, acts: get("acts")?, next_obs: get("next_obs")?, dones: get("dones")? };
            replay.data.validate(&format!("{}: phase `{key}` replay buffer", path.display())).map_err(anyhow::Error::msg)?;
            if replay.data.len() != ps.replay_len {
                bail!("{}: phase `{key}` replay holds {} transitions, its header says {}", path.display(), replay.data.len(), ps.replay_len);
            }
            replay.next = ps.replay_next;
            p.replay = replay;
            p.expert_order = ps.expert_order.clone();
            p.expert_cursor = ps.expert_cursor;
            p.disc_steps = ps.disc_steps;
        }
        airl.rng = LearnerRng::from_state(&state.rng).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let extra = tensors.into_iter().filter(|(k, _)| !k.starts_with("phase/")).collect();
        Ok((airl, extra))
    }
}
