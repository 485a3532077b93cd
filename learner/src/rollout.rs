//! Rollout collection through [`VecEnv`] (auto-reset and episode seeds as the actors have them),
//! with episode bookkeeping, and deterministic evaluation.

use serde::{Deserialize, Serialize};

use crate::buffer::RolloutBuffer;
use crate::ppo::Ppo;
use pnp_common::action::clip;
use pnp_common::env::{episode_seed, Env, VecEnv};

/// A finished episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Undiscounted sum of the environment's rewards.
    pub episode_return: f64,
    pub length: usize,
    pub success: bool,
}

/// `num_envs` environments stepped in lockstep, each reset when its episode ends.
pub struct Collector<E: Env> {
    pub envs: VecEnv<E>,
    returns: Vec<f64>,
    lengths: Vec<usize>,
    /// Episodes finished since the last [`Collector::take_episodes`].
    pub episodes: Vec<EpisodeRecord>,
}

impl<E: Env> Collector<E> {
    /// Lane j's n-th episode is seeded `pnp_common::env::training_seed(seed, j, n)`.
    pub fn new(envs: Vec<E>, seed: u64) -> Result<Self, E::Error> {
        let n = envs.len();
        Ok(Self { envs: VecEnv::new(envs, seed)?, returns: vec![0.0; n], lengths: vec![0; n], episodes: Vec::new() })
    }

    pub fn take_episodes(&mut self) -> Vec<EpisodeRecord> {
        std::mem::take(&mut self.episodes)
    }

    /// Fills `buf` with `buf.num_steps` steps of the current policy and counts them in
    /// `ppo.counters.num_timesteps`.
    pub fn collect(&mut self, ppo: &mut Ppo, buf: &mut RolloutBuffer) -> Result<(), E::Error> {
        let n_envs = self.envs.len();
        assert_eq!(buf.num_envs, n_envs, "buffer has {} envs, collector {n_envs}", buf.num_envs);
        buf.reset();
        let mut obs_in = self.envs.obs().to_vec();
        // The current observations were folded into the statistics when they arrived (at the
        // end of the previous rollout); only the very first ones are new.
        ppo.normalize_obs(&mut obs_in, ppo.counters.num_timesteps == 0);
        while !buf.is_full() {
            let (actions, log_probs, values) = ppo.act(&obs_in);
            let steps = self.envs.step(&actions)?;
            let mut rewards: Vec<f32> = steps.iter().map(|s| s.reward).collect();
            let terminated: Vec<bool> = steps.iter().map(|s| s.end.terminated()).collect();
            let truncated: Vec<bool> = steps.iter().map(|s| s.end.truncated()).collect();
            for (i, s) in steps.iter().enumerate() {
                self.returns[i] += s.reward as f64;
                self.lengths[i] += 1;
                if s.end.is_over() {
                    self.episodes.push(EpisodeRecord { episode_return: self.returns[i], length: self.lengths[i], success: s.success });
                    self.returns[i] = 0.0;
                    self.lengths[i] = 0;
                }
            }
            let dones: Vec<bool> = steps.iter().map(|s| s.end.is_over()).collect();
            if let Some(rn) = &mut ppo.reward_norm {
                rn.step(&mut rewards, &dones);
            }
            let mut next_obs = self.envs.final_obs().to_vec();
            ppo.normalize_obs(&mut next_obs, false);
            buf.add(&obs_in, &actions, &log_probs, &values, &rewards, &next_obs, &terminated, &truncated);
            obs_in = self.envs.obs().to_vec();
            ppo.normalize_obs(&mut obs_in, true);
        }
        buf.last_obs.copy_from_slice(&obs_in);
        ppo.counters.num_timesteps += (buf.num_steps * n_envs) as u64;
        Ok(())
    }
}

/// Results of deterministic evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub episodes: usize,
    pub mean_return: f64,
    pub success_rate: f64,
}

/// Runs `episodes` episodes with the mean action mu(s), episode i seeded
/// [`episode_seed`]`(seed, i)`.
pub fn evaluate<E: Env>(ppo: &Ppo, env: &mut E, episodes: usize, seed: u64) -> Result<EvalReport, E::Error> {
    let (mut total, mut successes) = (0.0, 0);
    let mut obs = vec![0f32; env.obs_dim()];
    for i in 0..episodes {
        env.reset(episode_seed(seed, i as u64), &mut obs)?;
        loop {
            let mut o = obs.clone();
            if let Some(n) = &ppo.obs_norm {
                n.normalize(&mut o);
            }
            let a = clip(&ppo.act_deterministic(&o));
            let out = env.step(&a, &mut obs)?;
            total += out.reward as f64;
            if out.end.is_over() {
                successes += out.success as usize;
                break;
            }
        }
    }
    Ok(EvalReport { episodes, mean_return: total / episodes as f64, success_rate: successes as f64 / episodes as f64 })
}
