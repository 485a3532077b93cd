//! The environment interface every task implements (the learner's toy tasks and the workcell),
//! the one auto-reset loop that steps several of them in lockstep ([`VecEnv`]), and the one
//! scheme that seeds their episodes ([`training_seed`], [`episode_seed`]). The serial PPO loop,
//! the tests, the Python vector env and the cluster's actors all step environments through these.

use crate::action;

/// How a step left its episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EpisodeEnd {
    Continues,
    /// Ended by the task (success or failure): nothing follows, no value is bootstrapped.
    Terminated,
    /// Cut off (the horizon): the episode could have gone on, its value is bootstrapped from the
    /// final observation.
    Truncated,
}

impl EpisodeEnd {
    /// From the gymnasium pair; `terminated` wins when both are set.
    pub fn from_flags(terminated: bool, truncated: bool) -> Self {
        match (terminated, truncated) {
            (true, _) => EpisodeEnd::Terminated,
            (false, true) => EpisodeEnd::Truncated,
            (false, false) => EpisodeEnd::Continues,
        }
    }

    pub fn is_over(self) -> bool {
        self != EpisodeEnd::Continues
    }

    pub fn terminated(self) -> bool {
        self == EpisodeEnd::Terminated
    }

    pub fn truncated(self) -> bool {
        self == EpisodeEnd::Truncated
    }
}

/// One step's outcome (the observation is written into the caller's buffer).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step<I> {
    pub reward: f32,
    pub end: EpisodeEnd,
    /// Whether the task counts the episode as solved (meaningful at its end).
    pub success: bool,
    /// What else the task reports of the step (the workcell's `StepInfo`; `()` for toy tasks).
    pub info: I,
}

pub trait Env {
    type Info: Clone;
    type Error: std::error::Error + Send + Sync + 'static;
    fn obs_dim(&self) -> usize;
    fn act_dim(&self) -> usize;
    /// Starts the episode that `seed` determines and writes its first observation.
    fn reset(&mut self, seed: u64, obs: &mut [f32]) -> Result<(), Self::Error>;
    /// Applies `action` (each entry in [-1, 1]: [`VecEnv`] clips, eq. 3.5) and writes the next
    /// observation (the final one when the episode ended).
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step<Self::Info>, Self::Error>;
}

/// The seed of lane `lane`'s `n`-th training episode in a vector whose first lane starts from
/// `first`. The lanes' first episodes are consecutive seeds, so that actor `a` with `k` lanes
/// starting at `seed + a k` continues where actor `a - 1` ends; later episodes step by a large
/// odd constant (2^32 over the golden ratio), so they collide neither with another lane's nor
/// with another actor's for any practical number of lanes and episodes.
pub fn training_seed(first: u64, lane: usize, n: u64) -> u64 {
    first.wrapping_add(lane as u64).wrapping_add(n.wrapping_mul(0x9E37_79B9))
}

/// The seed of episode `i` of a numbered set (evaluation episodes, demonstrations) seeded
/// `seed`: consecutive, so that `pnp eval --seed S --episodes N` runs seeds S..S+N whichever
/// process claims which episode.
pub fn episode_seed(seed: u64, i: u64) -> u64 {
    seed.wrapping_add(i)
}

/// K environments stepped in lockstep with same-step auto-reset (gymnasium's `VectorEnv`
/// default): when a lane's episode ends, [`VecEnv::final_obs`] keeps that episode's last
/// observation and [`VecEnv::obs`] holds the first one of the lane's next episode, seeded by
/// [`training_seed`].
pub struct VecEnv<E: Env> {
    envs: Vec<E>,
    first_seed: u64,
    /// The number of the episode each lane is in.
    episode: Vec<u64>,
    obs_dim: usize,
    act_dim: usize,
    /// shape: `[K, obs_dim]`: what the policy acts on next.
    obs: Vec<f32>,
    /// shape: `[K, obs_dim]`: the last step's own next observations (the final one of an episode
    /// that ended, where `obs` already holds the next episode's first).
    final_obs: Vec<f32>,
}

impl<E: Env> VecEnv<E> {
    /// Starts every lane's first episode. `envs` must not be empty and share their dimensions.
    pub fn new(envs: Vec<E>, first_seed: u64) -> Result<Self, E::Error> {
        assert!(!envs.is_empty(), "a vector of environments needs at least one");
        let (obs_dim, act_dim) = (envs[0].obs_dim(), envs[0].act_dim());
        assert!(envs.iter().all(|e| e.obs_dim() == obs_dim && e.act_dim() == act_dim), "the environments' dimensions differ");
        let k = envs.len();
        let mut v = Self { envs, first_seed, episode: vec![0; k], obs_dim, act_dim, obs: vec![0.0; k * obs_dim], final_obs: vec![0.0; k * obs_dim] };
        v.reset(first_seed)?;
        Ok(v)
    }

    /// Starts every lane again from episode 0, the vector now seeded from `first_seed`.
    pub fn reset(&mut self, first_seed: u64) -> Result<(), E::Error> {
        self.first_seed = first_seed;
        self.episode.iter_mut().for_each(|n| *n = 0);
        for j in 0..self.envs.len() {
            self.reset_lane(j)?;
        }
        self.final_obs.copy_from_slice(&self.obs);
        Ok(())
    }

    fn reset_lane(&mut self, j: usize) -> Result<(), E::Error> {
        let d = self.obs_dim;
        let seed = training_seed(self.first_seed, j, self.episode[j]);
        self.envs[j].reset(seed, &mut self.obs[j * d..(j + 1) * d])
    }

    /// Steps every lane with its row of `actions` (`[K, act_dim]`, clipped to [-1, 1] here, eq.
    /// 3.5: the unclipped draw is what a rollout stores) and starts the next episode of each lane
    /// whose episode ended.
    pub fn step(&mut self, actions: &[f32]) -> Result<Vec<Step<E::Info>>, E::Error> {
        let (d, a) = (self.obs_dim, self.act_dim);
        assert_eq!(actions.len(), self.envs.len() * a, "actions for {} lanes of {a}", self.envs.len());
        let mut steps = Vec::with_capacity(self.envs.len());
        for j in 0..self.envs.len() {
            let clipped = action::clip(&actions[j * a..(j + 1) * a]);
            let step = self.envs[j].step(&clipped, &mut self.final_obs[j * d..(j + 1) * d])?;
            if step.end.is_over() {
                self.episode[j] += 1;
                self.reset_lane(j)?;
            } else {
                self.obs[j * d..(j + 1) * d].copy_from_slice(&self.final_obs[j * d..(j + 1) * d]);
            }
            steps.push(step);
        }
        Ok(steps)
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// The seed lane 0's first episode took.
    pub fn first_seed(&self) -> u64 {
        self.first_seed
    }

    pub fn envs(&self) -> &[E] {
        &self.envs
    }

    /// shape: `[K, obs_dim]`: the observations the next actions answer.
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    /// shape: `[K, obs_dim]`: the last step's next observations (final ones where it ended).
    pub fn final_obs(&self) -> &[f32] {
        &self.final_obs
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Counts its steps; an episode ends after `len` of them (terminated when `len` is odd).
    /// Observes [seed, step, last action].
    struct Counter {
        len: u32,
        seed: u64,
        t: u32,
    }

    impl Env for Counter {
        type Info = u64;
        type Error = std::convert::Infallible;
        fn obs_dim(&self) -> usize {
            3
        }
        fn act_dim(&self) -> usize {
            1
        }
        fn reset(&mut self, seed: u64, obs: &mut [f32]) -> Result<(), Self::Error> {
            (self.seed, self.t) = (seed, 0);
            obs.copy_from_slice(&[seed as f32, 0.0, 0.0]);
            Ok(())
        }
        fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step<u64>, Self::Error> {
            self.t += 1;
            obs.copy_from_slice(&[self.seed as f32, self.t as f32, action[0]]);
            let over = self.t == self.len;
            let end = if !over { EpisodeEnd::Continues } else if self.len % 2 == 1 { EpisodeEnd::Terminated } else { EpisodeEnd::Truncated };
            Ok(Step { reward: 1.0, end, success: over, info: self.seed })
        }
    }

    #[test]
    fn an_ended_lane_keeps_its_final_observation_and_starts_its_next_seed() {
        let mut v = VecEnv::new(vec![Counter { len: 2, seed: 0, t: 0 }, Counter { len: 3, seed: 0, t: 0 }], 40).unwrap();
        assert_eq!(v.obs(), &[40.0, 0.0, 0.0, 41.0, 0.0, 0.0]);
        v.step(&[0.5, 7.0]).unwrap();
        // The action is clipped (eq. 3.5) before the environment sees it.
        assert_eq!(v.obs(), &[40.0, 1.0, 0.5, 41.0, 1.0, 1.0]);
        let steps = v.step(&[0.0, 0.0]).unwrap();
        assert_eq!(steps.iter().map(|s| s.end).collect::<Vec<_>>(), [EpisodeEnd::Truncated, EpisodeEnd::Continues]);
        assert_eq!(steps[0].info, 40, "the step belongs to the episode that ended");
        let next = training_seed(40, 0, 1) as f32;
        assert_eq!(&v.final_obs()[..3], &[40.0, 2.0, 0.0], "the ended episode's last observation");
        assert_eq!(&v.obs()[..3], &[next, 0.0, 0.0], "lane 0's second episode");
        let steps = v.step(&[0.0, 0.0]).unwrap();
        assert_eq!(steps[1].end, EpisodeEnd::Terminated);
        assert_eq!(v.obs()[3], training_seed(40, 1, 1) as f32);
    }

    #[test]
    fn seeds_never_collide_between_lanes_actors_or_episodes() {
        // 8 actors of 4 lanes from seed 1, 300 episodes each.
        let mut seen = std::collections::HashSet::new();
        for actor in 0..8u64 {
            for lane in 0..4 {
                for n in 0..300 {
                    assert!(seen.insert(training_seed(1 + actor * 4, lane, n)), "actor {actor} lane {lane} episode {n}");
                }
            }
        }
        assert_eq!(episode_seed(5001, 3), 5004);
    }

    #[test]
    fn a_reset_starts_every_lane_again_from_the_new_seed() {
        let mut v = VecEnv::new(vec![Counter { len: 1, seed: 0, t: 0 }], 1).unwrap();
        v.step(&[0.0]).unwrap();
        assert_eq!(v.obs()[0], training_seed(1, 0, 1) as f32);
        v.reset(9).unwrap();
        assert_eq!(v.obs()[0], 9.0);
        v.step(&[0.0]).unwrap();
        assert_eq!(v.obs()[0], training_seed(9, 0, 1) as f32);
    }
}
