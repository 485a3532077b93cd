//! PPO hyperparameters under the field's names (CleanRL / Stable-Baselines3), with validation
//! whose messages name the key.

use serde::{Deserialize, Serialize};

use crate::schedule::Schedule;
use pnp_common::nets::ActorCriticArch;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoConfig {
    /// Adam step size, or a schedule over training progress (Stable-Baselines3 `learning_rate`).
    pub learning_rate: Schedule,
    /// Steps per environment per rollout (`n_steps`).
    pub num_steps: usize,
    /// Environments stepped together.
    pub num_envs: usize,
    /// Minibatches per epoch; the minibatch size is `num_steps * num_envs / num_minibatches`.
    pub num_minibatches: usize,
    /// Passes over the rollout per update (`n_epochs`).
    pub update_epochs: usize,
    /// Discount factor gamma (eq. 2.1).
    pub gamma: f64,
    /// GAE lambda.
    pub gae_lambda: f64,
    /// epsilon of the clipped surrogate (eq. 2.5), Stable-Baselines3 `clip_range`.
    pub clip_coef: f64,
    /// Clip of the value prediction around its rollout value (`clip_range_vf`); `None`: no
    /// value clipping (Stable-Baselines3's default).
    pub clip_coef_vf: Option<f64>,
    /// Entropy bonus coefficient.
    pub ent_coef: f64,
    /// Value loss coefficient.
    pub vf_coef: f64,
    /// Gradient-norm clip over all parameters.
    pub max_grad_norm: f64,
    /// Stop the epochs of an update once a minibatch's approx_kl exceeds 1.5 * target_kl
    /// (Stable-Baselines3's rule; the offending minibatch is not applied).
    pub target_kl: Option<f64>,
    /// Normalize advantages per minibatch (`normalize_advantage`).
    pub norm_adv: bool,
    /// Running observation normalization (off: the thesis found it hurt, 4.1.1).
    pub normalize_obs: bool,
    /// Running reward normalization by the std of the discounted return (VecNormalize style).
    pub normalize_reward: bool,
    /// Adam epsilon (Stable-Baselines3 sets 1e-5 for PPO).
    pub adam_eps: f64,
    /// On CPU with two or more libtorch threads, compute each minibatch's policy and value
    /// halves on two threads of one libtorch thread each (the losses share no parameters).
    /// Gives the numbers of the sequential computation on one thread.
    #[serde(default = "default_true")]
    pub parallel_nets: bool,
    /// Policy and value nets.
    pub net: NetConfig,
}

fn default_true() -> bool {
    true
}

/// Finite and above zero (NaN is not).
fn is_positive(v: f64) -> bool {
    v.is_finite() && v > 0.0
}

/// Net sizes independent of the environment's dimensions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetConfig {
    pub pi_hidden: Vec<i64>,
    pub vf_hidden: Vec<i64>,
    pub activation: pnp_common::nets::Activation,
    pub log_std_init: f64,
    pub ortho_init: bool,
}

impl Default for NetConfig {
    /// The thesis's `[256, 256]` tanh nets.
    fn default() -> Self {
        Self {
            pi_hidden: vec![256, 256],
            vf_hidden: vec![256, 256],
            activation: pnp_common::nets::Activation::Tanh,
            log_std_init: 0.0,
            ortho_init: true,
        }
    }
}

impl NetConfig {
    pub fn arch(&self, obs_dim: usize, act_dim: usize) -> ActorCriticArch {
        ActorCriticArch {
            obs_dim: obs_dim as i64,
            act_dim: act_dim as i64,
            pi_hidden: self.pi_hidden.clone(),
            vf_hidden: self.vf_hidden.clone(),
            activation: self.activation,
            log_std_init: self.log_std_init,
            ortho_init: self.ortho_init,
        }
    }
}

impl Default for PpoConfig {
    /// Stable-Baselines3's PPO defaults, which are also the thesis's sizes (2048 steps,
    /// minibatch 64 there; see [`PpoConfig::thesis`]).
    fn default() -> Self {
        Self {
            learning_rate: Schedule::Constant(3e-4),
            num_steps: 2048,
            num_envs: 1,
            num_minibatches: 32,
            update_epochs: 10,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip_coef: 0.2,
            clip_coef_vf: None,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            target_kl: None,
            norm_adv: true,
            normalize_obs: false,
            normalize_reward: false,
            adam_eps: 1e-5,
            parallel_nets: true,
            net: NetConfig::default(),
        }
    }
}

impl PpoConfig {
    /// The thesis's update sizes: 2048 steps, minibatch 256, 10 epochs, `[256, 256]` tanh.
    pub fn thesis() -> Self {
        Self { num_minibatches: 8, ..Self::default() }
    }

    pub fn batch_size(&self) -> usize {
        self.num_steps * self.num_envs
    }

    pub fn minibatch_size(&self) -> usize {
        self.batch_size() / self.num_minibatches
    }

    /// Checks every field; the message names the key and the offending value.
    pub fn validate(&self) -> Result<(), String> {
        let b = self.batch_size();
        if self.num_steps == 0 {
            return Err("`ppo.num_steps` must be at least 1, got 0".into());
        }
        if self.num_envs == 0 {
            return Err("`ppo.num_envs` must be at least 1, got 0".into());
        }
        if self.num_minibatches == 0 || !b.is_multiple_of(self.num_minibatches) {
            return Err(format!(
                "`ppo.num_minibatches` must divide the batch size (num_steps * num_envs), got {b} / {}",
                self.num_minibatches
            ));
        }
        if self.minibatch_size() < 2 && self.norm_adv {
            return Err(format!("`ppo.num_minibatches` leaves minibatches of {} sample(s): advantage normalization needs 2", self.minibatch_size()));
        }
        if self.update_epochs == 0 {
            return Err("`ppo.update_epochs` must be at least 1, got 0".into());
        }
        for (key, v) in [("gamma", self.gamma), ("gae_lambda", self.gae_lambda)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("`ppo.{key}` must be in [0, 1], got {v}"));
            }
        }
        for (key, v) in [("clip_coef", self.clip_coef), ("max_grad_norm", self.max_grad_norm), ("adam_eps", self.adam_eps)] {
            if !is_positive(v) {
                return Err(format!("`ppo.{key}` must be positive, got {v}"));
            }
        }
        for (key, v) in [("ent_coef", self.ent_coef), ("vf_coef", self.vf_coef)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("`ppo.{key}` must be non-negative, got {v}"));
            }
        }
        if let Some(v) = self.clip_coef_vf && !is_positive(v) {
            return Err(format!("`ppo.clip_coef_vf` must be positive when set, got {v}"));
        }
        if let Some(v) = self.target_kl && !is_positive(v) {
            return Err(format!("`ppo.target_kl` must be positive when set, got {v}"));
        }
        self.learning_rate.validate("ppo.learning_rate")?;
        Ok(())
    }
}
