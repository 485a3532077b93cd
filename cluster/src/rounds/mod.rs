//! The AIRL round loop in one process (imitation's `AdversarialTrainer.train`), PPO and AIRL with
//! no service between them: each round collects one PPO rollout whose rewards come from the
//! current discriminator, updates the generator on it, stores its transitions in the replay
//! buffer, then trains the discriminator `n_disc_updates_per_round` times. The tests and examples
//! on the reaching task run it ([`reach`]); the cluster's rounds are `learner/phases/rounds.rs`'s.

pub mod reach;

use serde::{Deserialize, Serialize};

use pnp_discriminator::airl::DiscStats;
use pnp_discriminator::trainer::Airl;
use pnp_discriminator::transitions::Transitions;
use pnp_learner::buffer::RolloutBuffer;
use pnp_common::env::Env;
use pnp_learner::rollout::Collector;
use pnp_learner::{Ppo, UpdateStats};

/// One row per round.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoundLog {
    pub round: usize,
    pub num_timesteps: u64,
    pub generator: UpdateStats,
    /// The last discriminator update's diagnostics.
    pub disc: DiscStats,
    /// Mean environment (true) return of the episodes finished in the round.
    pub mean_env_return: f64,
    pub success_rate: f64,
}

/// The transitions of a rollout as the discriminator sees them
/// ([`Transitions::from_policy_steps`]).
pub fn rollout_transitions(buf: &RolloutBuffer) -> Transitions {
    Transitions::from_policy_steps(buf.obs_dim, buf.act_dim, &buf.obs, &buf.actions, &buf.next_obs, buf.terminated.iter().copied())
}

/// Runs `rounds` AIRL rounds for one phase.
pub fn train_airl<E: Env>(
    ppo: &mut Ppo,
    collector: &mut Collector<E>,
    airl: &mut Airl,
    phase: &str,
    rounds: usize,
    mut on_round: impl FnMut(&Ppo, &Airl, &RoundLog),
) -> anyhow::Result<Vec<RoundLog>> {
    let cfg = ppo.config.clone();
    let mut buf = RolloutBuffer::new(cfg.num_steps, cfg.num_envs, ppo.obs_dim(), ppo.act_dim());
    let mut log = Vec::new();
    for round in 0..rounds {
        collector.collect(ppo, &mut buf)?;
        let t = rollout_transitions(&buf);
        let lp = |o: &[f32], a: &[f32]| ppo.log_prob(o, a);
        buf.rewards = airl.generator_rewards(phase, &t, &lp)?;
        ppo.compute_advantages(&mut buf);
        let generator = ppo.update(&buf);
        airl.store_gen(phase, &t)?;
        let mut disc = DiscStats::default();
        for _ in 0..airl.config.n_disc_updates_per_round {
            let lp = |o: &[f32], a: &[f32]| ppo.log_prob(o, a);
            disc = airl.train_disc(phase, &lp)?;
        }
        let eps = collector.take_episodes();
        let n = eps.len().max(1) as f64;
        let row = RoundLog {
            round,
            num_timesteps: ppo.counters.num_timesteps,
            generator,
            disc,
            mean_env_return: eps.iter().map(|e| e.episode_return).sum::<f64>() / n,
            success_rate: eps.iter().filter(|e| e.success).count() as f64 / n,
        };
        on_round(ppo, airl, &row);
        log.push(row);
    }
    Ok(log)
}
