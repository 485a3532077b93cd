//! The `eval` phase: deterministic episodes of the learned policy and of the expert on the
//! same seeds.

use super::*;

pub(super) fn eval(ctx: &mut RunCtx) -> anyhow::Result<PhaseEnd> {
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
