//! Demonstrations: the expert with the noise injection of thesis 4.1.1, split into pick episodes
//! and place episodes of exactly `horizon` steps (600), written in the `pnp-demos` format.
//!
//! The expert is deterministic, so noise makes its occupancy cover the states around its path:
//! perturbed initial conditions, observation noise, and bounded action jitter that grows with the
//! distance from the grip and place points (less noise where precision matters, which also tells
//! the discriminator which points matter), plus a varied dwell at the pick-to-place transition.
//! After finishing its phase the expert holds still until the horizon.

use crate::CellError;
use crate::config::{EpisodeMode, WorkcellConfig};
use crate::expert::{Expert, ExpertConfig, Waypoint};
use crate::task::{ACT_DIM, EpisodeStart, PnpEnv, ResetOptions, StepInfo};
use pnp_common::dataset::{DatasetError, DemoDataset, DemoMeta, DemoPhase, Episode, Outcome};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// The noise injected into demonstrations (thesis 4.1.1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DemoNoise {
    /// Start position offset, uniform in +-this per axis.
    pub start_offset_m: f64,
    /// Gaussian noise on the recorded observation's positions and errors.
    pub obs_sigma_m: f64,
    /// Largest action jitter (normalised units) far from the grip and place points.
    pub action_jitter: f64,
    /// The jitter ramps from zero at the grip/place point to full at this distance.
    pub jitter_ramp_m: f64,
    /// Extra dwell after closing, uniform in [0, this] (the pick-to-place transition).
    pub transition_dwell_s: f64,
}

impl Default for DemoNoise {
    fn default() -> Self {
        Self { start_offset_m: 0.05, obs_sigma_m: 0.001, action_jitter: 0.01, jitter_ramp_m: 0.3, transition_dwell_s: 0.8 }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    #[error(transparent)]
    Cell(#[from] CellError),
    #[error(transparent)]
    Dataset(#[from] DatasetError),
}

/// Records `episodes` demonstrations of `phase`, episode i seeded with `seed + i`.
pub fn record(
    cfg: WorkcellConfig,
    phase: DemoPhase,
    episodes: u64,
    seed: u64,
    noise: &DemoNoise,
    mut progress: impl FnMut(u64),
) -> Result<DemoDataset, DemoError> {
    let mut rec = DemoRecorder::new(cfg, phase, noise.clone())?;
    let mut data = DemoDataset::new(rec.meta(seed))?;
    data.reserve(episodes as usize);
    for e in 0..episodes {
        let ep = rec.record_episode(seed.wrapping_add(e))?;
        data.push_episode(ep.as_episode())?;
        progress(e + 1);
    }
    Ok(data)
}

/// One recorded demonstration: `horizon + 1` observations (the noisy ones the dataset keeps),
/// `horizon` actions, rewards and step infos, `horizon + 1` stage flags.
#[derive(Debug, Clone)]
pub struct DemoEpisode {
    pub seed: u64,
    pub obs: Vec<f32>,
    pub acts: Vec<f32>,
    pub rewards: Vec<f32>,
    pub stage: Vec<u8>,
    pub infos: Vec<StepInfo>,
    pub outcome: Outcome,
}

impl DemoEpisode {
    pub fn as_episode(&self) -> Episode<'_> {
        Episode { seed: self.seed, obs: &self.obs, acts: &self.acts, rewards: &self.rewards, stage: &self.stage, terminated: false, outcome: self.outcome }
    }
}

/// Records demonstrations one episode at a time (what an actor in expert mode does).
pub struct DemoRecorder {
    cfg: WorkcellConfig,
    phase: DemoPhase,
    noise: DemoNoise,
    env: PnpEnv,
    expert: Expert,
    noisy: Vec<bool>,
}

impl DemoRecorder {
    pub fn new(mut cfg: WorkcellConfig, phase: DemoPhase, noise: DemoNoise) -> Result<Self, DemoError> {
        cfg.task.episode_mode = EpisodeMode::FixedHorizon;
        let env = PnpEnv::new(cfg.clone())?;
        let noisy = env
            .obs_layout()
            .features
            .iter()
            .map(|f| matches!(f.as_str(), "ee_x" | "ee_y" | "ee_z" | "e_pick" | "e_place"))
            .collect();
        Ok(Self { cfg, phase, noise, env, expert: Expert::new(ExpertConfig::default()), noisy })
    }

    pub fn horizon(&self) -> usize {
        self.cfg.timing.horizon_steps as usize
    }

    pub fn obs_dim(&self) -> usize {
        self.env.obs_dim()
    }

    /// The dataset header for episodes recorded from `seed` on.
    pub fn meta(&self, seed: u64) -> DemoMeta {
        DemoMeta {
            phase: self.phase,
            scenario: self.cfg.scenario.clone(),
            layout: self.env.obs_layout().clone(),
            act_dim: ACT_DIM,
            horizon: self.horizon(),
            seed,
            created_by: format!("pnp demos {}", env!("CARGO_PKG_VERSION")),
            scenario_config: serde_json::to_value(&self.cfg).expect("config serialises"),
            extra: [("noise".to_string(), serde_json::to_string(&self.noise).expect("noise serialises"))].into_iter().collect(),
        }
    }

    /// Records the episode seeded `ep_seed`.
    pub fn record_episode(&mut self, ep_seed: u64) -> Result<DemoEpisode, DemoError> {
        let (horizon, d, phase) = (self.horizon(), self.obs_dim(), self.phase);
        let noise = &self.noise;
        let (env, expert) = (&mut self.env, &mut self.expert);
        let mut obs = vec![0f32; (horizon + 1) * d];
        let mut acts = vec![0f32; horizon * ACT_DIM];
        let mut rewards = vec![0f32; horizon];
        let mut stage = vec![0u8; horizon + 1];
        let mut infos = Vec::with_capacity(horizon);
        let gauss = Normal::new(0.0, noise.obs_sigma_m.max(0.0)).expect("finite sigma");
        // A separate stream for the noise, so the cell's randomisation is that of `ep_seed`.
        let mut rng = ChaCha8Rng::seed_from_u64(ep_seed ^ 0x5eed_de05);
        let so = noise.start_offset_m;
        let start_offset = [sym(&mut rng, so), sym(&mut rng, so), sym(&mut rng, so)];
        let start = match phase {
            DemoPhase::Pick => EpisodeStart::Home,
            DemoPhase::Place => EpisodeStart::Holding,
        };
        env.reset(ep_seed, ResetOptions { start, active: None, start_offset_m: start_offset })?;
        expert.extra_close_dwell_s = if noise.transition_dwell_s > 0.0 { rng.random_range(0.0..noise.transition_dwell_s) } else { 0.0 };
        expert.reset(env);
        env.observe(&mut obs[..d]);
        stage[0] = env.info().stage;
        let mut hold: Option<[f32; ACT_DIM]> = None;
        for t in 0..horizon {
            let mut a = expert.act(env);
            // The pick phase ends above the pick: from then on the expert holds still.
            if phase == DemoPhase::Pick && !expert.state().in_pick_phase() || expert.state() == Waypoint::Done {
                a = *hold.get_or_insert(a);
            } else {
                let (pick, place) = env.targets();
                let ee = env.cell().flange_pose().translation.vector;
                let dist = (ee - pick).norm().min((ee - place).norm());
                let amp = noise.action_jitter * (dist / noise.jitter_ramp_m).clamp(0.0, 1.0);
                for x in a.iter_mut().take(3) {
                    *x = (*x + sym(&mut rng, amp) as f32).clamp(-1.0, 1.0);
                }
            }
            acts[t * ACT_DIM..(t + 1) * ACT_DIM].copy_from_slice(&a);
            let out = env.step(&a, &mut obs[(t + 1) * d..(t + 2) * d])?;
            rewards[t] = out.reward as f32;
            stage[t + 1] = out.info.stage;
            infos.push(out.info);
        }
        if noise.obs_sigma_m > 0.0 {
            for (i, o) in obs.iter_mut().enumerate() {
                if self.noisy[i % d] {
                    *o += gauss.sample(&mut rng) as f32;
                }
            }
        }
        let info = env.info();
        let outcome = Outcome { picked: info.picked, placed: info.placed, seated: info.seated == Some(true) };
        Ok(DemoEpisode { seed: ep_seed, obs, acts, rewards, stage, infos, outcome })
    }
}

/// Uniform in [-a, a] (zero when a is not positive).
fn sym(rng: &mut impl Rng, a: f64) -> f64 {
    if a > 0.0 { rng.random_range(-a..=a) } else { 0.0 }
}
