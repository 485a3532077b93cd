//! DAgger (Ross, Gordon and Bagnell 2011) for the cloned policy: the learner drives the cell,
//! the expert labels every state the learner visits with the action it would take there, and
//! the labelled states join the training data. A clone trained only on the expert's own path
//! drifts off it and meets states it has never seen (compounding errors); these rounds show it
//! exactly those states, with the expert's correction.
//!
//! The expert is a feedback rule over waypoints: run alongside the learner, its state machine
//! advances when the learner's flange reaches its waypoints and its grip checks read the cell,
//! so its label in a state the learner chose is its correction from there. Labels are the
//! expert's clean actions (no demonstration noise).

use crate::CellError;
use crate::config::{EpisodeMode, WorkcellConfig};
use crate::expert::{Expert, ExpertConfig};
use crate::task::{ACT_DIM, EpisodeStart, PnpEnv, ResetOptions};

/// States the learner visited and the expert's actions there, row-major.
#[derive(Debug, Clone, Default)]
pub struct Labelled {
    pub obs: Vec<f32>,
    pub expert_acts: Vec<f32>,
    /// Whole-task episodes and how many the learner seated.
    pub episodes: u64,
    pub seated: u64,
    pub picked: u64,
}

/// Runs `episodes` whole-task episodes (seeds `seed, seed + 1, ...`, from home) driven by
/// `policy` (observation -> normalised action), labelling each state with the expert's action.
pub fn collect(
    mut cfg: WorkcellConfig,
    episodes: u64,
    seed: u64,
    mut policy: impl FnMut(&[f32]) -> Vec<f32>,
) -> Result<Labelled, CellError> {
    cfg.task.episode_mode = EpisodeMode::TerminateOnSuccess;
    let mut env = PnpEnv::new(cfg)?;
    // The labeller never gives up on a grip: a learner that missed may try again.
    let mut expert = Expert::new(ExpertConfig { grip_attempts: u32::MAX, ..Default::default() });
    let d = env.obs_dim();
    let (mut obs, mut next) = (vec![0f32; d], vec![0f32; d]);
    let mut out = Labelled::default();
    for e in 0..episodes {
        env.reset(pnp_common::env::episode_seed(seed, e), ResetOptions { start: EpisodeStart::Home, ..Default::default() })?;
        expert.reset(&env);
        env.observe(&mut obs);
        loop {
            expert.sync_to_state(&env);
            let label = expert.act(&env);
            let a = pnp_common::action::clip(&policy(&obs));
            out.obs.extend_from_slice(&obs);
            out.expert_acts.extend_from_slice(&label[..ACT_DIM]);
            let step = env.step(&a, &mut next)?;
            if step.terminated || step.truncated {
                out.episodes += 1;
                out.picked += step.info.picked as u64;
                out.seated += (step.info.seated == Some(true)) as u64;
                break;
            }
            obs.copy_from_slice(&next);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The labeller, re-deriving its waypoint from the cell's state at every step, still does
    /// the whole task when it drives: its labels are a working policy, not a replay.
    #[test]
    fn the_state_synced_expert_alone_picks_and_places() {
        let mut cfg = WorkcellConfig::scenario("smooth").unwrap();
        cfg.task.episode_mode = EpisodeMode::TerminateOnSuccess;
        let mut env = PnpEnv::new(cfg).unwrap();
        let mut expert = Expert::new(ExpertConfig::default());
        let mut obs = vec![0f32; env.obs_dim()];
        let mut placed = 0;
        for seed in 0..6 {
            env.reset(seed, ResetOptions::default()).unwrap();
            expert.reset(&env);
            loop {
                expert.sync_to_state(&env);
                let a = expert.act(&env);
                let out = env.step(&a, &mut obs).unwrap();
                if out.terminated || out.truncated {
                    placed += out.info.placed as u32;
                    break;
                }
            }
        }
        assert_eq!(placed, 6);
    }
}
