//! The `demos` phase: actors run the expert with noise; the learner writes the datasets.

use super::*;

pub(super) fn demos(ctx: &mut RunCtx) -> anyhow::Result<PhaseEnd> {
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
            data.push_episode(Episode { seed: pnp_common::env::episode_seed(seed, i as u64), obs: &obs, acts: &c.actions, rewards: &c.rewards, stage: &stage, terminated: false, outcome })?;
        }
        ctx.store.save(ctx.run_id, Some(Phase::Demos), &name, &data.to_bytes())?;
        summary.insert(format!("{}_episodes", dp.as_str()), total.into());
        summary.insert(format!("{}_success", dp.as_str()), (succ as f64 / total.max(1) as f64).into());
        tracing::info!(run = ctx.run_id, file = %name, episodes = total, "demonstrations saved");
    }
    Ok(PhaseEnd::Completed(summary.into()))
}
