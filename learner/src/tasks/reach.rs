//! A small continuous reaching task with a known optimal controller.
//!
//! A point moves in the plane toward a target. Observation (4 values): `[x, y, dx, dy]`, the
//! point's position and the error `target - position` (the same kind of error feature as the
//! thesis's `e_pick`). Action (2 values): a velocity command, limited to the unit disc (a speed
//! limit, the same in every direction); the point moves by `gain * max_step_m * a` per step,
//! plus an optional constant `drift_m` (the "changed dynamics" of the transfer benchmark). Reward: the negative distance to the target after the
//! move, in metres. Episodes last `horizon` steps (truncated, never terminated), so the best a
//! policy can do is go straight to the target and stay there. Success: final distance under
//! `success_radius_m`.

use rand::Rng;

use std::convert::Infallible;

use pnp_common::env::{Env, EpisodeEnd, Step};
use pnp_common::rng::LearnerRng;

/// Scales `a` back onto the unit disc when it lies outside.
pub fn clip_to_disc(a: [f32; 2]) -> [f32; 2] {
    let n = (a[0] * a[0] + a[1] * a[1]).sqrt();
    if n > 1.0 { [a[0] / n, a[1] / n] } else { a }
}

#[derive(Debug, Clone, PartialEq)]
pub struct ReachConfig {
    /// Half-width of the square the start and target are drawn from, metres.
    pub arena_half_m: f32,
    /// Largest move per step at `gain = 1`, metres.
    pub max_step_m: f32,
    /// Multiplies every commanded move (1 in the nominal task).
    pub gain: f32,
    /// Added to every move, metres per step (zero in the nominal task).
    pub drift_m: [f32; 2],
    pub horizon: usize,
    pub success_radius_m: f32,
}

impl Default for ReachConfig {
    fn default() -> Self {
        Self { arena_half_m: 1.0, max_step_m: 0.1, gain: 1.0, drift_m: [0.0, 0.0], horizon: 40, success_radius_m: 0.05 }
    }
}

#[derive(Debug, Clone)]
pub struct Reach {
    pub cfg: ReachConfig,
    pos: [f32; 2],
    target: [f32; 2],
    t: usize,
}

impl Reach {
    pub fn new(cfg: ReachConfig) -> Self {
        Self { cfg, pos: [0.0; 2], target: [0.0; 2], t: 0 }
    }

    pub fn observe(pos: [f32; 2], target: [f32; 2]) -> Vec<f32> {
        vec![pos[0], pos[1], target[0] - pos[0], target[1] - pos[1]]
    }

    /// The true reward of being in the state with observation `obs`: minus the distance, metres.
    pub fn true_reward(obs: &[f32]) -> f32 {
        -(obs[2] * obs[2] + obs[3] * obs[3]).sqrt()
    }

    /// The optimal controller for this task's dynamics: the move that lands closest to the
    /// target, i.e. full speed straight at it (drift compensated), a deadbeat step when closer
    /// than one move. Every step's distance is then as small as any policy can make it, so the
    /// sum of rewards is maximal.
    pub fn expert_action(&self, obs: &[f32]) -> Vec<f32> {
        let step = self.cfg.max_step_m * self.cfg.gain;
        let v = [(obs[2] - self.cfg.drift_m[0]) / step, (obs[3] - self.cfg.drift_m[1]) / step];
        clip_to_disc([v[0], v[1]]).to_vec()
    }

    /// A random state's observation (start and target uniform in the arena): for held-out
    /// reward-correlation checks.
    pub fn random_obs(&self, rng: &mut LearnerRng) -> Vec<f32> {
        let h = self.cfg.arena_half_m;
        let pos = [rng.0.random_range(-h..h), rng.0.random_range(-h..h)];
        let target = [rng.0.random_range(-h..h), rng.0.random_range(-h..h)];
        Self::observe(pos, target)
    }

    fn distance(&self) -> f32 {
        ((self.target[0] - self.pos[0]).powi(2) + (self.target[1] - self.pos[1]).powi(2)).sqrt()
    }
}

impl Env for Reach {
    type Info = ();
    type Error = Infallible;

    fn obs_dim(&self) -> usize {
        4
    }

    fn act_dim(&self) -> usize {
        2
    }

    /// Start and target uniform in the arena, drawn from the episode's own seed.
    fn reset(&mut self, seed: u64, obs: &mut [f32]) -> Result<(), Infallible> {
        let mut rng = LearnerRng::seed_from_u64(seed);
        let h = self.cfg.arena_half_m;
        self.pos = [rng.0.random_range(-h..h), rng.0.random_range(-h..h)];
        self.target = [rng.0.random_range(-h..h), rng.0.random_range(-h..h)];
        self.t = 0;
        obs.copy_from_slice(&Self::observe(self.pos, self.target));
        Ok(())
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step<()>, Infallible> {
        let s = self.cfg.max_step_m * self.cfg.gain;
        let a = clip_to_disc([action[0], action[1]]);
        for i in 0..2 {
            let a = a[i];
            let h = self.cfg.arena_half_m * 1.5;
            self.pos[i] = (self.pos[i] + s * a + self.cfg.drift_m[i]).clamp(-h, h);
        }
        self.t += 1;
        let dist = self.distance();
        obs.copy_from_slice(&Self::observe(self.pos, self.target));
        let end = if self.t >= self.cfg.horizon { EpisodeEnd::Truncated } else { EpisodeEnd::Continues };
        Ok(Step { reward: -dist, end, success: dist < self.cfg.success_radius_m, info: () })
    }
}

/// The PPO settings the reaching tests and benchmarks use: small nets, 8 envs x 256 steps.
pub fn ppo_config() -> crate::PpoConfig {
    crate::PpoConfig {
        learning_rate: crate::Schedule::Constant(1e-3),
        num_steps: 256,
        num_envs: 8,
        num_minibatches: 8,
        update_epochs: 10,
        gamma: 0.95,
        gae_lambda: 0.95,
        net: crate::NetConfig { pi_hidden: vec![64, 64], vf_hidden: vec![64, 64], log_std_init: -0.5, ..Default::default() },
        ..crate::PpoConfig::default()
    }
}
