//! What the learner takes from a run spec: its PPO section as the learner's [`PpoConfig`].

use crate::config::{NetConfig, PpoConfig};
use crate::schedule::Schedule;
use pnp_common::runspec::{LearningRate, RunSpec};

/// The learner's PPO config for a (validated) run spec: Stable-Baselines3's names mapped to
/// CleanRL's (`n_steps` -> `num_steps`, `batch_size` -> `num_minibatches` =
/// rollout / `batch_size`, `n_epochs` -> `update_epochs`, `clip_range` -> `clip_coef`), one
/// environment per workcell of every actor. Settings the spec does not carry (`adam_eps`,
/// `parallel_nets`) keep [`PpoConfig::default`]'s values.
pub fn ppo_config(spec: &RunSpec) -> PpoConfig {
    let p = &spec.ppo;
    let num_envs = spec.cluster.num_envs();
    let defaults = PpoConfig::default();
    let config = PpoConfig {
        learning_rate: match p.learning_rate {
            LearningRate::Constant(v) => Schedule::Constant(v),
            LearningRate::Linear(ref l) => Schedule::Linear { start: l.start, end: l.end },
        },
        num_steps: p.n_steps,
        num_envs,
        num_minibatches: (p.n_steps * num_envs / p.batch_size.max(1)).max(1),
        update_epochs: p.n_epochs,
        gamma: p.gamma,
        gae_lambda: p.gae_lambda,
        clip_coef: p.clip_range,
        clip_coef_vf: p.clip_range_vf,
        ent_coef: p.ent_coef,
        vf_coef: p.vf_coef,
        max_grad_norm: p.max_grad_norm,
        target_kl: p.target_kl,
        norm_adv: p.normalize_advantage,
        normalize_obs: p.normalize_obs,
        normalize_reward: p.normalize_reward,
        net: NetConfig {
            pi_hidden: p.net.pi_hidden.clone(),
            vf_hidden: p.net.vf_hidden.clone(),
            activation: p.net.activation,
            log_std_init: p.net.log_std_init,
            ortho_init: p.net.ortho_init,
        },
        ..defaults
    };
    debug_assert!(spec.validate().is_err() || config.validate().is_ok(), "a valid run spec gives a valid PpoConfig: {:?}", config.validate());
    config
}

#[cfg(test)]
mod tests {
    use super::*;
    use pnp_common::runspec::{small_run_spec, thesis_run_spec};

    #[test]
    fn thesis_spec_is_the_learners_thesis_config() {
        assert_eq!(ppo_config(&thesis_run_spec()), PpoConfig::thesis());
    }

    #[test]
    fn minibatch_and_envs_follow_the_cluster() {
        let mut spec = small_run_spec();
        spec.cluster.actors = 2;
        spec.cluster.workcells_per_actor = 4;
        spec.ppo.n_steps = 256;
        spec.ppo.batch_size = 512;
        spec.validate().unwrap();
        let c = ppo_config(&spec);
        assert_eq!((c.num_envs, c.batch_size(), c.minibatch_size()), (8, 2048, 512));
        c.validate().unwrap();
    }
}
