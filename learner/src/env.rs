//! The environment interface the learner's own tasks implement (the workcell lives in the actor
//! crate and reaches the learner as rollouts, not through this trait).

use pnp_common::rng::LearnerRng;

/// One step's outcome. `terminated`: a real end (no bootstrap); `truncated`: a time limit or other
/// cut (bootstrap from the value of `obs`, which is then the final observation).
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutcome {
    /// The next observation (the final one when the episode ended).
    pub obs: Vec<f32>,
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
    /// Whether the task counts the episode as solved (meaningful at its end).
    pub success: bool,
}

pub trait Env {
    fn obs_dim(&self) -> usize;
    fn act_dim(&self) -> usize;
    /// Starts an episode; returns the first observation.
    fn reset(&mut self, rng: &mut LearnerRng) -> Vec<f32>;
    /// Applies `action` (already clipped to [-1, 1] per dimension by the caller,
    /// `pnp_common::action::clip`).
    fn step(&mut self, action: &[f32]) -> StepOutcome;
}

