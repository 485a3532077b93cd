//! Transitions (s, a, s', done) stored flat on the CPU, and the generator replay buffer.

use serde::{Deserialize, Serialize};

use pnp_common::action::clip;
use pnp_common::rng::LearnerRng;
use rand::Rng;

/// `n` transitions. shapes: `obs, next_obs [n, obs_dim]`, `acts [n, act_dim]`, `dones [n]`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Transitions {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub obs: Vec<f32>,
    pub acts: Vec<f32>,
    pub next_obs: Vec<f32>,
    /// 1.0 where s' is terminal (its potential is then zero in eq. 2.22).
    pub dones: Vec<f32>,
}

impl Transitions {
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        Self { obs_dim, act_dim, ..Default::default() }
    }

    pub fn len(&self) -> usize {
        self.dones.len()
    }

    pub fn is_empty(&self) -> bool {
        self.dones.is_empty()
    }

    pub fn push(&mut self, obs: &[f32], act: &[f32], next_obs: &[f32], done: bool) {
        debug_assert_eq!(obs.len(), self.obs_dim);
        debug_assert_eq!(act.len(), self.act_dim);
        self.obs.extend_from_slice(obs);
        self.acts.extend_from_slice(act);
        self.next_obs.extend_from_slice(next_obs);
        self.dones.push(done as u8 as f32);
    }

    /// A policy's steps as the discriminator sees them (imitation records the same): each
    /// sampled action clipped to [-1, 1], what the environment executed; `done` only where the
    /// episode terminated, since a time-limit cut is not a terminal state and its potential
    /// stays (eq. 2.22). shapes: `obs, next_obs [n, obs_dim]`, `sampled_actions [n, act_dim]`,
    /// `terminated [n]`.
    pub fn from_policy_steps(obs_dim: usize, act_dim: usize, obs: &[f32], sampled_actions: &[f32], next_obs: &[f32], terminated: impl IntoIterator<Item = bool>) -> Self {
        let mut t = Transitions::new(obs_dim, act_dim);
        let (o, a) = (obs_dim, act_dim);
        for (i, done) in terminated.into_iter().enumerate() {
            t.push(&obs[i * o..(i + 1) * o], &clip(&sampled_actions[i * a..(i + 1) * a]), &next_obs[i * o..(i + 1) * o], done);
        }
        t
    }

    /// The rows at `idx`, in that order.
    pub fn select(&self, idx: &[usize]) -> Transitions {
        let mut out = Transitions::new(self.obs_dim, self.act_dim);
        let (o, a) = (self.obs_dim, self.act_dim);
        for &i in idx {
            out.obs.extend_from_slice(&self.obs[i * o..(i + 1) * o]);
            out.acts.extend_from_slice(&self.acts[i * a..(i + 1) * a]);
            out.next_obs.extend_from_slice(&self.next_obs[i * o..(i + 1) * o]);
            out.dones.push(self.dones[i]);
        }
        out
    }

    /// Checks shapes and that every number is finite; the message names the field.
    pub fn validate(&self, what: &str) -> Result<(), String> {
        let n = self.len();
        for (name, len, want) in [
            ("obs", self.obs.len(), n * self.obs_dim),
            ("acts", self.acts.len(), n * self.act_dim),
            ("next_obs", self.next_obs.len(), n * self.obs_dim),
        ] {
            if len != want {
                return Err(format!("{what}: `{name}` has {len} values, expected {want} ({n} transitions)"));
            }
        }
        for (name, v) in [("obs", &self.obs), ("acts", &self.acts), ("next_obs", &self.next_obs), ("dones", &self.dones)] {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(format!("{what}: `{name}` value {i} is not finite ({})", v[i]));
            }
        }
        Ok(())
    }
}

/// A ring buffer of the newest `capacity` generator transitions (imitation's
/// `gen_replay_buffer_capacity`), sampled uniformly with replacement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayBuffer {
    pub capacity: usize,
    pub data: Transitions,
    /// Next row to overwrite once full.
    pub next: usize,
}

impl ReplayBuffer {
    pub fn new(capacity: usize, obs_dim: usize, act_dim: usize) -> Self {
        assert!(capacity > 0, "`gen_replay_buffer_capacity` must be at least 1");
        Self { capacity, data: Transitions::new(obs_dim, act_dim), next: 0 }
    }

    pub fn len(&self) -> usize {
        self.data.len()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    pub fn store(&mut self, t: &Transitions) {
        let (o, a) = (t.obs_dim, t.act_dim);
        for i in 0..t.len() {
            let (obs, act, nobs) = (&t.obs[i * o..(i + 1) * o], &t.acts[i * a..(i + 1) * a], &t.next_obs[i * o..(i + 1) * o]);
            if self.data.len() < self.capacity {
                self.data.push(obs, act, nobs, t.dones[i] > 0.5);
            } else {
                let j = self.next;
                self.data.obs[j * o..(j + 1) * o].copy_from_slice(obs);
                self.data.acts[j * a..(j + 1) * a].copy_from_slice(act);
                self.data.next_obs[j * o..(j + 1) * o].copy_from_slice(nobs);
                self.data.dones[j] = t.dones[i];
            }
            self.next = (self.next + 1) % self.capacity;
        }
    }

    pub fn sample(&self, n: usize, rng: &mut LearnerRng) -> Transitions {
        assert!(!self.is_empty(), "no generator samples: collect a rollout before training the discriminator");
        let idx: Vec<usize> = (0..n).map(|_| rng.0.random_range(0..self.len())).collect();
        self.data.select(&idx)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ring_keeps_the_newest() {
        let mut rb = ReplayBuffer::new(3, 1, 1);
        let mut t = Transitions::new(1, 1);
        for i in 0..5 {
            t.push(&[i as f32], &[0.0], &[0.0], false);
        }
        rb.store(&t);
        let mut kept = rb.data.obs.clone();
        kept.sort_by(f32::total_cmp);
        assert_eq!(kept, vec![2.0, 3.0, 4.0]);
    }
}
