//! The `airl-pick` and `airl-place` phases: PPO rounds labelled by the discriminator service.

use super::rounds::{train_rounds, warm_start, Labels, Rewards, Training};
use super::*;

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

pub(super) fn airl(ctx: &mut RunCtx, kind: DemoPhase) -> anyhow::Result<PhaseEnd> {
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
