//! Rollout collection from the learner's own [`Env`]s, with auto-reset, episode bookkeeping and
//! deterministic evaluation.

use serde::{Deserialize, Serialize};

use crate::buffer::RolloutBuffer;
use crate::env::Env;
use pnp_common::action::clip;
use crate::ppo::Ppo;
use pnp_common::rng::LearnerRng;

/// A finished episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Undiscounted sum of the environment's rewards.
    pub episode_return: f64,
    pub length: usize,
    pub success: bool,
}

/// `num_envs` environments stepped in lockstep, each reset when its episode ends.
#[derive(Debug, Clone)]
pub struct Collector<E: Env + Clone> {
    pub envs: Vec<E>,
    /// The environments' own random numbers (resets), apart from the agent's.
    pub env_rng: LearnerRng,
    /// Current raw observations. shape: `[num_envs, obs_dim]`
    pub obs: Vec<f32>,
    returns: Vec<f64>,
    lengths: Vec<usize>,
    /// Episodes finished since the last [`Collector::take_episodes`].
    pub episodes: Vec<EpisodeRecord>,
}

impl<E: Env + Clone> Collector<E> {
    pub fn new(mut envs: Vec<E>, seed: u64) -> Self {
        let mut env_rng = LearnerRng::seed_from_u64(seed);
        let obs = envs.iter_mut().flat_map(|e| e.reset(&mut env_rng)).collect();
        let n = envs.len();
        Self { envs, env_rng, obs, returns: vec![0.0; n], lengths: vec![0; n], episodes: Vec::new() }
    }

    pub fn take_episodes(&mut self) -> Vec<EpisodeRecord> {
        std::mem::take(&mut self.episodes)
    }

    /// Fills `buf` with `buf.num_steps` steps of the current policy and counts them in
    /// `ppo.counters.num_timesteps`.
    pub fn collect(&mut self, ppo: &mut Ppo, buf: &mut RolloutBuffer) {
        let n_envs = self.envs.len();
        let od = ppo.obs_dim();
        assert_eq!(buf.num_envs, n_envs, "buffer has {} envs, collector {n_envs}", buf.num_envs);
        buf.reset();
        let update_norm = true;
        let mut obs_in = self.obs.clone();
        // The current observations were folded into the statistics when they arrived (at the
        // end of the previous rollout); only the very first ones are new.
        ppo.normalize_obs(&mut obs_in, ppo.counters.num_timesteps == 0);
        while !buf.is_full() {
            let (actions, log_probs, values) = ppo.act(&obs_in);
            let mut next_obs_raw = Vec::with_capacity(n_envs * od);
            let mut rewards = vec![0f32; n_envs];
            let mut terminated = vec![false; n_envs];
            let mut truncated = vec![false; n_envs];
            let mut reset_obs = self.obs.clone();
            for (i, env) in self.envs.iter_mut().enumerate() {
                let a = clip(&actions[i * ppo.act_dim()..(i + 1) * ppo.act_dim()]);
                let out = env.step(&a);
                self.returns[i] += out.reward as f64;
                self.lengths[i] += 1;
                rewards[i] = out.reward;
                terminated[i] = out.terminated;
                truncated[i] = out.truncated;
                next_obs_raw.extend_from_slice(&out.obs);
                if out.terminated || out.truncated {
                    self.episodes.push(EpisodeRecord { episode_return: self.returns[i], length: self.lengths[i], success: out.success });
                    self.returns[i] = 0.0;
                    self.lengths[i] = 0;
                    reset_obs[i * od..(i + 1) * od].copy_from_slice(&env.reset(&mut self.env_rng));
                } else {
                    reset_obs[i * od..(i + 1) * od].copy_from_slice(&out.obs);
                }
            }
            let dones: Vec<bool> = terminated.iter().zip(&truncated).map(|(a, b)| *a || *b).collect();
            if let Some(rn) = &mut ppo.reward_norm {
                rn.step(&mut rewards, &dones);
            }
            let mut next_obs = next_obs_raw;
            ppo.normalize_obs(&mut next_obs, false);
            buf.add(&obs_in, &actions, &log_probs, &values, &rewards, &next_obs, &terminated, &truncated);
            self.obs = reset_obs;
            obs_in = self.obs.clone();
            ppo.normalize_obs(&mut obs_in, update_norm);
        }
        buf.last_obs.copy_from_slice(&obs_in);
        ppo.counters.num_timesteps += (buf.num_steps * n_envs) as u64;
    }
}

/// Results of deterministic evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub episodes: usize,
    pub mean_return: f64,
    pub success_rate: f64,
}

/// Runs `episodes` episodes with the mean action mu(s), from resets drawn with `seed`.
pub fn evaluate<E: Env>(ppo: &Ppo, env: &mut E, episodes: usize, seed: u64) -> EvalReport {
    let mut rng = LearnerRng::seed_from_u64(seed);
    let (mut total, mut successes) = (0.0, 0);
    for _ in 0..episodes {
        let mut obs = env.reset(&mut rng);
        loop {
            let mut o = obs.clone();
            if let Some(n) = &ppo.obs_norm {
                n.normalize(&mut o);
            }
            let a = clip(&ppo.act_deterministic(&o));
            let out = env.step(&a);
            total += out.reward as f64;
            obs = out.obs;
            if out.terminated || out.truncated {
                successes += out.success as usize;
                break;
            }
        }
    }
    EvalReport { episodes, mean_return: total / episodes as f64, success_rate: successes as f64 / episodes as f64 }
}
