//! Run specs: what one run of the pipeline does (its phases, scenarios, observation layout,
//! seeds, cluster shape and hyperparameters), read from TOML or JSON, with unknown fields refused
//! and every error naming the field path (`ppo.batch_size`).
//!
//! Every section has defaults (the thesis's values where it gives them), so a spec only needs a
//! `name`. Two presets ship in `assets/runs/` and are compiled in: [`small_run_spec`] (`small`,
//! the README's main job, sized for a 2-core machine with one actor) and [`thesis_run_spec`]
//! (the thesis's step counts). `docs/runs.md` is the reference of every field.
//!
//! The PPO section uses Stable-Baselines3's names (`n_steps`, `batch_size` = minibatch size,
//! `n_epochs`, `clip_range`); the learner converts it to its own `PpoConfig`
//! (`pnp_learner::spec::ppo_config`), which this crate cannot name (the learner depends on it).

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::device::DeviceName;
use crate::nets::Activation;

/// The `default` preset (the README's main job), as shipped.
pub const DEFAULT_TOML: &str = include_str!("../../assets/runs/default.toml");
/// The `small` preset (the whole pipeline with AIRL at small scale, for tests), as shipped.
pub const SMALL_TOML: &str = include_str!("../../assets/runs/small.toml");
/// The `thesis` preset (the thesis's step counts), as shipped.
pub const THESIS_TOML: &str = include_str!("../../assets/runs/thesis.toml");

/// The names of the shipped presets, for `--spec NAME`.
pub const PRESETS: [&str; 3] = ["default", "small", "thesis"];

/// The README's main job: a residual policy over the blind expert, trained in stage 2 on worn
/// pallets, one actor, 2 cores, evaluated on 1000 episodes.
pub fn default_run_spec() -> RunSpec {
    RunSpec::from_toml_str(DEFAULT_TOML, "assets/runs/default.toml").expect("the shipped `default` run spec is valid")
}

/// The whole pipeline (demos, bc, AIRL pick and place, stage 2, eval) at small scale.
pub fn small_run_spec() -> RunSpec {
    RunSpec::from_toml_str(SMALL_TOML, "assets/runs/small.toml").expect("the shipped `small` run spec is valid")
}

/// The thesis's step counts (6e5 pick, 2.25e6 place, 2.75e6 stage 2, 1000 evaluation episodes).
pub fn thesis_run_spec() -> RunSpec {
    RunSpec::from_toml_str(THESIS_TOML, "assets/runs/thesis.toml").expect("the shipped `thesis` run spec is valid")
}

// ---------------------------------------------------------------------------------------------
// Phases

/// The phases of a run, in pipeline order. `bc` is optional: a run may go from `demos` straight
/// to `airl-pick` (AIRL from scratch, the thesis's protocol).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Phase {
    /// Expert demonstrations with noise, pick and place episodes.
    Demos,
    /// Behaviour cloning on the pick and place demonstrations: one policy for both, the warm
    /// start of every later phase.
    Bc,
    /// Stage 1 AIRL for the pick: reward net and initial pick policy.
    AirlPick,
    /// Stage 1 AIRL for the place: reward net and initial place policy.
    AirlPlace,
    /// PPO on w_env r_env + w_airl r_airl in the stage 2 cell, from the stage 1 policies.
    Stage2,
    /// Deterministic evaluation of the learned policy and the expert.
    Eval,
}

impl Phase {
    /// All phases in pipeline order.
    pub const ALL: [Phase; 6] = [Phase::Demos, Phase::Bc, Phase::AirlPick, Phase::AirlPlace, Phase::Stage2, Phase::Eval];

    pub fn as_str(self) -> &'static str {
        match self {
            Phase::Demos => "demos",
            Phase::Bc => "bc",
            Phase::AirlPick => "airl-pick",
            Phase::AirlPlace => "airl-place",
            Phase::Stage2 => "stage2",
            Phase::Eval => "eval",
        }
    }

    /// Position in the pipeline, 0 for `demos`.
    pub fn index(self) -> usize {
        self as usize
    }

    /// The phase's number in seed derivation: the order the phases were introduced in, so that
    /// adding `bc` changed no other phase's seed (seeds are recorded in artifacts).
    pub fn seed_index(self) -> usize {
        match self {
            Phase::Demos => 0,
            Phase::AirlPick => 1,
            Phase::AirlPlace => 2,
            Phase::Stage2 => 3,
            Phase::Eval => 4,
            Phase::Bc => 5,
        }
    }

    /// The phase whose artifacts this one needs before it can start (`bc` may be skipped).
    pub fn feeds_from(self) -> Option<Phase> {
        match self {
            Phase::Demos => None,
            Phase::Bc | Phase::AirlPick => Some(Phase::Demos),
            Phase::AirlPlace => Some(Phase::AirlPick),
            Phase::Stage2 => Some(Phase::AirlPlace),
            Phase::Eval => Some(Phase::Stage2),
        }
    }

    /// Whether the phase trains a policy with PPO (and so needs whole rollouts).
    pub fn trains(self) -> bool {
        matches!(self, Phase::AirlPick | Phase::AirlPlace | Phase::Stage2)
    }
}

impl fmt::Display for Phase {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Phase {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Phase::ALL.into_iter().find(|p| p.as_str() == s).ok_or_else(|| {
            let names: Vec<&str> = Phase::ALL.iter().map(|p| p.as_str()).collect();
            format!("unknown phase `{s}`, expected one of {}", names.join(", "))
        })
    }
}

/// The default pipeline is the thesis's: every phase but the optional `bc`.
fn all_phases() -> Vec<Phase> {
    Phase::ALL.into_iter().filter(|p| *p != Phase::Bc).collect()
}

// ---------------------------------------------------------------------------------------------
// Sections

/// The observation layouts of the actor's presets (`pnp_workcell::task::obs`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum ObsLayoutName {
    /// The 8 values of thesis eq. 3.1.
    #[serde(rename = "thesis")]
    Thesis,
    /// The thesis's 8 plus the current target x, y, z (the original code's choice).
    #[default]
    #[serde(rename = "thesis+target")]
    ThesisTarget,
    /// `thesis+target` plus the active pallet's displacement and the gripper's contact force.
    #[serde(rename = "contact")]
    Contact,
    /// `thesis+target` plus what a real cell senses: the held pallet's offset from a centred
    /// grip, the gripper's force and the forbidden-contact force, each with sensor noise.
    #[serde(rename = "sensing")]
    Sensing,
    /// `sensing` plus a camera over the pick stack: the active pallet's column offset from its
    /// nominal pose, read once per episode with the camera's noise.
    #[serde(rename = "vision")]
    Vision,
}

impl ObsLayoutName {
    pub fn as_str(self) -> &'static str {
        match self {
            ObsLayoutName::Thesis => "thesis",
            ObsLayoutName::ThesisTarget => "thesis+target",
            ObsLayoutName::Contact => "contact",
            ObsLayoutName::Sensing => "sensing",
            ObsLayoutName::Vision => "vision",
        }
    }
}

/// What the policy's x, y, z, phi mean (the workcell's `motion.action_mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionModeName {
    #[default]
    Absolute,
    Delta,
    Residual,
}

impl ActionModeName {
    pub const ALL: [ActionModeName; 3] = [ActionModeName::Absolute, ActionModeName::Delta, ActionModeName::Residual];

    pub fn as_str(self) -> &'static str {
        match self {
            ActionModeName::Absolute => "absolute",
            ActionModeName::Delta => "delta",
            ActionModeName::Residual => "residual",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.as_str() == s)
    }
}

/// The scenario of each phase: a preset name (`smooth`, `worn`, `harsh`) or a path to a
/// scenario TOML file. Keys are the phase names.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Scenarios {
    pub demos: String,
    pub bc: String,
    #[serde(rename = "airl-pick")]
    pub airl_pick: String,
    #[serde(rename = "airl-place")]
    pub airl_place: String,
    pub stage2: String,
    pub eval: String,
}

impl Default for Scenarios {
    /// Stage 1 (demos and AIRL) in the smooth cell, stage 2 and evaluation in the worn cell.
    fn default() -> Self {
        Self {
            demos: "smooth".into(),
            bc: "smooth".into(),
            airl_pick: "smooth".into(),
            airl_place: "smooth".into(),
            stage2: "worn".into(),
            eval: "worn".into(),
        }
    }
}

impl Scenarios {
    pub fn of(&self, phase: Phase) -> &str {
        match phase {
            Phase::Demos => &self.demos,
            Phase::Bc => &self.bc,
            Phase::AirlPick => &self.airl_pick,
            Phase::AirlPlace => &self.airl_place,
            Phase::Stage2 => &self.stage2,
            Phase::Eval => &self.eval,
        }
    }
}

/// The scenario presets under `assets/scenarios/`.
pub const SCENARIO_PRESETS: [&str; 3] = ["smooth", "worn", "harsh"];

/// Seeds: one base seed, from which each phase's seed derives unless given.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Seeds {
    pub base: u64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub demos: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bc: Option<u64>,
    #[serde(rename = "airl-pick", skip_serializing_if = "Option::is_none")]
    pub airl_pick: Option<u64>,
    #[serde(rename = "airl-place", skip_serializing_if = "Option::is_none")]
    pub airl_place: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stage2: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub eval: Option<u64>,
}

impl Default for Seeds {
    fn default() -> Self {
        Self { base: 1, demos: None, bc: None, airl_pick: None, airl_place: None, stage2: None, eval: None }
    }
}

impl Seeds {
    /// The phase's seed: its override, or SplitMix64 of `base` mixed with the phase index
    /// (stable across versions: it is recorded in artifacts and must not change).
    pub fn of(&self, phase: Phase) -> u64 {
        let given = match phase {
            Phase::Demos => self.demos,
            Phase::Bc => self.bc,
            Phase::AirlPick => self.airl_pick,
            Phase::AirlPlace => self.airl_place,
            Phase::Stage2 => self.stage2,
            Phase::Eval => self.eval,
        };
        given.unwrap_or_else(|| splitmix64(self.base ^ (0x9E37_79B9_7F4A_7C15u64.wrapping_mul(phase.seed_index() as u64 + 1))))
    }
}

fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// How rollouts and weights travel between the processes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TransportKind {
    /// Shared memory on one host.
    #[default]
    Iceoryx2,
    /// gRPC streams, across hosts.
    Grpc,
}

/// On-policy discipline of the learner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SyncMode {
    /// Exact on-policy PPO: every transition of an update comes from the policy being updated.
    #[default]
    Sync,
    /// Actors keep stepping while the learner updates; chunks older than `max_policy_lag`
    /// policy versions are dropped and counted.
    Async,
}

/// The cluster that runs the spec.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Cluster {
    /// Actor processes.
    pub actors: usize,
    /// Workcells stepped by each actor; PPO's environment count is `actors * workcells_per_actor`.
    pub workcells_per_actor: usize,
    pub transport: TransportKind,
    pub mode: SyncMode,
    /// Policy versions a chunk may lag behind the learner's in `async` mode (required there,
    /// refused in `sync` mode, where it is 0 by construction).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_policy_lag: Option<u64>,
    /// Where the learner's PPO and behaviour cloning run: `cpu` (the default), `cuda` or
    /// `cuda:N` (`pnp learner --device` overrides it on a host). The actors run on CPU always.
    #[serde(skip_serializing_if = "DeviceName::is_cpu")]
    pub learner_device: DeviceName,
    /// Where the discriminator trains, for the discriminator `pnp train` starts (a standalone
    /// `pnp discriminator` takes `--device`).
    #[serde(skip_serializing_if = "DeviceName::is_cpu")]
    pub discriminator_device: DeviceName,
}

impl Default for Cluster {
    fn default() -> Self {
        Self {
            actors: 1,
            workcells_per_actor: 1,
            transport: TransportKind::Iceoryx2,
            mode: SyncMode::Sync,
            max_policy_lag: None,
            learner_device: DeviceName::Cpu,
            discriminator_device: DeviceName::Cpu,
        }
    }
}

impl Cluster {
    /// PPO's environment count: every workcell of every actor.
    pub fn num_envs(&self) -> usize {
        self.actors * self.workcells_per_actor
    }

    /// The policy lag the learner accepts: 0 in `sync` mode.
    pub fn policy_lag_limit(&self) -> u64 {
        match self.mode {
            SyncMode::Sync => 0,
            SyncMode::Async => self.max_policy_lag.unwrap_or(1),
        }
    }
}

/// Expert demonstrations (phase `demos`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Demos {
    /// Pick episodes recorded (each of the full 600-step horizon).
    pub pick_episodes: usize,
    /// Place episodes recorded.
    pub place_episodes: usize,
    /// What of the demonstrator's noise this spec sets (`[demos.noise]`); the rest is thesis
    /// 4.1.1's defaults (`pnp_workcell::demos::DemoNoise`).
    pub noise: DemoNoiseSpec,
}

impl Default for Demos {
    fn default() -> Self {
        Self { pick_episodes: 100, place_episodes: 100, noise: DemoNoiseSpec::default() }
    }
}

/// Settings of the demonstrator's noise; each one left out keeps its default.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DemoNoiseSpec {
    /// Standard deviation of the action noise on x, y, z and phi (normalised units) away from
    /// the grip and place points.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub action_sigma: Option<[f64; 4]>,
    /// The share of `action_sigma` left at the grip and place points (1: no ramp).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub near_fraction: Option<f64>,
    /// Residual mode: the standard deviation of the recorded grip correction, which the cell
    /// ignores (the grip is the expert's).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub grip_sigma: Option<f64>,
}

impl DemoNoiseSpec {
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        let bad = |x: f64| !(x.is_finite() && x >= 0.0);
        if let Some(s) = self.action_sigma
            && s.iter().any(|&x| bad(x))
        {
            return Err(("demos.noise.action_sigma", format!("`demos.noise.action_sigma` must be 4 finite values >= 0, got {s:?}")));
        }
        if let Some(f) = self.near_fraction
            && !(0.0..=1.0).contains(&f)
        {
            return Err(("demos.noise.near_fraction", format!("`demos.noise.near_fraction` must be in [0, 1], got {f}")));
        }
        if let Some(g) = self.grip_sigma
            && bad(g)
        {
            return Err(("demos.noise.grip_sigma", format!("`demos.noise.grip_sigma` must be finite and >= 0, got {g}")));
        }
        Ok(())
    }
}

/// Behaviour cloning (the `bc` phase): the policy's mean regressed on the demonstrators'
/// actions, pick and place datasets together; then the log-std set per action dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Bc {
    /// Adam steps on minibatches of `batch_size` transitions.
    pub gradient_steps: usize,
    pub batch_size: usize,
    /// Adam's step size, decayed linearly to a tenth over the steps.
    pub learning_rate: f64,
    /// The policy's log-std per action dimension (x, y, z, phi, g) after cloning. Empty: the log
    /// of each dimension's residual standard deviation on the demonstrations, clamped to
    /// [-5, 0] (what the clone gets wrong is what PPO should explore).
    pub log_std_init: Vec<f64>,
    /// Transitions held out to report the clone's validation error, as a fraction.
    pub validation_fraction: f64,
    /// PPO updates at the start of each later phase that fit only the value net, so that the
    /// first policy-gradient steps use a value baseline of the cloned policy, not a random one.
    pub value_warmup_updates: u64,
    /// DAgger rounds after the first fit: the clone drives `dagger_episodes` whole-task
    /// episodes in the bc scenario, the expert labels every state it visits, the labels join
    /// the data and the clone trains `dagger_gradient_steps` more steps. 0: plain cloning.
    pub dagger_rounds: usize,
    pub dagger_episodes: u64,
    pub dagger_gradient_steps: usize,
}

impl Default for Bc {
    fn default() -> Self {
        Self {
            gradient_steps: 20_000,
            batch_size: 256,
            learning_rate: 1e-3,
            log_std_init: Vec::new(),
            validation_fraction: 0.05,
            value_warmup_updates: 3,
            dagger_rounds: 0,
            dagger_episodes: 20,
            dagger_gradient_steps: 10_000,
        }
    }
}

/// Stage 1 AIRL (phases `airl-pick`, `airl-place`), under imitation's names
/// (docs/decisions/050-run-spec-names.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Airl {
    /// Expert transitions per discriminator batch; as many generator ones join them.
    pub demo_batch_size: usize,
    /// Discriminator updates after each generator round (one PPO rollout and update).
    pub n_disc_updates_per_round: usize,
    /// Newest generator transitions kept for discriminator batches.
    pub gen_replay_buffer_capacity: usize,
    /// Adam step size of the discriminator.
    pub disc_learning_rate: f64,
    /// Generator environment steps of `airl-pick`.
    pub total_timesteps_pick: u64,
    /// Generator environment steps of `airl-place`.
    pub total_timesteps_place: u64,
    /// Hidden widths of g (imitation's `reward_hid_sizes`).
    pub reward_hidden: Vec<i64>,
    /// Hidden widths of h (imitation's `potential_hid_sizes`).
    pub potential_hidden: Vec<i64>,
    /// Whether g sees the action; AIRL's transferable reward is state-only (false).
    pub use_action: bool,
    /// imitation's running input normalization (`RunningNorm`) in g and h, updated only while
    /// the discriminator trains. Off: the thesis's raw inputs.
    pub normalize_input: bool,
    /// A learned constant in the discriminator's logit, set at the first update so that D
    /// starts at one half (`AirlConfig::learn_offset`). Off: imitation's discriminator.
    pub learn_offset: bool,
}

impl Default for Airl {
    /// Thesis 4.1.1 and table 4.1.
    fn default() -> Self {
        Self {
            demo_batch_size: 256,
            n_disc_updates_per_round: 1,
            gen_replay_buffer_capacity: 50_000,
            disc_learning_rate: 1e-3,
            total_timesteps_pick: 600_000,
            total_timesteps_place: 2_250_000,
            reward_hidden: vec![32],
            potential_hidden: vec![32, 32],
            use_action: false,
            normalize_input: false,
            learn_offset: false,
        }
    }
}

impl Airl {
    pub fn total_timesteps(&self, phase: Phase) -> Option<u64> {
        match phase {
            Phase::AirlPick => Some(self.total_timesteps_pick),
            Phase::AirlPlace => Some(self.total_timesteps_place),
            _ => None,
        }
    }
}

/// A learning rate: a constant (`learning_rate = 3e-4`) or linear over training progress
/// (`learning_rate = { start = 3e-4, end = 0.0 }`, Stable-Baselines3's `linear_schedule`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged, expecting = "a positive number, or a linear schedule `{ start = .., end = .. }`")]
pub enum LearningRate {
    Constant(f64),
    Linear(LinearRate),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinearRate {
    pub start: f64,
    pub end: f64,
}

/// Policy and value nets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoNet {
    pub pi_hidden: Vec<i64>,
    pub vf_hidden: Vec<i64>,
    pub activation: Activation,
    pub log_std_init: f64,
    pub ortho_init: bool,
}

impl Default for PpoNet {
    /// The thesis's `[256, 256]` tanh nets.
    fn default() -> Self {
        Self { pi_hidden: vec![256, 256], vf_hidden: vec![256, 256], activation: Activation::Tanh, log_std_init: 0.0, ortho_init: true }
    }
}

/// PPO for every training phase, under Stable-Baselines3's names.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Ppo {
    pub learning_rate: LearningRate,
    /// Steps per environment per rollout; a rollout is `n_steps * cluster.num_envs()` transitions.
    pub n_steps: usize,
    /// Minibatch size (Stable-Baselines3's `batch_size`); must divide the rollout.
    pub batch_size: usize,
    /// Passes over each rollout.
    pub n_epochs: usize,
    pub gamma: f64,
    pub gae_lambda: f64,
    /// epsilon of the clipped surrogate (eq. 2.5).
    pub clip_range: f64,
    /// Clip of the value prediction around its rollout value; absent: none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub clip_range_vf: Option<f64>,
    pub ent_coef: f64,
    pub vf_coef: f64,
    pub max_grad_norm: f64,
    /// Early stop of an update's epochs at approx_kl > 1.5 target_kl; absent: none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_kl: Option<f64>,
    pub normalize_advantage: bool,
    /// Running observation normalization (off: the thesis found it hurt, 4.1.1).
    pub normalize_obs: bool,
    pub normalize_reward: bool,
    /// Step-to-step correlation rho of the actors' exploration noise, in [0, 1): each workcell's
    /// noise is eps_t = rho eps_{t-1} + sqrt(1 - rho^2) z_t, restarted each episode, so each
    /// action stays N(mean, sigma^2) while the noise drifts over about 1 / (1 - rho) steps
    /// (temporally correlated exploration, as DDPG's Ornstein-Uhlenbeck noise). An effect that
    /// builds up over many steps (pressing a pallet into its seat) then shows in the return. 0:
    /// independent noise, Stable-Baselines3's.
    pub noise_correlation: f64,
    pub net: PpoNet,
}

impl Default for Ppo {
    /// Stable-Baselines3's defaults with the thesis's minibatch of 256.
    fn default() -> Self {
        Self {
            learning_rate: LearningRate::Constant(3e-4),
            n_steps: 2048,
            batch_size: 256,
            n_epochs: 10,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip_range: 0.2,
            clip_range_vf: None,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            target_kl: None,
            normalize_advantage: true,
            normalize_obs: false,
            normalize_reward: false,
            noise_correlation: 0.0,
            net: PpoNet::default(),
        }
    }
}

/// Stage 2: PPO on `w_env r_env + w_airl r_airl` (reward net chosen by the stage flag).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Stage2 {
    /// Environment steps of `stage2`.
    pub total_timesteps: u64,
    pub w_env: f64,
    /// Weight of the pick reward net (used while the stage flag k = 0).
    pub w_airl_pick: f64,
    /// Weight of the place reward net (used once the pallet is gripped).
    pub w_airl_place: f64,
    /// The summed reward is clipped to `[-reward_clip, reward_clip]`; absent: no clip.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward_clip: Option<f64>,
    /// Paid (negative) on each step where a safety violation starts: a robot contact with
    /// anything but the active pallet, or another pallet displaced. Eq. 3.9 prices only the
    /// contact force, which a gently pushed stack barely shows. 0: the thesis's reward.
    pub w_safety: f64,
    /// The reward-scale calibration: when set, `w_airl_pick` and `w_airl_place` are not used;
    /// on stage 2's first rollout each term's per-step spread is measured, g_k is centred on its
    /// mean there and weighted so that its spread is this share of that of w_env r_env. What was
    /// measured and set is stored as `stage2/calibration.json`. Absent: the fixed weights.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub airl_share: Option<f64>,
    /// The policy stage 2 starts from: `bc`, `airl-pick` or `airl-place`. Absent: the newest of
    /// the run's lineage (the thesis: stage 1's).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub start_from: Option<Phase>,
}

impl Default for Stage2 {
    /// The original's weights (w_env = 1, w_airl = 0.05, sum clipped to +-500) and the thesis's
    /// 2.75e6 steps.
    fn default() -> Self {
        Self { total_timesteps: 2_750_000, w_env: 1.0, w_airl_pick: 0.05, w_airl_place: 0.05, reward_clip: Some(500.0), w_safety: 0.0, airl_share: None, start_from: None }
    }
}

/// Evaluation (phase `eval`): deterministic actions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Eval {
    /// Episodes of the learned policy (and as many of the expert under the same randomization).
    pub episodes: usize,
    /// Also evaluate the rule-based expert on the same episodes.
    pub expert: bool,
    /// Also evaluate the sensing expert (the rule that shifts its place by the sensed held
    /// offset) on the same episodes: what learning adds over a rule that senses.
    pub sensing_expert: bool,
}

impl Default for Eval {
    /// The thesis's 1000 episodes (a 95% interval of about +-3 points at 70%).
    fn default() -> Self {
        Self { episodes: 1000, expert: true, sensing_expert: false }
    }
}

// ---------------------------------------------------------------------------------------------
// The spec

/// One run of the pipeline. See `docs/runs.md` for every field.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    /// Human name: 1-64 of `[A-Za-z0-9._-]`, starting with a letter or digit.
    pub name: String,
    /// The phases to run: a contiguous part of `demos, airl-pick, airl-place, stage2, eval`.
    #[serde(default = "all_phases")]
    pub phases: Vec<Phase>,
    /// The run whose artifacts feed the first phase when it is not `demos` (required then).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub from_run: Option<String>,
    #[serde(default)]
    pub scenario: Scenarios,
    #[serde(default)]
    pub observation_layout: ObsLayoutName,
    /// The fixed affine input map of the layout's `:scaled` form (every feature to about
    /// [-1, 1]); off (the default) reproduces the thesis's raw inputs.
    #[serde(default)]
    pub observation_scaling: bool,
    /// The action's meaning (eq. 3.4): `absolute` flange targets over the workspace (the
    /// thesis's), `delta`, bounded increments of the current target, or `residual`, a
    /// correction added to the blind expert's action.
    #[serde(default)]
    pub action_mode: ActionModeName,
    #[serde(default)]
    pub seeds: Seeds,
    #[serde(default)]
    pub cluster: Cluster,
    #[serde(default)]
    pub demos: Demos,
    #[serde(default)]
    pub bc: Bc,
    #[serde(default)]
    pub airl: Airl,
    #[serde(default)]
    pub ppo: Ppo,
    #[serde(default)]
    pub stage2: Stage2,
    #[serde(default)]
    pub eval: Eval,
}

/// A spec that could not be read, parsed or validated. The message names the field path.
#[derive(Debug, thiserror::Error)]
pub enum SpecError {
    #[error("run spec {origin}: `{path}`: {message}")]
    Parse { origin: String, path: String, message: String },
    #[error("run spec {origin}: {message}")]
    Invalid { origin: String, key: String, message: String },
    #[error("reading run spec {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("run spec {path}: unknown format (expected a .toml or .json file)")]
    Format { path: PathBuf },
}

impl SpecError {
    /// The field path the error is about (`ppo.batch_size`), where there is one.
    pub fn key(&self) -> Option<&str> {
        match self {
            SpecError::Parse { path, .. } => Some(path),
            SpecError::Invalid { key, .. } => Some(key),
            _ => None,
        }
    }
}

/// A failed validation rule: the first key it is about and a message naming every key involved.
#[derive(Debug, Clone, PartialEq)]
pub struct Invalid {
    pub key: String,
    pub message: String,
}

fn invalid<T>(key: &str, message: impl Into<String>) -> Result<T, Invalid> {
    Err(Invalid { key: key.into(), message: message.into() })
}

fn parse_error(origin: &str, path: &serde_path_to_error::Path, message: String) -> SpecError {
    let path = path.to_string();
    let path = if path == "." || path.is_empty() { "(top level)".to_string() } else { path };
    SpecError::Parse { origin: origin.into(), path, message }
}

impl RunSpec {
    /// Parses and validates TOML; `origin` names the source in errors (a path or `<inline>`).
    pub fn from_toml_str(s: &str, origin: &str) -> Result<Self, SpecError> {
        let de = toml::Deserializer::parse(s).map_err(|e| SpecError::Parse {
            origin: origin.into(),
            path: "(syntax)".into(),
            message: e.to_string().trim().to_string(),
        })?;
        let spec: RunSpec = serde_path_to_error::deserialize(de)
            .map_err(|e| parse_error(origin, e.path(), e.inner().message().trim().to_string()))?;
        spec.validated(origin)
    }

    /// Parses and validates JSON.
    pub fn from_json_str(s: &str, origin: &str) -> Result<Self, SpecError> {
        let mut de = serde_json::Deserializer::from_str(s);
        let spec: RunSpec =
            serde_path_to_error::deserialize(&mut de).map_err(|e| parse_error(origin, e.path(), e.inner().to_string()))?;
        de.end().map_err(|e| SpecError::Parse { origin: origin.into(), path: "(syntax)".into(), message: e.to_string() })?;
        spec.validated(origin)
    }

    /// JSON when the text starts with `{`, TOML otherwise.
    pub fn from_str_auto(s: &str, origin: &str) -> Result<Self, SpecError> {
        if s.trim_start().starts_with('{') { Self::from_json_str(s, origin) } else { Self::from_toml_str(s, origin) }
    }

    /// Reads a `.toml` or `.json` file.
    pub fn from_path(path: &Path) -> Result<Self, SpecError> {
        let text = std::fs::read_to_string(path).map_err(|source| SpecError::Io { path: path.into(), source })?;
        let origin = path.display().to_string();
        match path.extension().and_then(|e| e.to_str()) {
            Some("toml") => Self::from_toml_str(&text, &origin),
            Some("json") => Self::from_json_str(&text, &origin),
            _ => Err(SpecError::Format { path: path.into() }),
        }
    }

    /// A shipped preset by name (`small`, `thesis`), or a spec file.
    pub fn load(name_or_path: &str) -> Result<Self, SpecError> {
        match name_or_path {
            "default" => Ok(default_run_spec()),
            "small" => Ok(small_run_spec()),
            "thesis" => Ok(thesis_run_spec()),
            path => Self::from_path(Path::new(path)),
        }
    }

    /// The spec with `key=value` overrides (`ppo.learning_rate=1e-4`, `seeds.base=3`,
    /// `scenario.eval=harsh`), applied in order: dotted keys into the spec, each value read as a
    /// TOML value (a bare word is a string), and the result parsed and validated by the same
    /// strict checks as a spec file, so an unknown key is refused with its path. `origin` names
    /// the spec in errors.
    pub fn with_overrides(&self, sets: &[String], origin: &str) -> Result<Self, SpecError> {
        if sets.is_empty() {
            return Ok(self.clone());
        }
        let mut root = toml::Table::try_from(self).expect("a run spec serializes to a TOML table");
        let origin = format!("{origin} with --set {}", sets.join(" --set "));
        for set in sets {
            let bad = |path: &str, message: String| SpecError::Parse { origin: origin.clone(), path: path.into(), message };
            let (key, raw) = set.split_once('=').ok_or_else(|| bad(set, "an override is KEY=VALUE (`ppo.learning_rate=1e-4`)".into()))?;
            let key = key.trim();
            let parts: Vec<&str> = key.split('.').collect();
            if parts.iter().any(|p| p.is_empty()) {
                return Err(bad(key, "empty key segment".into()));
            }
            let raw = raw.trim();
            let value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
                Ok(mut t) => t.remove("v").expect("the value parsed under `v`"),
                Err(_) => toml::Value::String(raw.to_string()),
            };
            let mut table = &mut root;
            for (i, part) in parts[..parts.len() - 1].iter().enumerate() {
                let entry = table.entry(part.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
                table = entry.as_table_mut().ok_or_else(|| bad(&parts[..=i].join("."), "is a value, not a section".into()))?;
            }
            table.insert(parts[parts.len() - 1].to_string(), value);
        }
        let text = toml::to_string(&root).expect("a TOML table serializes");
        Self::from_toml_str(&text, &origin)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a run spec serializes to TOML")
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a run spec serializes to JSON")
    }

    fn validated(self, origin: &str) -> Result<Self, SpecError> {
        self.validate().map_err(|Invalid { key, message }| SpecError::Invalid { origin: origin.into(), key, message })?;
        Ok(self)
    }

    /// Whether the run includes `phase`.
    /// The observation layout's full name, as the workcell takes it (`sensing:scaled`).
    pub fn layout_name(&self) -> String {
        let base = self.observation_layout.as_str();
        if self.observation_scaling { format!("{base}:scaled") } else { base.to_string() }
    }

    pub fn runs(&self, phase: Phase) -> bool {
        self.phases.contains(&phase)
    }

    /// Transitions per PPO rollout: `ppo.n_steps * cluster.actors * cluster.workcells_per_actor`.
    pub fn rollout_size(&self) -> usize {
        self.ppo.n_steps * self.cluster.num_envs()
    }

    /// Environment steps a training phase runs for; `None` for `demos` and `eval`.
    pub fn total_timesteps(&self, phase: Phase) -> Option<u64> {
        match phase {
            Phase::AirlPick | Phase::AirlPlace => self.airl.total_timesteps(phase),
            Phase::Stage2 => Some(self.stage2.total_timesteps),
            _ => None,
        }
    }

    /// Checks every rule, single-field and cross-field; the message names the keys involved.
    pub fn validate(&self) -> Result<(), Invalid> {
        self.validate_identity()?;
        self.validate_cluster()?;
        self.validate_ppo()?;
        self.validate_phase_sections()?;
        Ok(())
    }

    fn validate_identity(&self) -> Result<(), Invalid> {
        if let Err(why) = check_name(&self.name) {
            return invalid("name", format!("`name` {why}, got `{}`", self.name));
        }
        let Some(first) = self.phases.first() else {
            return invalid("phases", "`phases` must name at least one phase");
        };
        for pair in self.phases.windows(2) {
            // `bc` may be left out, and so may AIRL after a clone (stage 2 on the environment's reward
            // alone: the residual runs and the env-reward ablation).
            let next_ok = pair[1].index() == pair[0].index() + 1
                || (pair[0] == Phase::Demos && pair[1] == Phase::AirlPick)
                || (pair[0] == Phase::Bc && pair[1] == Phase::Stage2);
            if !next_ok {
                return invalid(
                    "phases",
                    format!(
                        "`phases` must be a contiguous part of demos, bc, airl-pick, airl-place, stage2, eval in that order (only `bc`, or the AIRL phases after `bc`, may be left out), got `{}` after `{}`",
                        pair[1], pair[0]
                    ),
                );
            }
        }
        match (&self.from_run, *first) {
            (Some(_), Phase::Demos) => {
                return invalid("from_run", "`from_run` is only for runs whose `phases` start after `demos` (this one records its own demonstrations)");
            }
            (None, p) if p != Phase::Demos => {
                return invalid("from_run", format!("`from_run` must name the run whose artifacts feed `{p}`, the first of `phases`"));
            }
            (Some(id), _) if check_name(id).is_err() => {
                return invalid("from_run", format!("`from_run` must be a run id (letters, digits, `.`, `_`, `-`), got `{id}`"));
            }
            _ => {}
        }
        let seeds = &self.seeds;
        let given = [
            ("base", Some(seeds.base)),
            ("demos", seeds.demos),
            ("bc", seeds.bc),
            ("airl-pick", seeds.airl_pick),
            ("airl-place", seeds.airl_place),
            ("stage2", seeds.stage2),
            ("eval", seeds.eval),
        ];
        for (key, seed) in given {
            if let Some(v) = seed
                && v > i64::MAX as u64
            {
                return invalid(&format!("seeds.{key}"), format!("`seeds.{key}` must be at most 2^63 - 1 (TOML integers are signed), got {v}"));
            }
        }
        for phase in Phase::ALL {
            let s = self.scenario.of(phase);
            if !(SCENARIO_PRESETS.contains(&s) || (s.ends_with(".toml") && s.len() > 5)) {
                return invalid(
                    &format!("scenario.{phase}"),
                    format!("`scenario.{phase}` must be a preset ({}) or a path to a .toml file, got `{s}`", SCENARIO_PRESETS.join(", ")),
                );
            }
        }
        Ok(())
    }

    fn validate_cluster(&self) -> Result<(), Invalid> {
        let c = &self.cluster;
        if c.actors == 0 {
            return invalid("cluster.actors", "`cluster.actors` must be at least 1, got 0");
        }
        if c.workcells_per_actor == 0 {
            return invalid("cluster.workcells_per_actor", "`cluster.workcells_per_actor` must be at least 1, got 0");
        }
        match (c.mode, c.max_policy_lag) {
            (SyncMode::Sync, Some(lag)) => invalid(
                "cluster.max_policy_lag",
                format!("`cluster.max_policy_lag` ({lag}) applies only with `cluster.mode` = \"async\" (sync mode allows no lag)"),
            ),
            (SyncMode::Async, None) => {
                invalid("cluster.max_policy_lag", "`cluster.max_policy_lag` is required with `cluster.mode` = \"async\"")
            }
            (SyncMode::Async, Some(0)) => {
                invalid("cluster.max_policy_lag", "`cluster.max_policy_lag` must be at least 1 with `cluster.mode` = \"async\", got 0 (use \"sync\")")
            }
            _ => Ok(()),
        }
    }

    fn validate_ppo(&self) -> Result<(), Invalid> {
        let p = &self.ppo;
        if p.n_steps == 0 {
            return invalid("ppo.n_steps", "`ppo.n_steps` must be at least 1, got 0");
        }
        let rollout = self.rollout_size();
        if p.batch_size == 0 || !rollout.is_multiple_of(p.batch_size) {
            return invalid(
                "ppo.batch_size",
                format!(
                    "`ppo.batch_size` must divide the rollout size `ppo.n_steps` * `cluster.actors` * `cluster.workcells_per_actor`, got {rollout} / {}",
                    p.batch_size
                ),
            );
        }
        if p.normalize_advantage && p.batch_size < 2 {
            return invalid("ppo.batch_size", "`ppo.batch_size` must be at least 2 with `ppo.normalize_advantage` = true, got 1");
        }
        if p.n_epochs == 0 {
            return invalid("ppo.n_epochs", "`ppo.n_epochs` must be at least 1, got 0");
        }
        if !(0.0..1.0).contains(&p.noise_correlation) {
            return invalid("ppo.noise_correlation", format!("`ppo.noise_correlation` must be in [0, 1), got {}", p.noise_correlation));
        }
        match &p.learning_rate {
            LearningRate::Constant(v) if !positive(*v) => {
                return invalid("ppo.learning_rate", format!("`ppo.learning_rate` must be positive, got {v}"));
            }
            LearningRate::Linear(LinearRate { start, end }) if !positive(*start) || !non_negative(*end) => {
                return invalid(
                    "ppo.learning_rate",
                    format!("`ppo.learning_rate` linear schedule needs start > 0 and end >= 0, got {start} -> {end}"),
                );
            }
            _ => {}
        }
        for (key, v) in [("gamma", p.gamma), ("gae_lambda", p.gae_lambda)] {
            if !(0.0..=1.0).contains(&v) {
                return invalid(&format!("ppo.{key}"), format!("`ppo.{key}` must be in [0, 1], got {v}"));
            }
        }
        for (key, v) in [("clip_range", p.clip_range), ("max_grad_norm", p.max_grad_norm)] {
            if !positive(v) {
                return invalid(&format!("ppo.{key}"), format!("`ppo.{key}` must be positive, got {v}"));
            }
        }
        for (key, v) in [("ent_coef", p.ent_coef), ("vf_coef", p.vf_coef)] {
            if !non_negative(v) {
                return invalid(&format!("ppo.{key}"), format!("`ppo.{key}` must be non-negative, got {v}"));
            }
        }
        for (key, v) in [("clip_range_vf", p.clip_range_vf), ("target_kl", p.target_kl)] {
            if let Some(v) = v
                && !positive(v)
            {
                return invalid(&format!("ppo.{key}"), format!("`ppo.{key}` must be positive when set, got {v}"));
            }
        }
        check_hidden("ppo.net.pi_hidden", &p.net.pi_hidden)?;
        check_hidden("ppo.net.vf_hidden", &p.net.vf_hidden)?;
        if !p.net.log_std_init.is_finite() {
            return invalid("ppo.net.log_std_init", format!("`ppo.net.log_std_init` must be finite, got {}", p.net.log_std_init));
        }
        Ok(())
    }

    fn validate_phase_sections(&self) -> Result<(), Invalid> {
        // Sections of phases this run does not include are not checked beyond their types, so a
        // `from_run` spec can carry the defaults of the phases it skips.
        if self.runs(Phase::Demos) {
            for (key, n) in [("pick_episodes", self.demos.pick_episodes), ("place_episodes", self.demos.place_episodes)] {
                if n == 0 {
                    return invalid(&format!("demos.{key}"), format!("`demos.{key}` must be at least 1, got 0"));
                }
            }
            if let Err((key, message)) = self.demos.noise.validate() {
                return invalid(key, message);
            }
        }
        if self.runs(Phase::Bc) {
            let b = &self.bc;
            if b.gradient_steps == 0 || b.batch_size == 0 {
                return invalid("bc.gradient_steps", "`bc.gradient_steps` and `bc.batch_size` must be at least 1");
            }
            if !positive(b.learning_rate) {
                return invalid("bc.learning_rate", format!("`bc.learning_rate` must be positive, got {}", b.learning_rate));
            }
            if !(b.log_std_init.is_empty() || b.log_std_init.len() == 5) || b.log_std_init.iter().any(|x| !x.is_finite()) {
                return invalid("bc.log_std_init", format!("`bc.log_std_init` must be empty or 5 finite numbers (x, y, z, phi, g), got {:?}", b.log_std_init));
            }
            if !(0.0..0.5).contains(&b.validation_fraction) {
                return invalid("bc.validation_fraction", format!("`bc.validation_fraction` must be in [0, 0.5), got {}", b.validation_fraction));
            }
        }
        if self.runs(Phase::Bc) && self.runs(Phase::Stage2) && !self.runs(Phase::AirlPick) {
            // Stage 2 straight after the clone: there are no reward nets to weigh.
            for (key, w) in [("w_airl_pick", self.stage2.w_airl_pick), ("w_airl_place", self.stage2.w_airl_place)] {
                if w != 0.0 {
                    return invalid(&format!("stage2.{key}"), format!("`stage2.{key}` must be 0 when `phases` leave out AIRL (no reward net to weigh), got {w}"));
                }
            }
        }
        if self.runs(Phase::AirlPick) || self.runs(Phase::AirlPlace) {
            let a = &self.airl;
            if a.demo_batch_size == 0 {
                return invalid("airl.demo_batch_size", "`airl.demo_batch_size` must be at least 1, got 0");
            }
            if a.n_disc_updates_per_round == 0 {
                return invalid("airl.n_disc_updates_per_round", "`airl.n_disc_updates_per_round` must be at least 1, got 0");
            }
            if a.gen_replay_buffer_capacity < a.demo_batch_size {
                return invalid(
                    "airl.gen_replay_buffer_capacity",
                    format!(
                        "`airl.gen_replay_buffer_capacity` ({}) must hold at least one batch of `airl.demo_batch_size` ({})",
                        a.gen_replay_buffer_capacity, a.demo_batch_size
                    ),
                );
            }
            if !positive(a.disc_learning_rate) {
                return invalid("airl.disc_learning_rate", format!("`airl.disc_learning_rate` must be positive, got {}", a.disc_learning_rate));
            }
            check_hidden("airl.reward_hidden", &a.reward_hidden)?;
            check_hidden("airl.potential_hidden", &a.potential_hidden)?;
            // Expert transitions of the phase's demos must fill one discriminator batch (600
            // steps per episode).
            if self.runs(Phase::Demos) {
                for (key, n) in [("pick_episodes", self.demos.pick_episodes), ("place_episodes", self.demos.place_episodes)] {
                    let transitions = n * DEMO_EPISODE_STEPS;
                    if transitions < a.demo_batch_size {
                        return invalid(
                            &format!("demos.{key}"),
                            format!(
                                "`demos.{key}` ({n} episodes, {transitions} transitions) must give at least `airl.demo_batch_size` ({}) expert transitions",
                                a.demo_batch_size
                            ),
                        );
                    }
                }
            }
        }
        let rollout = self.rollout_size() as u64;
        for phase in self.phases.iter().copied().filter(|p| p.trains()) {
            let (key, steps) = match phase {
                Phase::AirlPick => ("airl.total_timesteps_pick", self.airl.total_timesteps_pick),
                Phase::AirlPlace => ("airl.total_timesteps_place", self.airl.total_timesteps_place),
                _ => ("stage2.total_timesteps", self.stage2.total_timesteps),
            };
            if steps < rollout {
                return invalid(
                    key,
                    format!(
                        "`{key}` ({steps}) must cover at least one rollout of `ppo.n_steps` * `cluster.actors` * `cluster.workcells_per_actor` = {rollout} steps"
                    ),
                );
            }
        }
        if self.runs(Phase::Stage2) {
            let s = &self.stage2;
            for (key, v) in [("w_env", s.w_env), ("w_airl_pick", s.w_airl_pick), ("w_airl_place", s.w_airl_place)] {
                if !non_negative(v) {
                    return invalid(&format!("stage2.{key}"), format!("`stage2.{key}` must be finite and non-negative, got {v}"));
                }
            }
            if s.w_env == 0.0 && s.w_airl_pick == 0.0 && s.w_airl_place == 0.0 {
                return invalid("stage2.w_env", "`stage2.w_env`, `stage2.w_airl_pick` and `stage2.w_airl_place` are all 0: stage 2 would have no reward");
            }
            if !(s.w_safety >= 0.0 && s.w_safety.is_finite()) {
                return invalid("stage2.w_safety", format!("`stage2.w_safety` must be finite and >= 0, got {}", s.w_safety));
            }
            if let Some(p) = s.start_from
                && !matches!(p, Phase::Bc | Phase::AirlPick | Phase::AirlPlace)
            {
                return invalid("stage2.start_from", format!("`stage2.start_from` must be bc, airl-pick or airl-place, got {}", p.as_str()));
            }
            if let Some(a) = s.airl_share {
                if !positive(a) {
                    return invalid("stage2.airl_share", format!("`stage2.airl_share` must be positive when set, got {a}"));
                }
                if s.w_env == 0.0 {
                    return invalid("stage2.airl_share", "`stage2.airl_share` scales the AIRL term against the environment's, and `stage2.w_env` is 0");
                }
                if self.runs(Phase::Bc) && !self.runs(Phase::AirlPick) {
                    return invalid("stage2.airl_share", "`stage2.airl_share` calibrates the AIRL reward nets, and this run has no AIRL phases");
                }
            }
            if let Some(c) = s.reward_clip
                && !positive(c)
            {
                return invalid("stage2.reward_clip", format!("`stage2.reward_clip` must be positive when set, got {c}"));
            }
        }
        if self.runs(Phase::Eval) && self.eval.episodes == 0 {
            return invalid("eval.episodes", "`eval.episodes` must be at least 1, got 0");
        }
        Ok(())
    }
}

/// Steps in one demonstration episode (the fixed AIRL horizon, WORKCELL.md "Timing").
pub const DEMO_EPISODE_STEPS: usize = 600;

fn positive(v: f64) -> bool {
    v.is_finite() && v > 0.0
}

fn non_negative(v: f64) -> bool {
    v.is_finite() && v >= 0.0
}

fn check_hidden(key: &str, widths: &[i64]) -> Result<(), Invalid> {
    if let Some(w) = widths.iter().find(|&&w| w <= 0) {
        return invalid(key, format!("`{key}` widths must be at least 1, got {w} in {widths:?}"));
    }
    Ok(())
}

/// Names and run ids go into folder names: keep them to a portable alphabet.
fn check_name(name: &str) -> Result<(), &'static str> {
    if name.is_empty() || name.len() > 64 {
        return Err("must be 1-64 characters");
    }
    if !name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-')) {
        return Err("may hold only letters, digits, `.`, `_` and `-`");
    }
    if !name.chars().next().is_some_and(|c| c.is_ascii_alphanumeric()) {
        return Err("must start with a letter or digit");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec_err(toml: &str) -> SpecError {
        RunSpec::from_toml_str(toml, "<test>").unwrap_err()
    }

    /// The error names each key, in backticks.
    fn assert_names(err: &SpecError, keys: &[&str]) {
        let msg = err.to_string();
        for k in keys {
            assert!(msg.contains(&format!("`{k}`")), "error should name `{k}`: {msg}");
        }
    }

    #[test]
    fn presets_parse_and_validate() {
        let main = default_run_spec();
        assert_eq!(main.name, "default");
        assert_eq!(main.action_mode, ActionModeName::Residual);
        assert_eq!(main.eval.episodes, 1000);
        let small = small_run_spec();
        assert_eq!(small.name, "small");
        assert_eq!(small.phases, Phase::ALL.to_vec());
        assert_eq!(small.cluster.actors, 1);
        let thesis = thesis_run_spec();
        assert_eq!(thesis.airl.total_timesteps_pick, 600_000);
        assert_eq!(thesis.airl.total_timesteps_place, 2_250_000);
        assert_eq!(thesis.stage2.total_timesteps, 2_750_000);
        assert_eq!(thesis.eval.episodes, 1000);
        for name in PRESETS {
            RunSpec::load(name).unwrap();
        }
    }

    #[test]
    fn thesis_preset_is_the_builtin_defaults() {
        // Keeps `assets/runs/thesis.toml`, the `Default` impls and docs/runs.md telling one story.
        let thesis = thesis_run_spec();
        let defaults = RunSpec::from_toml_str("name = \"thesis\"", "<test>").unwrap();
        assert_eq!(thesis, defaults);
    }

    #[test]
    fn defaults_of_the_brief() {
        let s = RunSpec::from_toml_str("name = \"x\"", "<test>").unwrap();
        assert_eq!(s.observation_layout, ObsLayoutName::ThesisTarget);
        assert_eq!(s.scenario.of(Phase::AirlPick), "smooth");
        assert_eq!(s.scenario.of(Phase::Stage2), "worn");
        assert_eq!((s.cluster.actors, s.cluster.transport, s.cluster.mode), (1, TransportKind::Iceoryx2, SyncMode::Sync));
        assert_eq!(s.cluster.policy_lag_limit(), 0);
        assert_eq!((s.airl.demo_batch_size, s.airl.n_disc_updates_per_round, s.airl.gen_replay_buffer_capacity), (256, 1, 50_000));
        assert_eq!((s.ppo.n_steps, s.ppo.batch_size, s.ppo.n_epochs), (2048, 256, 10));
        assert_eq!((s.ppo.gamma, s.ppo.gae_lambda, s.ppo.clip_range), (0.99, 0.95, 0.2));
        assert_eq!(s.stage2.w_env, 1.0);
    }

    #[test]
    fn round_trips_through_toml_and_json() {
        for spec in [small_run_spec(), thesis_run_spec()] {
            let toml = spec.to_toml();
            assert_eq!(RunSpec::from_toml_str(&toml, "<toml>").unwrap(), spec, "{toml}");
            let json = spec.to_json();
            assert_eq!(RunSpec::from_json_str(&json, "<json>").unwrap(), spec, "{json}");
            assert_eq!(RunSpec::from_str_auto(&json, "<auto>").unwrap(), spec);
        }
        // Optional fields and the linear schedule survive too.
        let mut spec = small_run_spec();
        spec.ppo.learning_rate = LearningRate::Linear(LinearRate { start: 3e-4, end: 0.0 });
        spec.ppo.target_kl = Some(0.02);
        spec.cluster.mode = SyncMode::Async;
        spec.cluster.max_policy_lag = Some(2);
        spec.cluster.transport = TransportKind::Grpc;
        spec.seeds.eval = Some(77);
        spec.phases = vec![Phase::Stage2, Phase::Eval];
        spec.from_run = Some("000001-small".into());
        spec.validate().unwrap();
        assert_eq!(RunSpec::from_toml_str(&spec.to_toml(), "<toml>").unwrap(), spec);
        assert_eq!(RunSpec::from_json_str(&spec.to_json(), "<json>").unwrap(), spec);
    }

    #[test]
    fn unknown_fields_are_named_with_their_path() {
        let e = spec_err("name = \"x\"\nbogus = 1");
        assert!(e.to_string().contains("bogus"), "{e}");
        let e = spec_err("name = \"x\"\n[ppo]\nnum_minibatches = 8");
        assert!(e.to_string().contains("ppo.num_minibatches"), "{e}");
        let e = spec_err("name = \"x\"\n[ppo.net]\nwidth = 8");
        assert!(e.to_string().contains("ppo.net.width"), "{e}");
        let e = RunSpec::from_json_str(r#"{"name": "x", "cluster": {"actor": 2}}"#, "<json>").unwrap_err();
        assert!(e.to_string().contains("cluster.actor"), "{e}");
        // A wrong type names its field too.
        let e = spec_err("name = \"x\"\n[ppo]\nn_steps = \"many\"");
        assert_eq!(e.key(), Some("ppo.n_steps"), "{e}");
        let e = spec_err("name = \"x\"\nphases = [\"demos\", \"train\"]");
        assert!(e.to_string().contains("phases"), "{e}");
        let e = spec_err("name = \"x\"\nobservation_layout = \"pixels\"");
        assert_eq!(e.key(), Some("observation_layout"), "{e}");
        let e = spec_err("name = \"x\"\n[scenario]\nstage3 = \"worn\"");
        assert!(e.to_string().contains("stage3"), "{e}");
    }

    #[test]
    fn overrides_set_dotted_keys_and_are_checked_as_a_file_is() {
        let sets = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let base = small_run_spec();
        let spec = base.with_overrides(&sets(&["ppo.learning_rate=1e-4", "seeds.base=3", "observation_layout=vision", "scenario.eval=harsh", "stage2.start_from=\"bc\""]), "small").unwrap();
        assert_eq!(spec.ppo.learning_rate, LearningRate::Constant(1e-4));
        assert_eq!(spec.seeds.base, 3);
        assert_eq!(spec.observation_layout, ObsLayoutName::Vision, "a bare word is a string");
        assert_eq!(spec.scenario.eval, "harsh");
        let mut back = spec.clone();
        (back.ppo.learning_rate, back.seeds.base, back.observation_layout, back.scenario.eval) =
            (base.ppo.learning_rate.clone(), base.seeds.base, base.observation_layout, base.scenario.eval.clone());
        back.stage2.start_from = base.stage2.start_from.clone();
        assert_eq!(back, base, "nothing else moved");
        assert_eq!(base.with_overrides(&[], "small").unwrap(), base);
        // An unknown key, a bad value and a malformed override are refused, naming the key.
        let e = base.with_overrides(&sets(&["ppo.lr=1"]), "small").unwrap_err();
        assert!(e.to_string().contains("ppo") && e.to_string().contains("lr") && e.to_string().contains("--set ppo.lr=1"), "{e}");
        let e = base.with_overrides(&sets(&["ppo.n_steps=many"]), "small").unwrap_err();
        assert_eq!(e.key(), Some("ppo.n_steps"), "{e}");
        let e = base.with_overrides(&sets(&["ppo.n_steps=0"]), "small").unwrap_err();
        assert!(matches!(e, SpecError::Invalid { .. }) && e.to_string().contains("n_steps"), "{e}");
        let e = base.with_overrides(&sets(&["seeds.base.x=1"]), "small").unwrap_err();
        assert_eq!(e.key(), Some("seeds.base"), "{e}");
        let e = base.with_overrides(&sets(&["ppo.learning_rate"]), "small").unwrap_err();
        assert!(e.to_string().contains("KEY=VALUE"), "{e}");
    }

    #[test]
    fn cross_field_errors_name_their_keys() {
        let cases: &[(&str, &[&str])] = &[
            ("[ppo]\nbatch_size = 300", &["ppo.batch_size", "ppo.n_steps", "cluster.actors", "cluster.workcells_per_actor"]),
            ("[cluster]\nworkcells_per_actor = 3\n[ppo]\nn_steps = 100\nbatch_size = 64", &["ppo.batch_size", "cluster.workcells_per_actor"]),
            ("phases = [\"demos\", \"airl-place\"]", &["phases"]),
            ("phases = [\"airl-pick\", \"demos\"]", &["phases"]),
            ("phases = []", &["phases"]),
            ("phases = [\"stage2\", \"eval\"]", &["from_run"]),
            ("from_run = \"000001-small\"", &["from_run"]),
            ("[cluster]\nmode = \"async\"", &["cluster.max_policy_lag", "cluster.mode"]),
            ("[cluster]\nmax_policy_lag = 2", &["cluster.max_policy_lag", "cluster.mode"]),
            ("[airl]\ngen_replay_buffer_capacity = 100", &["airl.gen_replay_buffer_capacity", "airl.demo_batch_size"]),
            ("[airl]\ntotal_timesteps_pick = 1000", &["airl.total_timesteps_pick", "ppo.n_steps"]),
            ("[stage2]\ntotal_timesteps = 10", &["stage2.total_timesteps", "ppo.n_steps"]),
            ("[stage2]\nw_env = 0.0\nw_airl_pick = 0.0\nw_airl_place = 0.0", &["stage2.w_env", "stage2.w_airl_pick"]),
            ("[demos]\npick_episodes = 0", &["demos.pick_episodes"]),
            ("[eval]\nepisodes = 0", &["eval.episodes"]),
            ("[ppo]\ngamma = 1.5", &["ppo.gamma"]),
            ("[ppo]\nlearning_rate = { start = 0.0, end = 0.0 }", &["ppo.learning_rate"]),
            ("[ppo]\ntarget_kl = -1.0", &["ppo.target_kl"]),
            ("[scenario]\nstage2 = \"muddy\"", &["scenario.stage2"]),
            ("[cluster]\nactors = 0", &["cluster.actors"]),
        ];
        let json = r#"{"name": "x", "seeds": {"base": 18446744073709551615}}"#;
        let err = RunSpec::from_json_str(json, "<json>").unwrap_err();
        assert_names(&err, &["seeds.base"]);
        for (body, keys) in cases {
            let err = spec_err(&format!("name = \"x\"\n{body}"));
            assert!(matches!(err, SpecError::Invalid { .. }), "{body}: {err}");
            assert_names(&err, keys);
        }
        let err = spec_err("name = \"no spaces\"");
        assert_names(&err, &["name"]);
        // A skipped phase's section is not held against the run.
        RunSpec::from_toml_str("name = \"x\"\nphases = [\"demos\"]\n[eval]\nepisodes = 0", "<test>").unwrap();
    }

    #[test]
    fn phase_seeds_are_distinct_stable_and_overridable() {
        let s = Seeds::default();
        let seeds: std::collections::BTreeSet<u64> = Phase::ALL.iter().map(|&p| s.of(p)).collect();
        assert_eq!(seeds.len(), 6);
        assert_eq!(s.of(Phase::Demos), Seeds::default().of(Phase::Demos));
        // Adding `bc` moved no other phase's seed (they are recorded in artifacts).
        assert_eq!(s.of(Phase::Eval), splitmix64(1 ^ 0x9E37_79B9_7F4A_7C15u64.wrapping_mul(5)));
        let s = Seeds { eval: Some(5), ..Seeds::default() };
        assert_eq!(s.of(Phase::Eval), 5);
    }

    #[test]
    fn files_by_extension() {
        let dir = tempfile::tempdir().unwrap();
        let t = dir.path().join("r.toml");
        std::fs::write(&t, small_run_spec().to_toml()).unwrap();
        assert_eq!(RunSpec::from_path(&t).unwrap(), small_run_spec());
        let j = dir.path().join("r.json");
        std::fs::write(&j, small_run_spec().to_json()).unwrap();
        assert_eq!(RunSpec::load(j.to_str().unwrap()).unwrap(), small_run_spec());
        let y = dir.path().join("r.yaml");
        std::fs::write(&y, "name: x").unwrap();
        assert!(matches!(RunSpec::from_path(&y), Err(SpecError::Format { .. })));
        let err = RunSpec::from_path(&dir.path().join("missing.toml")).unwrap_err();
        assert!(err.to_string().contains("missing.toml"), "{err}");
    }

    #[test]
    fn bc_or_airl_after_bc_may_be_left_out_and_nothing_else() {
        let with = RunSpec::from_toml_str("name = \"x\"\nphases = [\"demos\", \"bc\", \"airl-pick\"]", "<test>").unwrap();
        assert!(with.runs(Phase::Bc));
        let without = RunSpec::from_toml_str("name = \"x\"\nphases = [\"demos\", \"airl-pick\"]", "<test>").unwrap();
        assert!(!without.runs(Phase::Bc));
        let no_airl = RunSpec::from_toml_str("name = \"x\"\nphases = [\"demos\", \"bc\", \"stage2\", \"eval\"]\n[stage2]\nw_airl_pick = 0.0\nw_airl_place = 0.0", "<test>").unwrap();
        assert!(!no_airl.runs(Phase::AirlPick) && no_airl.runs(Phase::Stage2));
        // Without AIRL, a nonzero AIRL weight has no net to weigh.
        let err = spec_err("name = \"x\"\nphases = [\"demos\", \"bc\", \"stage2\"]");
        assert_names(&err, &["stage2.w_airl_pick"]);
        for bad in ["[\"demos\", \"airl-place\"]", "[\"demos\", \"stage2\"]", "[\"demos\", \"bc\", \"airl-place\"]"] {
            let err = spec_err(&format!("name = \"x\"\nphases = {bad}"));
            assert_names(&err, &["phases"]);
            assert!(err.to_string().contains("only `bc`, or the AIRL phases after `bc`, may be left out"), "{err}");
        }
        let err = spec_err("name = \"x\"\nphases = [\"demos\", \"bc\"]\n[bc]\nlog_std_init = [0.0]");
        assert_names(&err, &["bc.log_std_init"]);
        assert_eq!(small_run_spec().layout_name(), "sensing:scaled");
        assert_eq!(thesis_run_spec().layout_name(), "thesis+target");
    }

    /// The experiment specs docs/results.md cites (assets/runs/experiments) stay valid.
    #[test]
    fn the_experiment_specs_parse() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/runs/experiments");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let path = e.unwrap().path();
            if path.extension().is_some_and(|x| x == "toml") {
                RunSpec::from_path(&path).unwrap_or_else(|err| panic!("{}: {err}", path.display()));
                n += 1;
            }
        }
        assert!(n >= 4, "{n} specs in {}", dir.display());
    }

    #[test]
    fn demonstrator_noise_is_set_per_key_and_checked() {
        let s = RunSpec::from_toml_str("name = \"x\"\nphases = [\"demos\"]\n[demos.noise]\nnear_fraction = 1.0", "<test>").unwrap();
        assert_eq!(s.demos.noise, DemoNoiseSpec { near_fraction: Some(1.0), ..Default::default() });
        assert_eq!(RunSpec::from_toml_str(&s.to_toml(), "<round trip>").unwrap(), s);
        for (bad, key) in [("near_fraction = 1.5", "demos.noise.near_fraction"), ("action_sigma = [0.1, -0.1, 0.1, 0.1]", "demos.noise.action_sigma"), ("grip_sigma = -1.0", "demos.noise.grip_sigma")] {
            let err = spec_err(&format!("name = \"x\"\nphases = [\"demos\"]\n[demos.noise]\n{bad}"));
            assert_names(&err, &[key]);
        }
        let err = spec_err("name = \"x\"\n[demos.noise]\njitter = 1.0");
        assert!(err.to_string().contains("jitter"), "{err}");
        // The main job's demonstrator draws its correction as the clone's initial policy does.
        let main = default_run_spec();
        let sigma = main.demos.noise.action_sigma.expect("set in default.toml");
        for (s, l) in sigma.iter().zip(&main.bc.log_std_init) {
            assert!((s.ln() - l).abs() < 1e-3, "{sigma:?} vs {:?}", main.bc.log_std_init);
        }
        assert!(main.airl.learn_offset && main.eval.sensing_expert);
    }

    #[test]
    fn stage2_starts_from_a_policy_phase_only() {
        let s = RunSpec::from_toml_str("name = \"x\"\n[stage2]\nstart_from = \"bc\"", "<test>").unwrap();
        assert_eq!(s.stage2.start_from, Some(Phase::Bc));
        for bad in ["demos", "eval"] {
            let err = spec_err(&format!("name = \"x\"\n[stage2]\nstart_from = \"{bad}\""));
            assert_names(&err, &["stage2.start_from"]);
        }
        assert!(spec_err("name = \"x\"\n[stage2]\nstart_from = \"clone\"").to_string().contains("start_from"));
    }
}
