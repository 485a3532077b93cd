//! Gymnasium's `Pendulum-v1`, transcribed (checked against gymnasium step by step in
//! `learner/parity/pendulum_dynamics.py`, test `pendulum_matches_gymnasium`).
//!
//! State: angle theta (rad, 0 upright) and angular velocity (rad/s). Observation:
//! `[cos theta, sin theta, theta_dot]`. Action: torque, the policy's [-1, 1] scaled to
//! [-2, 2] N m. Reward: -(angle_normalize(theta)^2 + 0.1 theta_dot^2 + 0.001 u^2). 200 steps,
//! truncated; never terminated.

use rand::Rng;

use std::convert::Infallible;

use pnp_common::env::{Env, EpisodeEnd, Step};
use pnp_common::rng::LearnerRng;

pub const MAX_SPEED: f64 = 8.0;
pub const MAX_TORQUE: f64 = 2.0;
pub const DT: f64 = 0.05;
pub const G: f64 = 10.0;
pub const M: f64 = 1.0;
pub const L: f64 = 1.0;
pub const HORIZON: usize = 200;

#[derive(Debug, Clone, Default)]
pub struct Pendulum {
    /// rad (float64, as gymnasium keeps it)
    pub theta: f64,
    /// rad/s
    pub theta_dot: f64,
    /// Steps taken in the episode.
    pub t: usize,
}

fn angle_normalize(x: f64) -> f64 {
    let pi = std::f64::consts::PI;
    (x + pi).rem_euclid(2.0 * pi) - pi
}

impl Pendulum {
    pub fn observe(&self) -> Vec<f32> {
        vec![self.theta.cos() as f32, self.theta.sin() as f32, self.theta_dot as f32]
    }

    /// One step with torque `u` in N m (clipped to +-2): gymnasium's semi-implicit Euler.
    /// Returns the reward of the step.
    pub fn step_torque(&mut self, u: f32) -> f64 {
        let u = u as f64;
        let u = u.clamp(-MAX_TORQUE, MAX_TORQUE);
        let (th, thdot) = (self.theta, self.theta_dot);
        let cost = angle_normalize(th).powi(2) + 0.1 * thdot * thdot + 0.001 * u * u;
        let mut newthdot = thdot + (3.0 * G / (2.0 * L) * th.sin() + 3.0 / (M * L * L) * u) * DT;
        newthdot = newthdot.clamp(-MAX_SPEED, MAX_SPEED);
        self.theta = th + newthdot * DT;
        self.theta_dot = newthdot;
        -cost
    }
}

impl Env for Pendulum {
    type Info = ();
    type Error = Infallible;

    fn obs_dim(&self) -> usize {
        3
    }

    fn act_dim(&self) -> usize {
        1
    }

    /// Gymnasium's start, uniform angle and speed, drawn from the episode's own seed.
    fn reset(&mut self, seed: u64, obs: &mut [f32]) -> Result<(), Infallible> {
        let mut rng = LearnerRng::seed_from_u64(seed);
        let pi = std::f64::consts::PI;
        self.theta = rng.0.random_range(-pi..pi);
        self.theta_dot = rng.0.random_range(-1.0..1.0);
        self.t = 0;
        obs.copy_from_slice(&self.observe());
        Ok(())
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step<()>, Infallible> {
        let reward = self.step_torque(action[0].clamp(-1.0, 1.0) * MAX_TORQUE as f32) as f32;
        self.t += 1;
        obs.copy_from_slice(&self.observe());
        let end = if self.t >= HORIZON { EpisodeEnd::Truncated } else { EpisodeEnd::Continues };
        Ok(Step { reward, end, success: false, info: () })
    }
}

/// The PPO settings of the Pendulum learning-speed comparison (rl-baselines3-zoo's Pendulum-v1
/// settings without gSDE): 4 envs x 1024 steps, minibatch 64, 10 epochs, gamma 0.9, lr 1e-3,
/// `[64, 64]` tanh.
pub fn ppo_config() -> crate::PpoConfig {
    crate::PpoConfig {
        learning_rate: crate::Schedule::Constant(1e-3),
        num_steps: 1024,
        num_envs: 4,
        num_minibatches: 64,
        update_epochs: 10,
        gamma: 0.9,
        gae_lambda: 0.95,
        clip_coef: 0.2,
        net: crate::NetConfig { pi_hidden: vec![64, 64], vf_hidden: vec![64, 64], ..Default::default() },
        ..crate::PpoConfig::default()
    }
}
