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
use rand_distr::{Distribution, Normal, StandardNormal};
use serde::{Deserialize, Serialize};

/// The noise injected into demonstrations (thesis 4.1.1), in every action dimension, so that
/// the demonstrator is stochastic as AIRL assumes and its occupancy covers the states around its
/// path (what behaviour cloning needs to recover from its own small errors).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DemoNoise {
    /// Start position offset, uniform in +-this per axis.
    pub start_offset_m: f64,
    /// Gaussian noise on the recorded observation's positions and errors.
    pub obs_sigma_m: f64,
    /// Standard deviation (normalised units) of the action noise on x, y, z and phi far from the
    /// grip and place points.
    pub action_sigma: [f64; 4],
    /// Step-to-step correlation of the action noise, in [0, 1). Default 0: with correlated noise
    /// the state (moved by past noise) predicts the next noise, and a clone of the actions would
    /// learn to keep drifting.
    pub action_correlation: f64,
    /// The noise ramps from `near_fraction` of its size at the grip/place point to full at this
    /// distance (less noise where precision matters, which also tells the discriminator which
    /// points matter).
    pub jitter_ramp_m: f64,
    pub near_fraction: f64,
    /// Each change of the grip command takes effect up to this many steps late (uniform): noise
    /// on the grip's timing.
    pub grip_delay_steps: u32,
    /// The expert's intermediate waypoints (above and approaching the pick, approaching and
    /// above the place) moved per episode, uniform in +-this per axis (m): paths that arrive off
    /// the exact line and are corrected on the way to the grip and place points, which the
    /// expert never moves. Unlike correlated action noise this adds no bias to what the actions
    /// say: each recorded action is what this (stochastic) demonstrator does in that state.
    pub via_offset_m: [f64; 3],
    /// Extra dwell after closing, uniform in [0, this] (the pick-to-place transition).
    pub transition_dwell_s: f64,
    /// Residual mode only: the recorded grip correction is N(0, grip_sigma^2). The cell ignores
    /// it (the grip is the expert's); it gives the recorded g the spread a policy's g has, so
    /// that AIRL's -log pi does not tell demonstrations from rollouts by a dimension that does
    /// nothing. 0: the recorded g is exactly 0.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub grip_sigma: f64,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl DemoNoise {
    /// These settings with those a run spec sets (`demos.noise`).
    pub fn with(mut self, spec: &pnp_common::runspec::DemoNoiseSpec) -> Self {
        if let Some(s) = spec.action_sigma {
            self.action_sigma = s;
        }
        if let Some(f) = spec.near_fraction {
            self.near_fraction = f;
        }
        if let Some(g) = spec.grip_sigma {
            self.grip_sigma = g;
        }
        self
    }
}

impl Default for DemoNoise {
    fn default() -> Self {
        Self {
            start_offset_m: 0.05,
            obs_sigma_m: 0.001,
            action_sigma: [0.02, 0.01, 0.02, 0.02],
            action_correlation: 0.0,
            jitter_ramp_m: 0.3,
            near_fraction: 0.1,
            grip_delay_steps: 3,
            via_offset_m: [0.015, 0.015, 0.01],
            transition_dwell_s: 0.8,
            grip_sigma: 0.0,
        }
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
        let ep = rec.record_episode(pnp_common::env::episode_seed(seed, e))?;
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
    /// Per feature: the observation noise's scale (0 where no noise is added; 1 / scale in a
    /// scaled layout, so the noise is `obs_sigma_m` in metres).
    noisy: Vec<f64>,
}

impl DemoRecorder {
    pub fn new(mut cfg: WorkcellConfig, phase: DemoPhase, noise: DemoNoise) -> Result<Self, DemoError> {
        cfg.task.episode_mode = EpisodeMode::FixedHorizon;
        let env = PnpEnv::new(cfg.clone())?;
        let features = crate::task::obs::features(&cfg.task.obs_layout).expect("validated layout");
        let noisy = features
            .list
            .iter()
            .map(|&f| {
                use crate::task::obs::Feature::{EPick, EPlace, EeX, EeY, EeZ};
                let scale = if features.scaled { f.affine().1 } else { 1.0 };
                if matches!(f, EeX | EeY | EeZ | EPick | EPlace) { 1.0 / scale } else { 0.0 }
            })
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
        let v = noise.via_offset_m;
        let mut via = || [sym(&mut rng, v[0]), sym(&mut rng, v[1]), sym(&mut rng, v[2])];
        // High above the pick the path may wander more: three times the offset in xy.
        let mut above_pick = via();
        above_pick[0] *= 3.0;
        above_pick[1] *= 3.0;
        expert.via_offsets = crate::expert::ViaOffsets { above_pick, approach_pick: via(), approach_place: via(), above_place: via() };
        // Residual mode: the demonstrator is the environment's own expert plus the action noise,
        // so the recorded action is the noise alone. This expert then only tracks the phase (for
        // the pick demonstrations' hold), unperturbed, so that it stays in step with the base.
        let residual = env.base_plan().is_some();
        if residual {
            expert.via_offsets = Default::default();
            expert.extra_close_dwell_s = 0.0;
        }
        expert.reset(env);
        env.observe(&mut obs[..d]);
        stage[0] = env.info().stage;
        let mut hold: Option<[f32; ACT_DIM]> = None;
        let mut ar = [0f64; 4];
        let rho = noise.action_correlation.clamp(0.0, 0.999);
        let innovation = (1.0 - rho * rho).sqrt();
        // The grip command in effect, and the steps left before a pending change takes effect.
        let mut grip_applied: Option<f32> = None;
        let mut grip_wait = 0u32;
        for t in 0..horizon {
            let mut a = expert.act(env);
            if residual {
                a = [0.0; ACT_DIM];
            }
            for (n, s) in ar.iter_mut().zip(noise.action_sigma) {
                let e: f64 = StandardNormal.sample(&mut rng);
                *n = rho * *n + innovation * s * e;
            }
            // The pick phase ends above the pick: from then on the expert holds still. In
            // residual mode the base expert goes on and the demonstrator is its noise, on
            // every step, as a policy's is.
            if !residual && (phase == DemoPhase::Pick && !expert.state().in_pick_phase() || expert.state() == Waypoint::Done) {
                a = *hold.get_or_insert(a);
            } else {
                let (pick, place) = env.targets();
                let ee = env.cell().flange_pose().translation.vector;
                let dist = (ee - pick).norm().min((ee - place).norm());
                let f = noise.near_fraction + (1.0 - noise.near_fraction) * (dist / noise.jitter_ramp_m).clamp(0.0, 1.0);
                for (x, n) in a.iter_mut().zip(ar) {
                    *x = (*x + (f * n) as f32).clamp(-1.0, 1.0);
                }
                let g = a[4];
                match grip_applied {
                    Some(prev) if prev != g => {
                        if grip_wait == 0 && noise.grip_delay_steps > 0 {
                            grip_wait = rng.random_range(0..=noise.grip_delay_steps) + 1;
                        }
                        grip_wait = grip_wait.saturating_sub(1);
                        if grip_wait == 0 {
                            grip_applied = Some(g);
                        } else {
                            a[4] = prev;
                        }
                    }
                    _ => {
                        grip_applied = Some(g);
                        grip_wait = 0;
                    }
                }
            }
            if residual && noise.grip_sigma > 0.0 {
                let e: f64 = StandardNormal.sample(&mut rng);
                a[4] = (noise.grip_sigma * e).clamp(-1.0, 1.0) as f32;
            }
            acts[t * ACT_DIM..(t + 1) * ACT_DIM].copy_from_slice(&a);
            let out = env.step(&a, &mut obs[(t + 1) * d..(t + 2) * d])?;
            rewards[t] = out.reward as f32;
            stage[t + 1] = out.info.stage;
            infos.push(out.info);
        }
        if noise.obs_sigma_m > 0.0 {
            for (i, o) in obs.iter_mut().enumerate() {
                let k = self.noisy[i % d];
                if k != 0.0 {
                    *o += (k * gauss.sample(&mut rng)) as f32;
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
