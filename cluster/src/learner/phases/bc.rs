//! The `bc` phase: behaviour cloning on both datasets, in the learner.

use super::*;

pub(super) fn bc(ctx: &mut RunCtx) -> anyhow::Result<PhaseEnd> {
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
