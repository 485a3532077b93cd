//! The `bc` phase's whole procedure, shared by the learner and `pnp bc`: behaviour cloning on the
//! demonstrations (`pnp_learner::bc`), then DAgger rounds in the bc scenario
//! (`pnp_workcell::dagger`), each adding the states the clone visited, labelled by the expert.
//! The rollouts run in this process: a few dozen episodes, a fraction of the phase's time.

use pnp_workcell::config::WorkcellConfig;
use pnp_common::runspec::Bc;
use pnp_learner::bc::{clone_policy, BcConfig, BcData, BcStats};
use pnp_learner::Ppo;
use serde::Serialize;

/// One DAgger round as it went: the clone's own success before the round's training.
#[derive(Debug, Clone, Serialize)]
pub struct DaggerRound {
    pub episodes: u64,
    pub picked: u64,
    pub seated: u64,
    pub labelled_states: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct BcReport {
    pub first_fit: BcStats,
    pub dagger: Vec<DaggerRound>,
    pub last_fit: BcStats,
}

/// Clones `data` into `ppo`, then runs `spec.dagger_rounds` DAgger rounds in `env` (episode
/// seeds from `seed`, disjoint per round); `progress(round)` after each fit.
pub fn clone_with_dagger(ppo: &mut Ppo, mut data: BcData, spec: &Bc, env: &WorkcellConfig, seed: u64, mut progress: impl FnMut(usize)) -> anyhow::Result<BcReport> {
    let cfg = |steps: usize| BcConfig {
        gradient_steps: steps,
        batch_size: spec.batch_size,
        learning_rate: spec.learning_rate,
        log_std_init: spec.log_std_init.clone(),
        validation_fraction: spec.validation_fraction,
    };
    let first_fit = clone_policy(ppo, &data, &cfg(spec.gradient_steps), seed)?;
    progress(0);
    let mut last_fit = first_fit.clone();
    let mut rounds = Vec::new();
    for r in 0..spec.dagger_rounds {
        // Episode seeds 2^40 + r * 2^20 + i: far from the demonstrations' and the evaluation's.
        let ep_seed = seed.wrapping_add((1u64 << 40) + ((r as u64) << 20));
        let got = pnp_workcell::dagger::collect(env.clone(), spec.dagger_episodes, ep_seed, |obs| ppo.act_deterministic(obs))?;
        data.add_rows(&got.obs, &got.expert_acts);
        rounds.push(DaggerRound { episodes: got.episodes, picked: got.picked, seated: got.seated, labelled_states: got.expert_acts.len() / pnp_workcell::task::ACT_DIM });
        tracing::info!(round = r + 1, picked = got.picked, seated = got.seated, episodes = got.episodes, data = data.len(), "dagger round");
        last_fit = clone_policy(ppo, &data, &cfg(spec.dagger_gradient_steps), seed.wrapping_add(r as u64 + 1))?;
        progress(r + 1);
    }
    Ok(BcReport { first_fit, dagger: rounds, last_fit })
}
