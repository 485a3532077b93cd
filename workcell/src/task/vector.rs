//! The workcell as the shared environment interface (`pnp_common::env::Env`), so that the
//! actors, the Python vector env and the serial loop step it through the one auto-reset and seed
//! scheme (`pnp_common::env::VecEnv`).

use pnp_common::env::{Env, Step};

use super::env::{ACT_DIM, EpisodeStart, PnpEnv, ResetOptions, StepInfo};
use crate::CellError;
use crate::config::WorkcellConfig;

/// One workcell and the start its episodes take.
pub struct WorkcellEnv {
    pub env: PnpEnv,
    pub start: EpisodeStart,
}

impl WorkcellEnv {
    pub fn new(cfg: WorkcellConfig, start: EpisodeStart) -> Result<Self, CellError> {
        Ok(Self { env: PnpEnv::new(cfg)?, start })
    }
}

impl Env for WorkcellEnv {
    type Info = StepInfo;
    type Error = CellError;

    fn obs_dim(&self) -> usize {
        self.env.obs_dim()
    }

    fn act_dim(&self) -> usize {
        ACT_DIM
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) -> Result<(), CellError> {
        self.env.reset(seed, ResetOptions { start: self.start, ..Default::default() })?;
        self.env.observe(obs);
        Ok(())
    }

    /// Success is the whole task's: the pallet seated.
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step<StepInfo>, CellError> {
        let out = self.env.step(action, obs)?;
        Ok(Step { reward: out.reward as f32, end: out.end(), success: out.info.seated == Some(true), info: out.info })
    }
}

/// K workcells stepped together.
pub type VecEnv = pnp_common::env::VecEnv<WorkcellEnv>;

/// `k` workcells of `cfg` whose episodes start at `start`, lane j's n-th seeded
/// `pnp_common::env::training_seed(first_seed, j, n)`.
pub fn vec_env(cfg: &WorkcellConfig, k: usize, start: EpisodeStart, first_seed: u64) -> Result<VecEnv, CellError> {
    if k == 0 {
        return Err(CellError::BadReset("a vector of workcells needs at least one".into()));
    }
    let envs = (0..k).map(|_| WorkcellEnv::new(cfg.clone(), start)).collect::<Result<Vec<_>, _>>()?;
    VecEnv::new(envs, first_seed)
}
