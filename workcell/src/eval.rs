//! Evaluation: N episodes of a policy under seeded randomisation, with success rates and 95%
//! Wilson score intervals (with 1000 episodes about +-3 points at 70%, WORKCELL.md).

use crate::CellError;
use crate::config::{EpisodeMode, WorkcellConfig};
use crate::expert::{Expert, ExpertConfig};
use crate::task::{EpisodeStart, PnpEnv, ResetOptions, StepInfo};
use serde::Serialize;

/// A 95% Wilson score interval for `k` successes in `n` trials.
pub fn wilson_95(k: u64, n: u64) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let z = 1.959_963_984_540_054_f64;
    let (n, p) = (n as f64, k as f64 / n as f64);
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// The summary `pnp eval --json` prints.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct EvalReport {
    pub policy: String,
    pub scenario: String,
    pub seed: u64,
    pub episodes: u64,
    pub pick: f64,
    pub place: f64,
    pub seated: f64,
    pub pick_ci: [f64; 2],
    pub place_ci: [f64; 2],
    pub seated_ci: [f64; 2],
    /// Mean steps per episode (an episode ends when the seat has been checked, or at the horizon).
    pub mean_steps: f64,
    /// Mean steps of the episodes that seated their pallet.
    pub mean_steps_seated: Option<f64>,
    pub safety_violations_per_episode: f64,
    pub grip_failures_per_episode: f64,
    /// Mean jerk of the flange path over every step of every episode (m/s^3,
    /// `task::filter::jerk`): how smooth the arm moved. `None` where the episodes' paths were
    /// not recorded.
    pub mean_jerk_m_s3: Option<f64>,
    pub env_steps: u64,
    pub wall_s: f64,
}

/// How one episode ended.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct EpisodeOutcome {
    pub picked: bool,
    pub placed: bool,
    pub seated: bool,
    pub steps: u32,
}

/// Counts outcomes over episodes.
#[derive(Debug, Default, Clone)]
pub struct Tally {
    pub episodes: u64,
    pub picked: u64,
    pub placed: u64,
    pub seated: u64,
    pub steps: u64,
    pub steps_seated: u64,
    pub safety: u64,
    pub grip_failures: u64,
    pub jerk_sum_m_s3: f64,
    pub jerk_terms: u64,
    /// Each episode's outcome, in order (episode i ran with the evaluation's seed + i).
    pub outcomes: Vec<EpisodeOutcome>,
}

impl Tally {
    pub fn add(&mut self, info: &StepInfo) {
        self.episodes += 1;
        self.picked += info.picked as u64;
        self.placed += info.placed as u64;
        let seated = info.seated == Some(true);
        self.seated += seated as u64;
        self.steps += info.episode_steps as u64;
        if seated {
            self.steps_seated += info.episode_steps as u64;
        }
        self.safety += info.safety_violations as u64;
        self.grip_failures += info.grip_failures as u64;
        self.jerk_sum_m_s3 += info.jerk_sum_m_s3;
        self.jerk_terms += info.jerk_terms as u64;
        self.outcomes.push(EpisodeOutcome { picked: info.picked, placed: info.placed, seated, steps: info.episode_steps as u32 });
    }

    pub fn report(&self, policy: &str, scenario: &str, seed: u64, wall_s: f64) -> EvalReport {
        let n = self.episodes.max(1) as f64;
        let rate = |k: u64| k as f64 / n;
        EvalReport {
            policy: policy.into(),
            scenario: scenario.into(),
            seed,
            episodes: self.episodes,
            pick: rate(self.picked),
            place: rate(self.placed),
            seated: rate(self.seated),
            pick_ci: wilson_95(self.picked, self.episodes),
            place_ci: wilson_95(self.placed, self.episodes),
            seated_ci: wilson_95(self.seated, self.episodes),
            mean_steps: self.steps as f64 / n,
            mean_steps_seated: (self.seated > 0).then(|| self.steps_seated as f64 / self.seated as f64),
            safety_violations_per_episode: self.safety as f64 / n,
            grip_failures_per_episode: self.grip_failures as f64 / n,
            mean_jerk_m_s3: (self.jerk_terms > 0).then(|| self.jerk_sum_m_s3 / self.jerk_terms as f64),
            env_steps: self.steps,
            wall_s,
        }
    }
}

/// Runs one whole-task episode of the expert and returns its final info.
pub fn expert_episode(env: &mut PnpEnv, expert: &mut Expert, seed: u64, obs: &mut [f32]) -> Result<StepInfo, CellError> {
    env.reset(seed, ResetOptions { start: EpisodeStart::Home, ..Default::default() })?;
    expert.reset(env);
    loop {
        let a = expert.act(env);
        let out = env.step(&a, obs)?;
        if out.terminated || out.truncated {
            return Ok(out.info);
        }
    }
}

/// Evaluates the expert for `episodes` episodes with seeds `seed, seed + 1, ...`, calling
/// `progress` after each. Episodes end on success (the seat check) or at the horizon.
pub fn evaluate_expert(cfg: WorkcellConfig, episodes: u64, seed: u64, progress: impl FnMut(u64, &Tally)) -> Result<EvalReport, CellError> {
    evaluate_expert_with(cfg, ExpertConfig::default(), episodes, seed, progress)
}

/// Sets how an expert drives a cell of this config. Over the blind residual base an expert
/// runs as a correction of it (zero for the blind expert itself, bounded by `residual_max` for
/// the sensing expert), as every run in docs/results.md measured it. Over the sensing base the
/// blind expert's pick could not be expressed (a correction waits for the grip), so the expert
/// drives the cell directly.
pub fn expert_drive(cfg: &mut WorkcellConfig) {
    use crate::config::{ActionMode, ResidualBase};
    if cfg.motion.action_mode == ActionMode::Residual && cfg.motion.residual_base != ResidualBase::Blind {
        cfg.motion.action_mode = ActionMode::Absolute;
    }
}

/// As [`evaluate_expert`] with an expert config (the sensing expert: `sensing = true`).
pub fn evaluate_expert_with(
    mut cfg: WorkcellConfig,
    expert_cfg: ExpertConfig,
    episodes: u64,
    seed: u64,
    mut progress: impl FnMut(u64, &Tally),
) -> Result<EvalReport, CellError> {
    cfg.task.episode_mode = EpisodeMode::TerminateOnSuccess;
    expert_drive(&mut cfg);
    let scenario = cfg.scenario.clone();
    let name = match (expert_cfg.sensing, expert_cfg.camera) {
        (_, true) => "expert-vision",
        (true, false) => "expert-sensing",
        (false, false) => "expert",
    };
    let mut env = PnpEnv::new(cfg)?;
    let mut expert = Expert::new(expert_cfg);
    let mut obs = vec![0.0; env.obs_dim()];
    let mut tally = Tally::default();
    let t0 = std::time::Instant::now();
    for e in 0..episodes {
        let info = expert_episode(&mut env, &mut expert, pnp_common::env::episode_seed(seed, e), &mut obs)?;
        tally.add(&info);
        progress(e + 1, &tally);
    }
    Ok(tally.report(name, &scenario, seed, t0.elapsed().as_secs_f64()))
}

/// Evaluates a policy given as a function from the observation to the normalised action
/// (deterministic: a learned policy's mean), on the expert's seeds and randomisation: episode i
/// is reset with `seed + i` from home, and ends on the seat check or at the horizon, as in the
/// cluster's `eval` phase. Actions are clipped to [-1, 1] as the actors clip them.
pub fn evaluate_policy(
    mut cfg: WorkcellConfig,
    name: &str,
    episodes: u64,
    seed: u64,
    mut policy: impl FnMut(&[f32]) -> Vec<f32>,
    mut progress: impl FnMut(u64, &Tally),
) -> Result<EvalReport, CellError> {
    cfg.task.episode_mode = EpisodeMode::TerminateOnSuccess;
    let scenario = cfg.scenario.clone();
    let mut env = PnpEnv::new(cfg)?;
    let d = env.obs_dim();
    let (mut obs, mut next) = (vec![0f32; d], vec![0f32; d]);
    let mut tally = Tally::default();
    let t0 = std::time::Instant::now();
    for e in 0..episodes {
        env.reset(pnp_common::env::episode_seed(seed, e), ResetOptions { start: EpisodeStart::Home, ..Default::default() })?;
        env.observe(&mut obs);
        loop {
            let a = pnp_common::action::clip(&policy(&obs));
            let out = env.step(&a, &mut next)?;
            if out.terminated || out.truncated {
                tally.add(&out.info);
                break;
            }
            obs.copy_from_slice(&next);
        }
        progress(e + 1, &tally);
    }
    Ok(tally.report(name, &scenario, seed, t0.elapsed().as_secs_f64()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_interval_matches_reference_values() {
        // 70 of 100: the textbook Wilson interval is [0.6041, 0.7811].
        let [lo, hi] = wilson_95(70, 100);
        assert!((lo - 0.6041).abs() < 1e-3 && (hi - 0.7811).abs() < 1e-3, "{lo} {hi}");
        let [lo, hi] = wilson_95(100, 100);
        assert!(hi == 1.0 && lo > 0.95);
        assert_eq!(wilson_95(0, 0), [0.0, 1.0]);
    }
}
