//! The `stage2` phase: PPO on the engineered reward mixed with the frozen AIRL nets (eq. 3.6).

use super::rounds::{train_rounds, warm_start, Labels, Rewards, Training};
use super::*;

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

pub(super) fn stage2(ctx: &mut RunCtx) -> anyhow::Result<PhaseEnd> {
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
