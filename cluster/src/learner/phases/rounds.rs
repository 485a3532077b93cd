//! The PPO round loop that AIRL and stage 2 share: warm start, gathering a round's chunks,
//! the buffer, labels from a [`Rewards`], the update, weights out, checkpoints.

use super::*;

pub(super) trait Rewards {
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
pub(super) struct Labels {
    pub(super) rewards: Vec<Vec<f32>>,
    pub(super) reward_net_version: u64,
}

pub(super) struct Training {
    pub(super) phase: Phase,
    pub(super) total: u64,
    pub(super) start: Start,
    /// The policy file a fresh phase starts from, and whether it is a behaviour-cloning warm
    /// start (whose first updates fit only the value net).
    pub(super) init: Option<WarmStart>,
}

pub(super) struct WarmStart {
    pub(super) name: String,
    pub(super) bytes: Vec<u8>,
    pub(super) from_bc: bool,
}

/// The policy a PPO phase starts from. With `bc` in the run's lineage every phase continues
/// the newest policy (one policy for pick and place); without it, the thesis's protocol: AIRL
/// phases from scratch, stage 2 from the airl-pick policy.
pub(super) fn warm_start(ctx: &RunCtx, phase: Phase) -> anyhow::Result<Option<WarmStart>> {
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

pub(super) fn checkpoint_prefix(phase: Phase) -> String {
    format!("{}/ppo-", phase.as_str())
}

/// The phase's newest checkpoint that loads, newest first. A damaged one (its SHA-256, or a
/// file that does not parse) is set aside, kept under a `.damaged-*` name and logged, and the
/// next older one is tried: damage costs the updates since the checkpoint before it, not the run.
pub(super) fn newest_intact_checkpoint(ctx: &RunCtx, phase: Phase) -> anyhow::Result<Option<Ppo>> {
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
pub(super) fn train_rounds(ctx: &mut RunCtx, t: Training, rewards: &mut dyn Rewards) -> anyhow::Result<Option<(Ppo, serde_json::Value)>> {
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


pub(super) fn save_checkpoint(ctx: &RunCtx, phase: Phase, ppo: &Ppo) -> anyhow::Result<()> {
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
