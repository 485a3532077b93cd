//! AIRL reward nets (thesis eqs. 2.22-2.23), composed as in imitation's `reward_nets.py`:
//!
//! - `basic`: f(s, a, s', done) = g(s, a), what the original code used (imitation's
//!   `BasicRewardNet` with `use_state`, `use_action`).
//! - `shaped`: f(s, a, s', done) = g(s[, a]) + gamma (1 - done) h(s') - h(s) (eq. 2.22,
//!   imitation's `BasicShapedRewardNet`). The potential of a terminal next state is taken as zero:
//!   after the episode ends nothing more is collected, so h(s') must not leak into the return.
//!
//! Either way the reward kept for later use is g alone (eq. 2.23): [`RewardNet::g`].

use serde::{Deserialize, Serialize};
use tch::{nn, Tensor};

use super::mlp::{Activation, InitRng, Mlp, MlpArch, WeightInit};
use super::running_norm::RunningNorm;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RewardNetKind {
    /// f = g(s, a).
    Basic,
    /// f = g + gamma (1 - done) h(s') - h(s).
    Shaped,
}

/// What a reward net looks like; recorded in checkpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RewardNetArch {
    pub kind: RewardNetKind,
    pub obs_dim: i64,
    pub act_dim: i64,
    /// Whether g sees the action: g(s, a) or the state-only g(s) that AIRL needs to recover a
    /// reward that transfers to new dynamics.
    pub use_action: bool,
    /// Hidden widths of g (imitation's `reward_hid_sizes`; imitation's default `[32]` for the
    /// shaped net, `[32, 32]` for the basic one).
    pub reward_hidden: Vec<i64>,
    /// Hidden widths of h (imitation's `potential_hid_sizes`, default `[32, 32]`); unused by
    /// `basic`.
    pub potential_hidden: Vec<i64>,
    pub activation: Activation,
    /// gamma in eq. 2.22 (imitation's `discount_factor`, default 0.99).
    pub gamma: f64,
    /// A [`RunningNorm`] on the input of g and one on the input of h (imitation's
    /// `normalize_input_layer=RunningNorm`, which reaches both nets).
    pub normalize_input: bool,
}

impl RewardNetArch {
    /// imitation's `BasicShapedRewardNet` defaults, state-only g.
    pub fn shaped_state_only(obs_dim: i64, act_dim: i64, gamma: f64) -> Self {
        Self {
            kind: RewardNetKind::Shaped,
            obs_dim,
            act_dim,
            use_action: false,
            reward_hidden: vec![32],
            potential_hidden: vec![32, 32],
            activation: Activation::Relu,
            gamma,
            normalize_input: false,
        }
    }

    /// imitation's `BasicRewardNet` defaults: g(s, a).
    pub fn basic(obs_dim: i64, act_dim: i64) -> Self {
        Self {
            kind: RewardNetKind::Basic,
            obs_dim,
            act_dim,
            use_action: true,
            reward_hidden: vec![32, 32],
            potential_hidden: vec![],
            activation: Activation::Relu,
            gamma: 0.99,
            normalize_input: false,
        }
    }

    fn g_in_dim(&self) -> i64 {
        self.obs_dim + if self.use_action { self.act_dim } else { 0 }
    }
}

/// A reward net on its own var store path: `g/*`, `h/*` (shaped only), `g_norm/*`, `h_norm/*`
/// (with input normalization).
#[derive(Debug)]
pub struct RewardNet {
    pub arch: RewardNetArch,
    pub g_net: Mlp,
    pub g_norm: Option<RunningNorm>,
    pub h_net: Option<Mlp>,
    pub h_norm: Option<RunningNorm>,
}

impl RewardNet {
    pub fn new(path: &nn::Path, arch: RewardNetArch, rng: &mut InitRng) -> Self {
        let g_arch = MlpArch {
            in_dim: arch.g_in_dim(),
            hidden: arch.reward_hidden.clone(),
            out_dim: Some(1),
            activation: arch.activation,
        };
        let g_net = Mlp::new(&(path / "g"), g_arch, WeightInit::TorchDefault, WeightInit::TorchDefault, rng);
        let h_net = match arch.kind {
            RewardNetKind::Basic => None,
            RewardNetKind::Shaped => {
                let h_arch = MlpArch {
                    in_dim: arch.obs_dim,
                    hidden: arch.potential_hidden.clone(),
                    out_dim: Some(1),
                    activation: arch.activation,
                };
                Some(Mlp::new(&(path / "h"), h_arch, WeightInit::TorchDefault, WeightInit::TorchDefault, rng))
            }
        };
        let g_norm = arch.normalize_input.then(|| RunningNorm::new(&(path / "g_norm"), arch.g_in_dim()));
        let h_norm = (arch.normalize_input && h_net.is_some()).then(|| RunningNorm::new(&(path / "h_norm"), arch.obs_dim));
        Self { arch, g_net, g_norm, h_net, h_norm }
    }

    fn g_input(&self, obs: &Tensor, actions: &Tensor) -> Tensor {
        if self.arch.use_action { Tensor::cat(&[obs, actions], 1) } else { obs.shallow_clone() }
    }

    /// g(s[, a]) (eq. 2.23), the reward kept after training; never updates normalization.
    /// shape: `obs [batch, obs_dim], actions [batch, act_dim] -> [batch]`.
    pub fn g(&self, obs: &Tensor, actions: &Tensor) -> Tensor {
        let x = self.g_input(obs, actions);
        let x = match &self.g_norm {
            Some(n) => n.normalize(&x),
            None => x,
        };
        self.g_net.forward(&x).squeeze_dim(-1)
    }

    /// The potential h(s), never updating normalization. shape: `[batch, obs_dim] -> [batch]`.
    /// Zero for a `basic` net.
    pub fn h(&self, obs: &Tensor) -> Tensor {
        match &self.h_net {
            Some(h) => {
                let x = match &self.h_norm {
                    Some(n) => n.normalize(obs),
                    None => obs.shallow_clone(),
                };
                h.forward(&x).squeeze_dim(-1)
            }
            None => obs.zeros_like().sum_dim_intlist(-1, false, tch::Kind::Float),
        }
    }

    /// f(s, a, s', done) (eq. 2.22). With `train`, each input normalization first folds in the
    /// batch it is about to see, in imitation's order (g's input, then s' and s for h).
    /// shapes: `obs, next_obs [batch, obs_dim]`, `actions [batch, act_dim]`, `dones [batch]`
    /// (1.0 where s' is terminal) `-> [batch]`.
    pub fn f(&mut self, obs: &Tensor, actions: &Tensor, next_obs: &Tensor, dones: &Tensor, train: bool) -> Tensor {
        if train && let Some(n) = &mut self.g_norm {
            let x = if self.arch.use_action { Tensor::cat(&[obs, actions], 1) } else { obs.shallow_clone() };
            n.update(&x);
        }
        let g = self.g(obs, actions);
        match self.arch.kind {
            RewardNetKind::Basic => g,
            RewardNetKind::Shaped => {
                if train && let Some(n) = &mut self.h_norm {
                    n.update(next_obs);
                }
                let h_next = self.h(next_obs);
                if train && let Some(n) = &mut self.h_norm {
                    n.update(obs);
                }
                let h_now = self.h(obs);
                let not_done = dones.to_kind(tch::Kind::Float).neg() + 1.0;
                g + self.arch.gamma * not_done * h_next - h_now
            }
        }
    }
}
