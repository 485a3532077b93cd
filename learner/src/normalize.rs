//! Running observation and reward normalization in the manner of Stable-Baselines3's
//! `VecNormalize` (both off by default: the thesis found observation normalization hurt).

use serde::{Deserialize, Serialize};

/// Running mean and population variance over vectors of fixed length (Stable-Baselines3's
/// `RunningMeanStd`, starting with count 1e-4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunningMeanStd {
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    pub count: f64,
}

impl RunningMeanStd {
    pub fn new(dim: usize) -> Self {
        Self { mean: vec![0.0; dim], var: vec![1.0; dim], count: 1e-4 }
    }

    /// Folds in a batch of rows. shape: `rows [n * dim]`.
    pub fn update(&mut self, rows: &[f32]) {
        let dim = self.mean.len();
        let n = rows.len() / dim;
        if n == 0 {
            return;
        }
        let mut batch_mean = vec![0f64; dim];
        for r in rows.chunks(dim) {
            for (m, &x) in batch_mean.iter_mut().zip(r) {
                *m += x as f64 / n as f64;
            }
        }
        let mut batch_var = vec![0f64; dim];
        for r in rows.chunks(dim) {
            for ((v, &x), m) in batch_var.iter_mut().zip(r).zip(&batch_mean) {
                *v += (x as f64 - m).powi(2) / n as f64;
            }
        }
        let batch_count = n as f64;
        let tot = self.count + batch_count;
        for i in 0..dim {
            let delta = batch_mean[i] - self.mean[i];
            let m2 = self.var[i] * self.count + batch_var[i] * batch_count + delta * delta * self.count * batch_count / tot;
            self.mean[i] += delta * batch_count / tot;
            self.var[i] = m2 / tot;
        }
        self.count = tot;
    }
}

/// `clip((x - mean) / sqrt(var + 1e-8), -10, 10)` per feature.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObsNormalizer {
    pub rms: RunningMeanStd,
    pub clip_obs: f64,
}

impl ObsNormalizer {
    pub fn new(dim: usize) -> Self {
        Self { rms: RunningMeanStd::new(dim), clip_obs: 10.0 }
    }

    pub fn normalize(&self, obs: &mut [f32]) {
        let dim = self.rms.mean.len();
        for row in obs.chunks_mut(dim) {
            for (i, x) in row.iter_mut().enumerate() {
                let z = (*x as f64 - self.rms.mean[i]) / (self.rms.var[i] + 1e-8).sqrt();
                *x = z.clamp(-self.clip_obs, self.clip_obs) as f32;
            }
        }
    }
}

/// Scales rewards by the running std of the discounted return, one return per env, reset at
/// every episode end; clipped to [-10, 10].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RewardNormalizer {
    pub rms: RunningMeanStd,
    /// The discounted return so far, per env.
    pub returns: Vec<f64>,
    pub gamma: f64,
    pub clip_reward: f64,
}

impl RewardNormalizer {
    pub fn new(num_envs: usize, gamma: f64) -> Self {
        Self { rms: RunningMeanStd::new(1), returns: vec![0.0; num_envs], gamma, clip_reward: 10.0 }
    }

    /// Normalizes one step's rewards (shape `[num_envs]`) in place, updating the statistics.
    pub fn step(&mut self, rewards: &mut [f32], dones: &[bool]) {
        for (ret, &r) in self.returns.iter_mut().zip(rewards.iter()) {
            *ret = *ret * self.gamma + r as f64;
        }
        let rets: Vec<f32> = self.returns.iter().map(|&r| r as f32).collect();
        self.rms.update(&rets);
        let std = (self.rms.var[0] + 1e-8).sqrt();
        for r in rewards.iter_mut() {
            *r = ((*r as f64) / std).clamp(-self.clip_reward, self.clip_reward) as f32;
        }
        for (ret, &d) in self.returns.iter_mut().zip(dones) {
            if d {
                *ret = 0.0;
            }
        }
    }
}
