//! The work order a learner hands an actor (`RegisterResponse.assignment_json`): which run and
//! phase, the workcell to build, the seeds, and what to do in it. Everything an actor needs is
//! in here, so an actor on another host needs no files of the run.

use serde::{Deserialize, Serialize};

use crate::runspec::Phase;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Assignment {
    pub run_id: String,
    pub phase: Phase,
    /// Changes whenever the learner hands out new work; heartbeats carry it.
    pub epoch: u64,
    /// The observation layout's name and hash (the actor rebuilds the layout and checks the hash).
    pub layout: String,
    pub layout_hash: String,
    /// The workcell config (`pnp_workcell::config::WorkcellConfig` as JSON), episode mode included.
    pub env_config: serde_json::Value,
    pub work: Work,
}

/// Where an episode starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Start {
    /// At the home pose, gripper open (pick episodes, stage 2, evaluation).
    Home,
    /// Holding the pallet above its pick (place episodes).
    Holding,
}

/// Who acts in evaluation episodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EvalPolicy {
    /// The newest published policy, deterministic (the Gaussian's mean, clipped).
    Learned,
    /// The rule-based expert.
    Expert,
    /// The expert that shifts its place by the sensed held offset (`ExpertConfig::sensing`).
    SensingExpert,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "mode", rename_all = "snake_case", deny_unknown_fields)]
pub enum Work {
    /// Expert demonstrations with the noise of thesis 4.1.1: claim episode indices
    /// (`ClaimEpisodes`); episode i is seeded `seed + i` and sent as one chunk of exactly the
    /// horizon's steps, sequence = i.
    /// `noise`: the spec's settings of the demonstrator's noise (`demos.noise`).
    Expert {
        demo_phase: crate::DemoPhase,
        seed: u64,
        episodes: u64,
        #[serde(default)]
        noise: crate::runspec::DemoNoiseSpec,
    },
    /// PPO rollouts: each of `workcells` cells runs `rollout_steps` steps per policy version and
    /// sends them as one chunk (workcell index k, sequence = the actor's round). Workcell k of
    /// actor a is seeded `seed + a * workcells + k`; episodes continue across rounds. `sync`:
    /// wait for the next policy version after each round (exact on-policy); otherwise go on
    /// with the newest weights at hand.
    /// `noise_correlation`: rho of the exploration noise (`ppo.noise_correlation`).
    Train {
        seed: u64,
        rollout_steps: u32,
        workcells: u32,
        sync: bool,
        start: Start,
        #[serde(default)]
        noise_correlation: f64,
    },
    /// Deterministic evaluation: claim episode indices; episode i is seeded `seed + i` (the
    /// same randomization for the policy and the expert) and sent as one chunk of its steps.
    Eval { policy: EvalPolicy, seed: u64, episodes: u64 },
}

impl Work {
    pub fn mode(&self) -> &'static str {
        match self {
            Work::Expert { .. } => "expert",
            Work::Train { .. } => "train",
            Work::Eval { .. } => "eval",
        }
    }
}
