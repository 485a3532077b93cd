//! The PPO loop: collect a rollout, optionally relabel its rewards (AIRL), compute advantages,
//! update. Synchronous and in one process; the services drive the same pieces over transports.

use serde::{Deserialize, Serialize};

use crate::buffer::RolloutBuffer;
use crate::ppo::{Ppo, UpdateStats};
use crate::rollout::Collector;
use pnp_common::env::Env;

/// One row per update.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UpdateLog {
    pub num_timesteps: u64,
    pub stats: UpdateStats,
    /// Over the episodes that finished during the rollout (NaN when none did).
    pub mean_episode_return: f64,
    pub success_rate: f64,
    pub episodes: usize,
}

/// Trains until `ppo.counters.num_timesteps >= until_timesteps` or `on_update` returns false.
/// `relabel` may rewrite `buf.rewards` before the advantages are computed (it sees the whole
/// rollout, and the agent, for log-probabilities).
pub fn train<E: Env>(
    ppo: &mut Ppo,
    collector: &mut Collector<E>,
    until_timesteps: u64,
    mut relabel: impl FnMut(&mut Ppo, &mut RolloutBuffer),
    mut on_update: impl FnMut(&Ppo, &UpdateLog) -> bool,
) -> Result<Vec<UpdateLog>, E::Error> {
    let cfg = ppo.config.clone();
    let mut buf = RolloutBuffer::new(cfg.num_steps, cfg.num_envs, ppo.obs_dim(), ppo.act_dim());
    let mut log = Vec::new();
    while ppo.counters.num_timesteps < until_timesteps {
        collector.collect(ppo, &mut buf)?;
        relabel(ppo, &mut buf);
        ppo.compute_advantages(&mut buf);
        let stats = ppo.update(&buf);
        let eps = collector.take_episodes();
        let n = eps.len();
        let row = UpdateLog {
            num_timesteps: ppo.counters.num_timesteps,
            stats,
            mean_episode_return: if n == 0 { f64::NAN } else { eps.iter().map(|e| e.episode_return).sum::<f64>() / n as f64 },
            success_rate: if n == 0 { f64::NAN } else { eps.iter().filter(|e| e.success).count() as f64 / n as f64 },
            episodes: n,
        };
        let go_on = on_update(ppo, &row);
        log.push(row);
        if !go_on {
            break;
        }
    }
    Ok(log)
}

/// No relabeling: PPO optimizes the environment's reward.
pub fn env_reward(_: &mut Ppo, _: &mut RolloutBuffer) {}
