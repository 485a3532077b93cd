//! The AIRL discriminator (thesis eqs. 2.21-2.23) as pure functions of tensors, named with
//! imitation's sign conventions: logits are high for expert samples, labels are one for expert
//! samples.
//!
//! D(s, a, s') = exp(f) / (exp(f) + pi(a|s)) (eq. 2.21), so
//! logit D = log D - log(1 - D) = f(s, a, s') - log pi(a|s).

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use pnp_common::nets::RewardNet;

/// `f(s, a, s', done) - log pi(a|s)`, the logit of eq. 2.21. `train` lets the reward net's
/// input normalization fold in the batch (as imitation's training mode does).
/// shapes: `obs, next_obs [B, obs_dim]`, `actions [B, act_dim]`, `dones [B]`,
/// `log_policy_act_prob [B]` `-> [B]`.
pub fn logits_expert_is_high(
    reward_net: &mut RewardNet,
    obs: &Tensor,
    actions: &Tensor,
    next_obs: &Tensor,
    dones: &Tensor,
    log_policy_act_prob: &Tensor,
    train: bool,
) -> Tensor {
    reward_net.f(obs, actions, next_obs, dones, train) - log_policy_act_prob
}

/// Binary cross-entropy of the logits against `labels_expert_is_one` (1.0 expert, 0.0
/// generator), averaged over the batch. shapes: `[B], [B] -> []`.
pub fn disc_loss(logits_expert_is_high: &Tensor, labels_expert_is_one: &Tensor) -> Tensor {
    logits_expert_is_high.binary_cross_entropy_with_logits::<Tensor>(labels_expert_is_one, None, None, tch::Reduction::Mean)
}

/// The discriminator's diagnostics per update (imitation's `compute_train_stats`; thesis 4.1.1
/// tuned AIRL by these: healthy training kept `disc_acc` near 0.7-0.8).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DiscStats {
    pub disc_loss: f64,
    /// Fraction of samples classified right (logit > 0 means "expert").
    pub disc_acc: f64,
    pub disc_acc_expert: f64,
    pub disc_acc_gen: f64,
    /// Mean entropy of the Bernoulli(sigmoid(logit)) label distribution; ln 2 at confusion.
    pub disc_entropy: f64,
    pub disc_proportion_expert_pred: f64,
    pub disc_proportion_expert_true: f64,
    pub n_expert: f64,
    pub n_generated: f64,
}

/// imitation's `compute_train_stats`, on the same inputs.
pub fn compute_train_stats(logits_expert_is_high: &Tensor, labels_expert_is_one: &Tensor, disc_loss: &Tensor) -> DiscStats {
    tch::no_grad(|| {
        let is_gen_pred = logits_expert_is_high.lt(0.0);
        let is_gen_true = labels_expert_is_one.eq(0.0);
        let is_expert_true = is_gen_true.logical_not();
        let n_labels = labels_expert_is_one.size()[0] as f64;
        let n_generated = is_gen_true.to_kind(Kind::Float).sum(Kind::Float).double_value(&[]);
        let n_expert = n_labels - n_generated;
        let n_expert_pred = n_labels - is_gen_pred.to_kind(Kind::Float).sum(Kind::Float).double_value(&[]);
        let correct = is_gen_pred.eq_tensor(&is_gen_true);
        let acc = correct.to_kind(Kind::Float).mean(Kind::Float).double_value(&[]);
        let n_right_expert = is_expert_true.logical_and(&correct).to_kind(Kind::Float).sum(Kind::Float).double_value(&[]);
        let n_right_gen = is_gen_true.logical_and(&correct).to_kind(Kind::Float).sum(Kind::Float).double_value(&[]);
        // Bernoulli(logits = x) entropy: softplus(x) - x * sigmoid(x) (= torch's
        // binary_cross_entropy_with_logits(x, sigmoid(x))).
        let p = logits_expert_is_high.sigmoid();
        let entropy = logits_expert_is_high
            .binary_cross_entropy_with_logits::<Tensor>(&p, None, None, tch::Reduction::Mean)
            .double_value(&[]);
        DiscStats {
            disc_loss: disc_loss.mean(Kind::Float).double_value(&[]),
            disc_acc: acc,
            disc_acc_expert: if n_expert < 1.0 { f64::NAN } else { n_right_expert / n_expert },
            disc_acc_gen: n_right_gen / n_generated.max(1.0),
            disc_entropy: entropy,
            disc_proportion_expert_pred: if n_labels > 0.0 { n_expert_pred / n_labels } else { f64::NAN },
            disc_proportion_expert_true: if n_labels > 0.0 { n_expert / n_labels } else { f64::NAN },
            n_expert,
            n_generated,
        }
    })
}

/// What the generator is trained on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GeneratorReward {
    /// f(s, a, s') itself, what imitation's AIRL gives the generator (`reward_train`); the
    /// policy's entropy term then comes from PPO's `ent_coef`.
    F,
    /// log D - log(1 - D) = f - log pi(a|s) (Fu et al.'s form, entropy-regularized).
    LogitD,
}

/// The generator's reward for a batch of transitions, without gradients and without touching
/// the normalization statistics. shapes as [`logits_expert_is_high`].
pub fn generator_reward(
    reward_net: &mut RewardNet,
    mode: GeneratorReward,
    obs: &Tensor,
    actions: &Tensor,
    next_obs: &Tensor,
    dones: &Tensor,
    log_policy_act_prob: &Tensor,
) -> Tensor {
    tch::no_grad(|| {
        let f = reward_net.f(obs, actions, next_obs, dones, false);
        match mode {
            GeneratorReward::F => f,
            GeneratorReward::LogitD => f - log_policy_act_prob,
        }
    })
}
