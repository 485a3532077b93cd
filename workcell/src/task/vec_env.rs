//! K workcells stepped together, gymnasium `VectorEnv` style with same-step autoreset: when an
//! environment finishes, its final observation is kept in `final_obs` and the returned
//! observation is the first of its next episode. Seeds of successive episodes of environment i
//! are `base_seed + i + K * episode_index`, so the stream is reproducible for a given K.

use super::env::{ACT_DIM, PnpEnv, ResetOptions, StepInfo};
use crate::CellError;
use crate::config::WorkcellConfig;

pub struct VecEnv {
    envs: Vec<PnpEnv>,
    base_seed: u64,
    episodes_started: Vec<u64>,
    obs_dim: usize,
    /// shape: [K, obs_dim]; valid where `done[i]`.
    pub final_obs: Vec<f32>,
    /// shape: [K]
    pub done: Vec<bool>,
    pub infos: Vec<StepInfo>,
}

impl VecEnv {
    pub fn new(cfg: &WorkcellConfig, k: usize, base_seed: u64) -> Result<Self, CellError> {
        if k == 0 {
            return Err(CellError::BadReset("a vector of workcells needs at least one".into()));
        }
        let envs = (0..k).map(|_| PnpEnv::new(cfg.clone())).collect::<Result<Vec<_>, _>>()?;
        let obs_dim = envs[0].obs_dim();
        Ok(Self {
            envs,
            base_seed,
            episodes_started: vec![0; k],
            obs_dim,
            final_obs: vec![0.0; k * obs_dim],
            done: vec![false; k],
            infos: vec![StepInfo::default(); k],
        })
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
    pub fn envs(&self) -> &[PnpEnv] {
        &self.envs
    }

    /// Sets the seed of the episodes the next [`VecEnv::reset`] starts (as gymnasium's
    /// `reset(seed=...)`): environment i then runs `base_seed + i + K * episode_index`.
    pub fn reseed(&mut self, base_seed: u64) {
        self.base_seed = base_seed;
    }

    fn next_seed(&mut self, i: usize) -> u64 {
        let k = self.envs.len() as u64;
        let s = self.base_seed + i as u64 + k * self.episodes_started[i];
        self.episodes_started[i] += 1;
        s
    }

    /// Resets every environment; `obs` has shape [K, obs_dim].
    pub fn reset(&mut self, obs: &mut [f32]) -> Result<(), CellError> {
        self.episodes_started.iter_mut().for_each(|e| *e = 0);
        for i in 0..self.envs.len() {
            let seed = self.next_seed(i);
            self.envs[i].reset(seed, ResetOptions::default())?;
            self.envs[i].observe(&mut obs[i * self.obs_dim..(i + 1) * self.obs_dim]);
        }
        Ok(())
    }

    /// Steps all environments. `actions`: [K, 5]; writes `obs` [K, obs_dim], `rewards` [K],
    /// `terminated` [K], `truncated` [K].
    pub fn step(
        &mut self,
        actions: &[f32],
        obs: &mut [f32],
        rewards: &mut [f32],
        terminated: &mut [bool],
        truncated: &mut [bool],
    ) -> Result<(), CellError> {
        let d = self.obs_dim;
        for i in 0..self.envs.len() {
            let o = &mut obs[i * d..(i + 1) * d];
            let out = self.envs[i].step(&actions[i * ACT_DIM..(i + 1) * ACT_DIM], o)?;
            rewards[i] = out.reward as f32;
            terminated[i] = out.terminated;
            truncated[i] = out.truncated;
            self.infos[i] = out.info;
            self.done[i] = out.terminated || out.truncated;
            if self.done[i] {
                self.final_obs[i * d..(i + 1) * d].copy_from_slice(o);
                let seed = self.next_seed(i);
                self.envs[i].reset(seed, ResetOptions::default())?;
                self.envs[i].observe(o);
            }
        }
        Ok(())
    }
}
