//! The phases of a run (ARCHITECTURE.md), each driven through the actors:
//!
//! - `demos`: actors run the expert with noise, one chunk per episode; the learner writes the
//!   pick and place datasets (`demos/{pick,place}.safetensors`).
//! - `bc` (optional): behaviour cloning on both datasets, in the learner (no actors): one policy
//!   for pick and place (`bc/policy.pt`), the warm start of every later phase.
//! - `airl-pick`, `airl-place`: AIRL rounds (imitation's order, discriminator/src/rounds.rs):
//!   actors roll out policy v; the discriminator service labels the rollout with the generator
//!   reward of its current net and stores it; PPO updates to v+1; the discriminator trains
//!   against v+1. Writes the policy, the reward net and checkpoints.
//! - `stage2`: PPO from the newest policy (with `bc`: bc -> airl-pick -> airl-place, one policy
//!   throughout; without it the thesis's protocol, the airl-pick policy) on r = w_env r_env + w_airl g_k(s) (the pick net
//!   while the stage flag is 0, the place net after), clipped to +-reward_clip (eq. 3.6).
//! - `eval`: deterministic episodes of the learned policy and of the expert on the same seeds.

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
        Phase::Demos => demos(ctx),
        Phase::Bc => bc(ctx),
        Phase::AirlPick => airl(ctx, DemoPhase::Pick),
        Phase::AirlPlace => airl(ctx, DemoPhase::Place),
        Phase::Stage2 => stage2(ctx),
        Phase::Eval => eval(ctx),
    }
}

// ---------------------------------------------------------------------------------------------
// demos

fn demos(ctx: &mut RunCtx) -> anyhow::Result<PhaseEnd> {
    let cfg = ctx.env_config(Phase::Demos)?;
    let seed = ctx.spec.seeds.of(Phase::Demos);
    let mut summary = serde_json::Map::new();
    for (dp, n, offset) in [(DemoPhase::Pick, ctx.spec.demos.pick_episodes, 0u64), (DemoPhase::Place, ctx.spec.demos.place_episodes, 1 << 32)] {
        let name = format!("demos/{}.safetensors", dp.as_str());
        if ctx.has(&name)? {
            continue;
        }
        let seed = seed.wrapping_add(offset);
        let n = n as u64;
        let noise = ctx.spec.demos.noise.clone();
        ctx.actors.assign(ctx.assignment(Phase::Demos, &cfg, Work::Expert { demo_phase: dp, seed, episodes: n, noise: noise.clone() }), n);
        let Some(chunks) = collect_episodes(ctx, n, &format!("demos {}", dp.as_str()))? else { return Ok(PhaseEnd::Stopped) };
        let rec = DemoRecorder::new(cfg.clone(), dp, DemoNoise::default().with(&noise))?;
        let mut data = DemoDataset::new(rec.meta(seed))?;
        let (d, horizon) = (ctx.layout.dim(), rec.horizon());
        let (mut succ, mut total) = (0, 0);
        for (i, c) in chunks.iter().enumerate() {
            let t = c.rewards.len();
            if t != horizon {
                bail!("demonstration {i} has {t} steps, the horizon is {horizon}");
            }
            let mut obs = c.obs.clone();
            obs.extend_from_slice(&c.next_obs[(t - 1) * d..]);
            // The stage after the last step: the expert holds still over the final steps of a
            // demonstration, so it equals the stage before it.
            let mut stage = c.stage.clone();
            stage.push(*c.stage.last().expect("steps"));
            let last = StepFlags(*c.flags.last().expect("steps"));
            let outcome = Outcome { picked: last.has(StepFlags::PICKED), placed: last.has(StepFlags::PLACED), seated: last.has(StepFlags::SEATED) };
            succ += match dp {
                DemoPhase::Pick => outcome.picked,
                DemoPhase::Place => outcome.seated,
            } as u32;
            total += 1;
            data.push_episode(Episode { seed: seed.wrapping_add(i as u64), obs: &obs, acts: &c.actions, rewards: &c.rewards, stage: &stage, terminated: false, outcome })?;
        }
        ctx.store.save(ctx.run_id, Some(Phase::Demos), &name, &data.to_bytes())?;
        summary.insert(format!("{}_episodes", dp.as_str()), total.into());
        summary.insert(format!("{}_success", dp.as_str()), (succ as f64 / total.max(1) as f64).into());
        tracing::info!(run = ctx.run_id, file = %name, episodes = total, "demonstrations saved");
    }
    Ok(PhaseEnd::Completed(summary.into()))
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

// ---------------------------------------------------------------------------------------------
// bc

fn bc(ctx: &mut RunCtx) -> anyhow::Result<PhaseEnd> {
    let mut data = pnp_learner::bc::BcData::default();
    for name in ["demos/pick.safetensors", "demos/place.safetensors"] {
        let bytes = ctx.load(Phase::Demos, name)?;
        data.add(&DemoDataset::from_bytes(&bytes, Path::new(name), Some(&ctx.layout))?);
    }
    let seed = ctx.spec.seeds.of(Phase::Bc);
    let mut ppo = Ppo::new(ppo_config(ctx.spec), ctx.layout.dim(), ACT_DIM, seed, 0, ctx.device)?;
    let b = ctx.spec.bc.clone();
    let env = ctx.env_config(Phase::Bc)?;
    let fits = b.dagger_rounds as u64 + 1;
    ctx.progress.episodes("bc", 0, fits);
    let t0 = Instant::now();
    let report = crate::bc::clone_with_dagger(&mut ppo, data, &b, &env, seed, |r| ctx.progress.episodes("bc", r as u64 + 1, fits))?;
    ctx.store.save(ctx.run_id, Some(Phase::Bc), "bc/policy.pt", &ppo.encode_policy_file(&ctx.layout, ctx.spec.action_mode.as_str())?)?;
    let stats = &report.last_fit;
    let mut scalars: Vec<(String, f64)> = vec![("train_mse".into(), stats.train_mse)];
    for (i, (m, l)) in stats.validation_mse.iter().zip(&stats.log_std).enumerate() {
        scalars.push((format!("validation_mse_{i}"), *m));
        scalars.push((format!("log_std_{i}"), *l));
    }
    for (i, r) in report.dagger.iter().enumerate() {
        scalars.push((format!("dagger_{i}_picked"), r.picked as f64 / r.episodes.max(1) as f64));
        scalars.push((format!("dagger_{i}_seated"), r.seated as f64 / r.episodes.max(1) as f64));
    }
    let refs: Vec<(&str, f64)> = scalars.iter().map(|(k, v)| (k.as_str(), *v)).collect();
    ctx.scalars(Phase::Bc, b.gradient_steps as i64, &refs);
    tracing::info!(run = ctx.run_id, transitions = stats.transitions, train_mse = stats.train_mse, secs = t0.elapsed().as_secs_f64(), "behaviour cloning done");
    let mut summary = serde_json::to_value(&report)?;
    summary["wall_s"] = t0.elapsed().as_secs_f64().into();
    Ok(PhaseEnd::Completed(summary))
}

// ---------------------------------------------------------------------------------------------
// PPO phases: the round loop shared by AIRL and stage 2

/// How a phase labels a rollout's rewards and what it does after each PPO update.
trait Rewards {
    /// Per chunk, one reward per step, and the reward net they come from.
    fn label(&mut self, ctx: &RunCtx, chunks: &[RolloutChunk], policy_blob: &[u8]) -> anyhow::Result<Labels>;
    /// After the update that produced `policy_blob`; returns diagnostics to log.
    fn after_update(&mut self, ctx: &RunCtx, policy_blob: &[u8]) -> anyhow::Result<Vec<(String, f64)>>;
    /// The reward net in force now (0: none, or frozen nets).
    fn reward_net_version(&self) -> u64 {
        0
    }
}

/// A round's rewards: per chunk, one per step; and the version of the net that labelled them.
struct Labels {
    rewards: Vec<Vec<f32>>,
    reward_net_version: u64,
}

struct Training {
    phase: Phase,
    total: u64,
    start: Start,
    /// The policy file a fresh phase starts from, and whether it is a behaviour-cloning warm
    /// start (whose first updates fit only the value net).
    init: Option<WarmStart>,
}

struct WarmStart {
    name: String,
    bytes: Vec<u8>,
    from_bc: bool,
}

/// The policy a PPO phase starts from. With `bc` in the run's lineage every phase continues
/// the newest policy (one policy for pick and place); without it, the thesis's protocol: AIRL
/// phases from scratch, stage 2 from the airl-pick policy.
fn warm_start(ctx: &RunCtx, phase: Phase) -> anyhow::Result<Option<WarmStart>> {
    let has_bc = ctx.source_of(Phase::Bc).is_ok();
    let chosen = ctx.spec.stage2.start_from.filter(|_| phase == Phase::Stage2).map(|p| [p]);
    let candidates: &[Phase] = match (phase, has_bc) {
        _ if chosen.is_some() => chosen.as_ref().expect("checked"),
        (Phase::AirlPick, true) => &[Phase::Bc],
        (Phase::AirlPlace, true) => &[Phase::AirlPick, Phase::Bc],
        (Phase::Stage2, true) => &[Phase::AirlPlace, Phase::AirlPick, Phase::Bc],
        (Phase::Stage2, false) => &[Phase::AirlPick],
        _ => &[],
    };
    for &p in candidates {
        if ctx.source_of(p).is_err() {
            continue;
        }
        let name = format!("{}/policy.pt", p.as_str());
        let bytes = ctx.load(p, &name).with_context(|| format!("the policy {phase} starts from"))?;
        return Ok(Some(WarmStart { name, bytes, from_bc: has_bc }));
    }
    if let Some([p]) = chosen {
        bail!("`stage2.start_from` is {}, and this run's lineage has no {} policy", p.as_str(), p.as_str());
    }
    if phase == Phase::Stage2 {
        bail!("stage2 needs a policy to start from (airl-pick's, or bc's), and this run's lineage has none");
    }
    Ok(None)
}

fn checkpoint_prefix(phase: Phase) -> String {
    format!("{}/ppo-", phase.as_str())
}

/// The phase's newest checkpoint that loads, newest first. A damaged one (its SHA-256, or a
/// file that does not parse) is set aside, kept under a `.damaged-*` name and logged, and the
/// next older one is tried: damage costs the updates since the checkpoint before it, not the run.
fn newest_intact_checkpoint(ctx: &RunCtx, phase: Phase) -> anyhow::Result<Option<Ppo>> {
    let prefix = checkpoint_prefix(phase);
    // Sorted by name, and so by update count (zero-padded).
    let mut names: Vec<String> = ctx.store.artifacts.manifest(ctx.run_id)?.entries().into_iter().map(|e| e.name).filter(|n| n.starts_with(&prefix)).collect();
    while let Some(name) = names.pop() {
        let loaded = ctx.store.load(ctx.run_id, &name).map_err(anyhow::Error::from).and_then(|bytes| Ok(Ppo::load_checkpoint_bytes(Path::new(&name), &bytes, &ctx.layout, ctx.device)?));
        match loaded {
            Ok(ppo) => {
                tracing::info!(run = ctx.run_id, checkpoint = %name, steps = ppo.counters.num_timesteps, "resuming from checkpoint");
                return Ok(Some(ppo));
            }
            Err(e) => {
                let aside = ctx.store.set_aside(ctx.run_id, &name)?;
                let kept = aside.map_or("its file was gone".to_string(), |p| format!("kept as {}", p.display()));
                tracing::warn!(run = ctx.run_id, checkpoint = %name, error = format!("{e:#}"), "a damaged checkpoint was set aside ({kept}); trying the one before it");
            }
        }
    }
    Ok(None)
}

/// Runs PPO rounds through the actors until `total` steps; resumes from the phase's newest
/// intact checkpoint. Returns the trained agent, or `None` when stopped (after a checkpoint).
fn train_rounds(ctx: &mut RunCtx, t: Training, rewards: &mut dyn Rewards) -> anyhow::Result<Option<(Ppo, serde_json::Value)>> {
    let phase = t.phase;
    let cfg = ppo_config(ctx.spec);
    cfg.validate().map_err(|e| anyhow::anyhow!("PPO config: {e}"))?;
    if cfg.normalize_obs || cfg.normalize_reward {
        bail!("`ppo.normalize_obs` and `ppo.normalize_reward` are not supported by the service yet (actors would need the statistics)");
    }
    let mut ppo = match newest_intact_checkpoint(ctx, phase)? {
        Some(ppo) => ppo,
        None => {
            let mut ppo = Ppo::new(cfg.clone(), ctx.layout.dim(), ACT_DIM, ctx.spec.seeds.of(phase), t.total, ctx.device)?;
            if let Some(w) = &t.init {
                ppo.load_nets_bytes(Path::new(&w.name), &w.bytes, &ctx.layout)?;
                tracing::info!(run = ctx.run_id, phase = phase.as_str(), from = %w.name, "warm start");
            }
            ppo
        }
    };
    let warmup = if t.init.as_ref().is_some_and(|w| w.from_bc) { ctx.spec.bc.value_warmup_updates } else { 0 };
    let env = ctx.env_config(phase)?;
    let k = ctx.spec.cluster.workcells_per_actor as u32;
    let sync = ctx.spec.cluster.mode == SyncMode::Sync;
    let max_lag = if sync { 0 } else { ctx.spec.cluster.max_policy_lag.unwrap_or(1) };
    let work = Work::Train { seed: ctx.spec.seeds.of(phase), rollout_steps: cfg.num_steps as u32, workcells: k, sync, start: t.start, noise_correlation: ctx.spec.ppo.noise_correlation };
    ctx.actors.assign(ctx.assignment(phase, &env, work), 0);
    let mut blob = ctx.policy_blob(&ppo)?;
    publish(ctx, &blob)?;
    let mut ledger = RewardNetLedger::default();
    ledger.record(ctx.policy_version, rewards.reward_net_version());
    let mut stale_total = 0u64;
    let mut last: Option<UpdateStats> = None;
    let (mut episodes, mut successes) = (0u64, 0u64);
    let t0 = Instant::now();
    let mut busy_total = 0.0;
    let steps0 = ppo.counters.num_timesteps;
    while ppo.counters.num_timesteps < t.total {
        let t_wait = Instant::now();
        let Some(mut chunks) = gather_round(ctx, cfg.num_envs, cfg.num_steps, max_lag, &blob)? else {
            save_checkpoint(ctx, phase, &ppo)?;
            return Ok(None);
        };
        for c in &chunks {
            for f in &c.flags {
                let f = StepFlags(*f);
                if f.has(StepFlags::TERMINATED) || f.has(StepFlags::TRUNCATED) {
                    episodes += 1;
                    successes += match phase {
                        Phase::AirlPick => f.has(StepFlags::PICKED),
                        _ => f.has(StepFlags::SEATED),
                    } as u64;
                }
            }
        }
        let wait_s = t_wait.elapsed().as_secs_f64();
        let t_busy = Instant::now();
        ledger.stamp(&mut chunks);
        let Labels { rewards: labels, reward_net_version: labelled_by } = rewards.label(ctx, &chunks, &blob)?;
        let stale = staleness(&chunks, labelled_by);
        stale_total += stale.stale_transitions;
        ctx.metrics.stale_labelled.inc_by(stale.stale_transitions);
        let label_s = t_busy.elapsed().as_secs_f64();
        let mut buf = assemble(&ppo, &chunks, &labels);
        ppo.counters.num_timesteps += buf.len() as u64;
        ppo.compute_advantages(&mut buf);
        ppo.freeze_policy = ppo.counters.num_updates < warmup;
        let stats = ppo.update(&buf);
        ppo.freeze_policy = false;
        blob = ctx.policy_blob(&ppo)?;
        publish(ctx, &blob)?;
        let update_s = t_busy.elapsed().as_secs_f64() - label_s;
        let mut diag = rewards.after_update(ctx, &blob)?;
        ledger.record(ctx.policy_version, rewards.reward_net_version());
        ledger.forget_before(ctx.policy_version.saturating_sub(max_lag));
        let busy_s = t_busy.elapsed().as_secs_f64();
        busy_total += busy_s;
        let lag = chunks.iter().map(|c| (ctx.policy_version - 1).saturating_sub(c.meta.policy_version) as f64).sum::<f64>() / chunks.len() as f64;
        let sps = (ppo.counters.num_timesteps - steps0) as f64 / t0.elapsed().as_secs_f64().max(1e-9);
        diag.extend([
            ("policy_loss".into(), stats.policy_loss),
            ("value_loss".into(), stats.value_loss),
            ("entropy".into(), stats.entropy),
            ("approx_kl".into(), stats.approx_kl),
            ("clip_fraction".into(), stats.clip_fraction),
            ("explained_variance".into(), stats.explained_variance),
            ("mean_env_reward".into(), chunks.iter().flat_map(|c| c.rewards.iter()).map(|r| *r as f64).sum::<f64>() / buf.len() as f64),
            ("mean_labelled_reward".into(), labels.iter().flatten().map(|r| *r as f64).sum::<f64>() / buf.len() as f64),
            ("success_rate".into(), if episodes == 0 { f64::NAN } else { successes as f64 / episodes as f64 }),
            ("env_steps_per_s".into(), sps),
            ("policy_lag".into(), lag),
            ("reward_net_lag".into(), stale.mean_lag),
            ("stale_labelled_transitions".into(), stale.stale_transitions as f64),
            // Where a round's time goes: waiting for the actors' chunks, labelling rewards,
            // the PPO update, the rest (discriminator training, publishing).
            ("time/wait_s".into(), wait_s),
            ("time/label_s".into(), label_s),
            ("time/update_s".into(), update_s),
            ("time/after_update_s".into(), busy_s - label_s - update_s),
            ("learner_busy_fraction".into(), busy_total / t0.elapsed().as_secs_f64().max(1e-9)),
        ]);
        let refs: Vec<(&str, f64)> = diag.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        ctx.scalars(phase, ppo.counters.num_timesteps as i64, &refs);
        ctx.metrics.observe_update(&diag, ctx.policy_version);
        ctx.progress.update(phase, ppo.counters.num_timesteps, ppo.counters.num_updates, ctx.policy_version, sps, lag, &diag);
        last = Some(stats);
        if ppo.counters.num_updates % ctx.checkpoint_every == 0 {
            save_checkpoint(ctx, phase, &ppo)?;
        }
        if (ctx.stop)() {
            save_checkpoint(ctx, phase, &ppo)?;
            return Ok(None);
        }
    }
    save_checkpoint(ctx, phase, &ppo)?;
    ctx.store.save(ctx.run_id, Some(phase), &format!("{}/policy.pt", phase.as_str()), &ppo.encode_policy_file(&ctx.layout, ctx.spec.action_mode.as_str())?)?;
    let summary = serde_json::json!({
        "env_steps": ppo.counters.num_timesteps,
        "updates": ppo.counters.num_updates,
        "policy_version": ctx.policy_version,
        "episodes": episodes,
        "stale_labelled_transitions": stale_total,
        "success_rate": if episodes == 0 { serde_json::Value::Null } else { (successes as f64 / episodes as f64).into() },
        "last_update": last,
    });
    Ok(Some((ppo, summary)))
}

fn publish(ctx: &RunCtx, blob: &[u8]) -> anyhow::Result<()> {
    let expect = pnp_proto::WeightExpect { kind: NetKind::Policy, layout_hash: ctx.hash, max_bytes: pnp_proto::weights::DEFAULT_MAX_WEIGHT_BYTES };
    ctx.inbox.publish_weights(blob, &expect)?;
    ctx.actors.set_latest_policy(ctx.policy_version);
    Ok(())
}

fn save_checkpoint(ctx: &RunCtx, phase: Phase, ppo: &Ppo) -> anyhow::Result<()> {
    let name = format!("{}{:06}.ckpt", checkpoint_prefix(phase), ppo.counters.num_updates);
    if ctx.has(&name)? {
        return Ok(());
    }
    ctx.store.save(ctx.run_id, Some(phase), &name, &ppo.checkpoint_bytes(&ctx.layout)?)?;
    Ok(())
}

/// One round's chunks: in sync mode one per workcell of every live actor, all of the current
/// policy version; in async mode `num_envs` chunks at most `max_lag` versions old. Stale chunks
/// are dropped and counted. Sorted by (actor, workcell) so one actor gives the same buffer
/// every time. `None` when the run is asked to stop.
fn gather_round(ctx: &RunCtx, num_envs: usize, steps: usize, max_lag: u64, blob: &[u8]) -> anyhow::Result<Option<Vec<RolloutChunk>>> {
    let current = ctx.policy_version;
    let k = ctx.spec.cluster.workcells_per_actor;
    let mut got: std::collections::BTreeMap<(u32, u32), RolloutChunk> = Default::default();
    let mut last_sweep = Instant::now();
    let mut live = ctx.actors.sweep();
    // Every chunk taken here is used or counted as dropped, with its reason.
    let dropped = |reason: &str, n: usize| ctx.metrics.dropped_chunks.inc_by(reason, n as u64);
    loop {
        if (ctx.stop)() {
            dropped("run_stopped", got.len());
            return Ok(None);
        }
        let complete = if max_lag == 0 {
            !live.is_empty() && live.iter().all(|a| (0..k as u32).all(|j| got.contains_key(&(*a, j))))
        } else {
            got.len() >= num_envs
        };
        if complete {
            let mut chunks: Vec<RolloutChunk> = got.into_values().collect();
            if max_lag == 0 {
                let n = chunks.len();
                chunks.retain(|c| live.contains(&c.meta.actor_id));
                dropped("actor_dropped", n - chunks.len());
            }
            if chunks.len() > num_envs {
                dropped("over_round", chunks.len() - num_envs);
                chunks.truncate(num_envs);
            }
            ctx.metrics.chunks_used.inc_by(chunks.len() as u64);
            return Ok(Some(chunks));
        }
        if let Some(c) = ctx.inbox.recv(Duration::from_millis(50)) {
            ctx.metrics.chunks_received.inc();
            let stale = c.meta.policy_version + max_lag < current || c.meta.policy_version > current;
            if c.rewards.len() != steps {
                dropped("wrong_length", 1);
            } else if stale {
                dropped("stale", 1);
            } else if got.insert((c.meta.actor_id, c.meta.env_index), c).is_some() {
                // A newer chunk of the same workcell (async): the round takes the newest.
                dropped("superseded", 1);
            }
        }
        if last_sweep.elapsed() > Duration::from_millis(250) {
            live = ctx.actors.sweep();
            last_sweep = Instant::now();
            ctx.metrics.observe_actors(ctx.actors, ctx.inbox);
            if ctx.actors.take_joined() {
                publish(ctx, blob)?;
            }
        }
    }
}

/// A time-major rollout buffer from per-workcell chunks, with the learner's value estimates,
/// the chunks' behaviour log-probabilities and the round's reward labels (the environment's
/// rewards stay visible next to them).
fn assemble(ppo: &Ppo, chunks: &[RolloutChunk], rewards: &[Vec<f32>]) -> RolloutBuffer {
    let values: Vec<Vec<f32>> = chunks.iter().map(|c| ppo.predict_values(&c.obs)).collect();
    let flag = |c: &RolloutChunk, f: u8| -> Vec<bool> { c.flags.iter().map(|&x| StepFlags(x).has(f)).collect() };
    let ends: Vec<(Vec<bool>, Vec<bool>)> = chunks.iter().map(|c| (flag(c, StepFlags::TERMINATED), flag(c, StepFlags::TRUNCATED))).collect();
    let steps: Vec<EnvSteps> = chunks
        .iter()
        .enumerate()
        .map(|(j, c)| EnvSteps {
            obs: &c.obs,
            next_obs: &c.next_obs,
            actions: &c.actions,
            log_probs: &c.log_probs,
            values: &values[j],
            rewards: &rewards[j],
            env_rewards: &c.rewards,
            terminated: &ends[j].0,
            truncated: &ends[j].1,
        })
        .collect();
    RolloutBuffer::from_env_steps(&steps, ppo.obs_dim(), ppo.act_dim())
}

// ---------------------------------------------------------------------------------------------
// AIRL

struct AirlRewards {
    disc: DiscClient,
    kind: DemoPhase,
    reward_net_version: u64,
    /// What OpenPhase needs, to reopen the phase on a restarted discriminator.
    demos: Vec<u8>,
    seed: u64,
}

impl AirlRewards {
    /// Calls `f`; a discriminator that restarted (the phase is not open there any more) gets
    /// the phase reopened, resuming from its checkpoint, and `f` is called again.
    fn call<T>(&mut self, ctx: &RunCtx, what: &str, mut f: impl FnMut(&mut DiscClient) -> anyhow::Result<T>) -> anyhow::Result<T> {
        match retry(ctx, what, || f(&mut self.disc)) {
            Err(e) if not_open(&e) => {
                tracing::warn!(run = ctx.run_id, "the discriminator lost the phase (restarted?); reopening it");
                let (kind, seed, demos) = (self.kind, self.seed, &self.demos);
                let info = retry(ctx, "reopening the discriminator phase", || self.disc.open_phase(ctx.run_id, kind, ctx.hash, &ctx.spec.airl, ctx.spec.ppo.gamma, seed, demos))?;
                tracing::info!(resumed = info.resumed, reward_net_version = info.reward_net_version, "discriminator phase reopened");
                retry(ctx, what, || f(&mut self.disc))
            }
            r => r,
        }
    }
}

fn not_open(e: &anyhow::Error) -> bool {
    e.chain().any(|c| c.downcast_ref::<crate::discriminator::DiscClientError>().is_some_and(|d| d.phase_not_open))
}

impl Rewards for AirlRewards {
    fn label(&mut self, ctx: &RunCtx, chunks: &[RolloutChunk], policy_blob: &[u8]) -> anyhow::Result<Labels> {
        let encoded = chunks.iter().map(|c| c.encode()).collect::<Result<Vec<_>, _>>()?;
        let kind = self.kind;
        // The round's id is the version of the blob it carries: unique within the phase and
        // this learner attempt, so a retry whose answer was lost is not counted twice.
        let round = ctx.policy_version;
        let r = self.call(ctx, "pushing generator samples", |d| d.push_samples(ctx.run_id, kind, policy_blob, &encoded, round))?;
        if r.refused > 0 {
            bail!("the discriminator refused {} of {} chunks", r.refused, chunks.len());
        }
        let t = chunks[0].rewards.len();
        if r.rewards.len() != t * chunks.len() {
            bail!("the discriminator returned {} rewards for {} steps", r.rewards.len(), t * chunks.len());
        }
        Ok(Labels { rewards: r.rewards.chunks(t).map(|c| c.to_vec()).collect(), reward_net_version: r.reward_net_version })
    }

    fn reward_net_version(&self) -> u64 {
        self.reward_net_version
    }

    fn after_update(&mut self, ctx: &RunCtx, policy_blob: &[u8]) -> anyhow::Result<Vec<(String, f64)>> {
        let kind = self.kind;
        let round = ctx.policy_version;
        let r = self.call(ctx, "training the discriminator", |d| d.train(ctx.run_id, kind, policy_blob, round))?;
        self.reward_net_version = r.version;
        let mut out: Vec<(String, f64)> = r.stats.into_iter().map(|(k, v)| (format!("disc/{k}"), v)).collect();
        out.push(("reward_net_version".into(), r.version as f64));
        Ok(out)
    }
}

/// Calls the discriminator until it answers (it may be restarting), unless the run stops.
fn retry<T>(ctx: &RunCtx, what: &str, mut f: impl FnMut() -> anyhow::Result<T>) -> anyhow::Result<T> {
    let mut wait = Duration::from_millis(200);
    let t0 = Instant::now();
    loop {
        match f() {
            Ok(v) => return Ok(v),
            Err(e) if t0.elapsed() < Duration::from_secs(300) && !(ctx.stop)() && is_unavailable(&e) => {
                tracing::warn!(error = format!("{e:#}"), "{what}: the discriminator is not answering; retrying");
                std::thread::sleep(wait);
                wait = (wait * 2).min(Duration::from_secs(3));
            }
            Err(e) => return Err(e.context(what.to_string())),
        }
    }
}

fn is_unavailable(e: &anyhow::Error) -> bool {
    let gone = |c: tonic::Code| matches!(c, tonic::Code::Unavailable | tonic::Code::Unknown | tonic::Code::Cancelled | tonic::Code::DeadlineExceeded);
    e.chain().any(|c| {
        c.downcast_ref::<tonic::Status>().is_some_and(|s| gone(s.code())) || c.downcast_ref::<crate::discriminator::DiscClientError>().is_some_and(|d| gone(d.code))
    })
}

fn airl(ctx: &mut RunCtx, kind: DemoPhase) -> anyhow::Result<PhaseEnd> {
    let (phase, demo_name, total, start) = match kind {
        DemoPhase::Pick => (Phase::AirlPick, "demos/pick.safetensors", ctx.spec.airl.total_timesteps_pick, Start::Home),
        DemoPhase::Place => (Phase::AirlPlace, "demos/place.safetensors", ctx.spec.airl.total_timesteps_place, Start::Holding),
    };
    let demos = ctx.load(Phase::Demos, demo_name)?;
    let tls = ctx.disc_ca.map(|ca| crate::token::client_tls_for(ca, ctx.disc_url)).transpose()?;
    let mut disc = DiscClient::connect_tls(ctx.disc_url, ctx.token.clone(), tls).context("connecting to the discriminator service")?;
    let seed = ctx.spec.seeds.of(phase);
    let info = retry(ctx, "opening the discriminator phase", || disc.open_phase(ctx.run_id, kind, ctx.hash, &ctx.spec.airl, ctx.spec.ppo.gamma, seed, &demos))?;
    tracing::info!(run = ctx.run_id, phase = phase.as_str(), resumed = info.resumed, "discriminator phase open");
    let mut rewards = AirlRewards { disc, kind, reward_net_version: info.reward_net_version, demos, seed };
    let init = warm_start(ctx, phase)?;
    let Some((_, mut summary)) = train_rounds(ctx, Training { phase, total, start, init }, &mut rewards)? else { return Ok(PhaseEnd::Stopped) };
    let (version, blob) = rewards.call(ctx, "fetching the reward net", |d| d.reward_net(ctx.run_id, kind))?.context("the discriminator has no trained reward net")?;
    let view = pnp_proto::WeightBlobView::decode(&blob, &pnp_proto::WeightExpect { kind: reward_kind(kind), layout_hash: ctx.hash, max_bytes: pnp_proto::weights::DEFAULT_MAX_WEIGHT_BYTES })?;
    ctx.store.save(ctx.run_id, Some(phase), &format!("{}/reward-net.safetensors", phase.as_str()), view.payload)?;
    summary["reward_net_version"] = version.into();
    Ok(PhaseEnd::Completed(summary))
}

fn reward_kind(kind: DemoPhase) -> NetKind {
    match kind {
        DemoPhase::Pick => NetKind::RewardPick,
        DemoPhase::Place => NetKind::RewardPlace,
    }
}

// ---------------------------------------------------------------------------------------------
// stage 2

/// Labels stage 2's rollouts with eq. 3.6 (`stage2_reward`), the reward net of the stage each
/// step is in. A net whose weight is 0 is not loaded (a run without AIRL trains on the
/// environment's reward alone). With `stage2.airl_share` the weights come from the calibration
/// on the first rollout, or from the run's `stage2/calibration.json` when stage 2 resumes.
struct Stage2Rewards {
    pick: Option<(tch::nn::VarStore, pnp_common::nets::RewardNet)>,
    place: Option<(tch::nn::VarStore, pnp_common::nets::RewardNet)>,
    calibration: Option<Calibration>,
}

const CALIBRATION: &str = "stage2/calibration.json";

impl Rewards for Stage2Rewards {
    fn label(&mut self, ctx: &RunCtx, chunks: &[RolloutChunk], _: &[u8]) -> anyhow::Result<Labels> {
        let s2 = &ctx.spec.stage2;
        let d = ctx.layout.dim();
        let g = |n: &Option<(tch::nn::VarStore, pnp_common::nets::RewardNet)>, c: &RolloutChunk| -> Vec<f32> {
            let t = c.rewards.len();
            match n {
                Some((_, n)) => {
                    let obs = Tensor::from_slice(&c.obs).view([t as i64, d as i64]).to_kind(Kind::Float);
                    let act = Tensor::from_slice(&c.actions).view([t as i64, ACT_DIM as i64]).clamp(-1.0, 1.0);
                    tch::no_grad(|| Vec::<f32>::try_from(n.g(&obs, &act).flatten(0, -1)).expect("f32"))
                }
                None => vec![0.0; t],
            }
        };
        let terms: Vec<(Vec<f32>, Vec<f32>)> = chunks.iter().map(|c| (g(&self.pick, c), g(&self.place, c))).collect();
        if let (Some(share), None) = (s2.airl_share, &self.calibration) {
            let steps = chunks.iter().zip(&terms).flat_map(|(c, (gp, gl))| (0..c.rewards.len()).map(move |i| (c.rewards[i], c.stage[i], gp[i], gl[i])));
            let cal = calibrate(share, s2.w_env, steps);
            tracing::info!(run = ctx.run_id, env_std = cal.env.std, w_airl_pick = cal.pick.weight, w_airl_place = cal.place.weight, g_pick_std = cal.pick.std, g_place_std = cal.place.std, "stage 2 reward calibrated");
            ctx.store.save(ctx.run_id, Some(Phase::Stage2), CALIBRATION, serde_json::to_string_pretty(&cal)?.as_bytes())?;
            self.calibration = Some(cal);
        }
        let w = Weights::new(s2, self.calibration.as_ref());
        let rewards = chunks
            .iter()
            .zip(&terms)
            .map(|(c, (gp, gl))| {
                (0..c.rewards.len())
                    .map(|i| {
                        let violated = c.flags.get(i).is_some_and(|f| StepFlags(*f).has(StepFlags::SAFETY_VIOLATION));
                        w.reward(c.rewards[i], c.stage[i], gp[i], gl[i], violated)
                    })
                    .collect()
            })
            .collect();
        // The nets are frozen: version 0 throughout.
        Ok(Labels { rewards, reward_net_version: 0 })
    }

    fn after_update(&mut self, _: &RunCtx, _: &[u8]) -> anyhow::Result<Vec<(String, f64)>> {
        Ok(Vec::new())
    }
}

fn stage2(ctx: &mut RunCtx) -> anyhow::Result<PhaseEnd> {
    let load_net = |ctx: &RunCtx, phase: Phase, weight: f64, key: &str| -> anyhow::Result<_> {
        if weight == 0.0 && ctx.spec.stage2.airl_share.is_none() {
            return Ok(None);
        }
        let name = format!("{}/reward-net.safetensors", phase.as_str());
        let bytes = ctx.load(phase, &name).with_context(|| format!("`stage2.{key}` is {weight}, so stage 2 needs {name}; run {phase} first, or set `stage2.{key} = 0` to train on the environment's reward alone"))?;
        Ok(Some(pnp_common::nets::load_reward_net_bytes(Path::new(&name), &bytes, &ctx.layout, Device::Cpu)?))
    };
    let s2 = &ctx.spec.stage2;
    let (w_pick, w_place) = (s2.w_airl_pick, s2.w_airl_place);
    let calibration = match ctx.spec.stage2.airl_share.is_some() && ctx.has(CALIBRATION)? {
        true => Some(serde_json::from_slice(&ctx.load(Phase::Stage2, CALIBRATION)?).with_context(|| format!("{CALIBRATION} of a resumed stage 2"))?),
        false => None,
    };
    let mut rewards = Stage2Rewards { pick: load_net(ctx, Phase::AirlPick, w_pick, "w_airl_pick")?, place: load_net(ctx, Phase::AirlPlace, w_place, "w_airl_place")?, calibration };
    let init = warm_start(ctx, Phase::Stage2)?;
    let total = ctx.spec.stage2.total_timesteps;
    match train_rounds(ctx, Training { phase: Phase::Stage2, total, start: Start::Home, init }, &mut rewards)? {
        Some((_, mut summary)) => {
            if let Some(c) = &rewards.calibration {
                summary["calibration"] = serde_json::to_value(c)?;
            }
            Ok(PhaseEnd::Completed(summary))
        }
        None => Ok(PhaseEnd::Stopped),
    }
}

// ---------------------------------------------------------------------------------------------
// eval

fn eval(ctx: &mut RunCtx) -> anyhow::Result<PhaseEnd> {
    let cfg = ctx.env_config(Phase::Eval)?;
    let n = ctx.spec.eval.episodes as u64;
    let seed = ctx.spec.seeds.of(Phase::Eval);
    // The newest learned policy: stage 2's, else stage 1's (the place policy only when it
    // continues a cloned one; on its own it cannot pick), else the clone. With a clone in the
    // lineage every earlier policy of it is evaluated too, on the same seeds, so the report
    // shows what each phase did to the policy.
    let has_bc = ctx.source_of(Phase::Bc).is_ok();
    let order: &[Phase] = if has_bc { &[Phase::Stage2, Phase::AirlPlace, Phase::AirlPick, Phase::Bc] } else { &[Phase::Stage2, Phase::AirlPick] };
    let mut lineage: Vec<Phase> = order.iter().copied().filter(|p| ctx.source_of(*p).is_ok()).collect();
    anyhow::ensure!(!lineage.is_empty(), "no learned policy to evaluate in this run's lineage");
    if !has_bc {
        lineage.truncate(1);
    }
    let mut learned: Vec<(Phase, EvalReport)> = Vec::new();
    for &src_phase in &lineage {
        let name = format!("{}/policy.pt", src_phase.as_str());
        let nets = ctx.load(src_phase, &name).with_context(|| format!("the policy to evaluate ({name})"))?;
        ctx.policy_version += 1;
        let blob = pnp_proto::weights::encode(NetKind::Policy, ctx.hash, ctx.policy_version, &nets)?;
        publish(ctx, &blob)?;
        let Some(r) = eval_episodes(ctx, &cfg, EvalPolicy::Learned, seed, n, &format!("learned ({name})"))? else { return Ok(PhaseEnd::Stopped) };
        learned.push((src_phase, r));
    }
    let expert = match ctx.spec.eval.expert {
        true => match eval_episodes(ctx, &cfg, EvalPolicy::Expert, seed, n, "expert")? {
            Some(r) => Some(r),
            None => return Ok(PhaseEnd::Stopped),
        },
        false => None,
    };
    let sensing = match ctx.spec.eval.sensing_expert {
        true => match eval_episodes(ctx, &cfg, EvalPolicy::SensingExpert, seed, n, "expert-sensing")? {
            Some(r) => Some(r),
            None => return Ok(PhaseEnd::Stopped),
        },
        false => None,
    };
    let by_phase: serde_json::Map<String, serde_json::Value> = learned.iter().map(|(p, r)| (p.as_str().to_string(), serde_json::to_value(r).expect("report"))).collect();
    let report = serde_json::json!({ "learned": learned[0].1, "expert": expert, "expert_sensing": sensing, "lineage": by_phase });
    ctx.store.save(ctx.run_id, Some(Phase::Eval), "eval/report.json", serde_json::to_string_pretty(&report)?.as_bytes())?;
    Ok(PhaseEnd::Completed(report))
}

/// `n` evaluation episodes of `policy` through the actors, tallied; `None` when stopped.
fn eval_episodes(ctx: &mut RunCtx, cfg: &WorkcellConfig, policy: EvalPolicy, seed: u64, n: u64, who: &str) -> anyhow::Result<Option<EvalReport>> {
    let t0 = Instant::now();
    ctx.actors.assign(ctx.assignment(Phase::Eval, cfg, Work::Eval { policy, seed, episodes: n }), n);
    let Some(chunks) = collect_episodes(ctx, n, &format!("eval {who}"))? else { return Ok(None) };
    let features = obs::features(&ctx.layout.name).context("the run's observation layout")?;
    let mut tally = Tally::default();
    for c in &chunks {
        tally.add(&episode_info(c, &features, cfg.timing.env_dt_s()));
    }
    let r = tally.report(who, &cfg.scenario, seed, t0.elapsed().as_secs_f64());
    tracing::info!(run = ctx.run_id, policy = who, pick = r.pick, place = r.place, seated = r.seated, "evaluation");
    Ok(Some(r))
}

/// An evaluation episode's outcome from its chunk. The jerk comes from the flange positions
/// the observations hold (before each step, and after the last), as the workcell computes it.
fn episode_info(c: &RolloutChunk, features: &obs::Features, dt_s: f64) -> StepInfo {
    let last = StepFlags(*c.flags.last().unwrap_or(&0));
    let count = |bit| c.flags.iter().filter(|f| StepFlags(**f).has(bit)).count() as u32;
    let d = c.obs_dim as usize;
    let mut path: Vec<[f64; 3]> = c.obs.chunks_exact(d).map(|o| obs::flange_position(features, o)).collect();
    if let Some(o) = c.next_obs.chunks_exact(d).last() {
        path.push(obs::flange_position(features, o));
    }
    let jerk_terms = path.len().saturating_sub(3) as u32;
    StepInfo {
        jerk_sum_m_s3: pnp_workcell::task::filter::jerk(&path, dt_s) * jerk_terms as f64,
        jerk_terms,
        picked: last.has(StepFlags::PICKED),
        placed: last.has(StepFlags::PLACED),
        seated: Some(last.has(StepFlags::SEATED)),
        episode_steps: c.rewards.len() as u32,
        safety_violations: count(StepFlags::SAFETY_VIOLATION),
        grip_failures: count(StepFlags::GRIP_FAILURE),
        ..Default::default()
    }
}
