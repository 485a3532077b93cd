//! The phases of a run (ARCHITECTURE.md), each driven through the actors:
//!
//! - `demos`: actors run the expert with noise, one chunk per episode; the learner writes the
//!   pick and place datasets (`demos/{pick,place}.safetensors`).
//! - `bc` (optional): behaviour cloning on both datasets, in the learner (no actors): one policy
//!   for pick and place (`bc/policy.pt`), the warm start of every later phase.
//! - `airl-pick`, `airl-place`: AIRL rounds (imitation's order, as `crate::rounds`):
//!   actors roll out policy v; the discriminator service labels the rollout with the generator
//!   reward of its current net and stores it; PPO updates to v+1; the discriminator trains
//!   against v+1. Writes the policy, the reward net and checkpoints.
//! - `stage2`: PPO from the newest policy (with `bc`: bc -> airl-pick -> airl-place, one policy
//!   throughout; without it the thesis's protocol, the airl-pick policy) on
//!   r = w_env r_env + w_airl g_k(s) (the pick net while the stage flag is 0, the place net
//!   after), clipped to +-reward_clip (eq. 3.6).
//! - `eval`: deterministic episodes of the learned policy and of the expert on the same seeds.
//!
//! One module per phase (`demos`, `bc`, `airl`, `stage2`, `eval`) and the PPO round loop that
//! AIRL and stage 2 share (`rounds`); what they all work with (`RunCtx`) is here.

mod airl;
mod bc;
mod demos;
mod eval;
mod rounds;
mod stage2;

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use pnp_workcell::config::{EpisodeMode, WorkcellConfig};
use pnp_workcell::demos::{DemoNoise, DemoRecorder};
use pnp_workcell::eval::{EvalReport, Tally};
use pnp_workcell::task::obs;
use pnp_workcell::task::{StepInfo, ACT_DIM};
use pnp_common::assignment::{Assignment, EvalPolicy, Start, Work};
use pnp_common::dataset::{DemoDataset, DemoPhase, Episode, Outcome};
use pnp_common::runspec::{Phase, RunSpec, SyncMode};
use pnp_common::ObsLayout;
use crate::discriminator::DiscClient;
use pnp_learner::buffer::{EnvSteps, RolloutBuffer};
use crate::registry::RunStore;
use pnp_learner::spec::ppo_config;
use pnp_learner::{Ppo, UpdateStats};
use pnp_proto::chunk::StepFlags;
use pnp_proto::{LayoutHash, NetKind, RolloutChunk};
use tch::{Device, Kind, Tensor};

use super::actors::Actors;
use super::inbox::Inbox;
use super::progress::Progress;
use super::reward_versions::{staleness, RewardNetLedger};
use super::stage2_reward::{calibrate, Calibration, Weights};

/// How a phase ended.
pub enum PhaseEnd {
    Completed(serde_json::Value),
    Stopped,
}

/// What every phase of one run works with.
pub struct RunCtx<'a> {
    pub store: &'a RunStore,
    pub run_id: &'a str,
    pub spec: &'a RunSpec,
    pub layout: ObsLayout,
    pub hash: LayoutHash,
    pub actors: &'a Actors,
    pub inbox: &'a Inbox,
    pub stop: &'a dyn Fn() -> bool,
    pub progress: &'a Progress,
    pub disc_url: &'a str,
    /// The CA to trust for TLS to the discriminator, if it serves TLS.
    pub disc_ca: Option<&'a Path>,
    pub token: Option<String>,
    /// Run-wide policy version: counts up across phases, so no actor mistakes an old blob.
    pub policy_version: u64,
    pub log: Option<pnp_telemetry::RunLog>,
    pub metrics: &'a super::LearnerMetrics,
    /// A PPO checkpoint every this many updates (and at the end of a phase and on stop).
    pub checkpoint_every: u64,
    /// Where PPO and behaviour cloning run. Stage 2's frozen reward nets label on the CPU.
    pub device: Device,
}

impl RunCtx<'_> {
    fn env_config(&self, phase: Phase) -> anyhow::Result<WorkcellConfig> {
        let mut cfg = WorkcellConfig::scenario(self.spec.scenario.of(phase)).with_context(|| format!("scenario of phase {}", phase.as_str()))?;
        cfg.task.obs_layout = self.layout.name.clone();
        cfg.motion.action_mode = self.spec.action_mode.into();
        cfg.task.episode_mode = match phase {
            Phase::Demos | Phase::Bc | Phase::AirlPick | Phase::AirlPlace => EpisodeMode::FixedHorizon,
            Phase::Stage2 | Phase::Eval => EpisodeMode::TerminateOnSuccess,
        };
        Ok(cfg)
    }

    fn assignment(&self, phase: Phase, cfg: &WorkcellConfig, work: Work) -> Assignment {
        Assignment {
            run_id: self.run_id.to_string(),
            phase,
            epoch: 0,
            layout: self.layout.name.clone(),
            layout_hash: self.layout.hash(),
            env_config: serde_json::to_value(cfg).expect("config serializes"),
            work,
        }
    }

    /// Where a phase's artifacts are: this run, or the `from_run` chain.
    fn source_of(&self, phase: Phase) -> anyhow::Result<String> {
        Ok(self.store.registry.phase_source(self.run_id, phase)?.id)
    }

    fn load(&self, phase: Phase, name: &str) -> anyhow::Result<Vec<u8>> {
        let src = self.source_of(phase)?;
        Ok(self.store.load(&src, name)?)
    }

    fn has(&self, name: &str) -> anyhow::Result<bool> {
        Ok(self.store.artifacts.manifest(self.run_id)?.get(name).is_some())
    }

    fn scalars(&mut self, phase: Phase, step: i64, values: &[(&str, f64)]) {
        if let Some(log) = &mut self.log {
            let tagged: Vec<(String, f64)> = values.iter().map(|(k, v)| (format!("{}/{k}", phase.as_str()), *v)).collect();
            let refs: Vec<(&str, f64)> = tagged.iter().map(|(k, v)| (k.as_str(), *v)).collect();
            if let Err(e) = log.scalars(step, &refs).and_then(|_| log.flush()) {
                tracing::warn!(error = %e, "writing the run's scalars");
            }
        }
    }

    fn policy_blob(&mut self, ppo: &Ppo) -> anyhow::Result<Vec<u8>> {
        self.policy_version += 1;
        Ok(pnp_proto::weights::encode(NetKind::Policy, self.hash, self.policy_version, &ppo.encode_nets(&self.layout)?)?)
    }
}

pub fn run_phase(ctx: &mut RunCtx, phase: Phase) -> anyhow::Result<PhaseEnd> {
    match phase {
        Phase::Demos => demos::demos(ctx),
        Phase::Bc => bc::bc(ctx),
        Phase::AirlPick => airl::airl(ctx, DemoPhase::Pick),
        Phase::AirlPlace => airl::airl(ctx, DemoPhase::Place),
        Phase::Stage2 => stage2::stage2(ctx),
        Phase::Eval => eval::eval(ctx),
    }
}

/// Episode chunks 0..n in index order, or `None` when the run was asked to stop.
fn collect_episodes(ctx: &RunCtx, n: u64, what: &str) -> anyhow::Result<Option<Vec<RolloutChunk>>> {
    let mut got: Vec<Option<RolloutChunk>> = vec![None; n as usize];
    let mut done = 0u64;
    let mut last_sweep = Instant::now();
    while done < n {
        if (ctx.stop)() {
            ctx.metrics.dropped_chunks.inc_by("run_stopped", done);
            return Ok(None);
        }
        if let Some(c) = ctx.inbox.recv(Duration::from_millis(100)) {
            ctx.metrics.chunks_received.inc();
            let i = c.meta.sequence;
            if c.meta.policy_version != 0 {
                // A training round's chunk (episodes carry version 0): an actor finished a
                // round of the phase before while this one was handed out.
                ctx.metrics.dropped_chunks.inc_by("stale", 1);
            } else if i < n && got[i as usize].is_none() && ctx.actors.episode_done(i) {
                got[i as usize] = Some(c);
                done += 1;
                ctx.progress.episodes(what, done, n);
            } else {
                ctx.metrics.dropped_chunks.inc_by("duplicate_episode", 1);
            }
        }
        if last_sweep.elapsed() > Duration::from_millis(250) {
            ctx.actors.sweep();
            if let Some((i, n)) = ctx.actors.failing_episode() {
                anyhow::bail!("{what}: episode {i} was started {n} times and never finished (its actor failed or died while running it each time; the actor's log names the error)");
            }
            last_sweep = Instant::now();
        }
    }
    ctx.metrics.chunks_used.inc_by(n);
    Ok(Some(got.into_iter().map(|c| c.expect("all done")).collect()))
}

/// Sends the policy's weights to every actor, and tells the actor registry the version.
fn publish(ctx: &RunCtx, blob: &[u8]) -> anyhow::Result<()> {
    let expect = pnp_proto::WeightExpect { kind: NetKind::Policy, layout_hash: ctx.hash, max_bytes: pnp_proto::weights::DEFAULT_MAX_WEIGHT_BYTES };
    ctx.inbox.publish_weights(blob, &expect)?;
    ctx.actors.set_latest_policy(ctx.policy_version);
    Ok(())
}
