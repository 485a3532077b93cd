//! What an actor does for each kind of assignment: expert demonstrations and evaluation episodes
//! (claimed one at a time, one chunk each) and PPO rollouts (one chunk per workcell per policy
//! version).

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{bail, Context};
use pnp_workcell::config::WorkcellConfig;
use pnp_workcell::demos::{DemoNoise, DemoRecorder};
use pnp_workcell::expert::{Expert, ExpertConfig};
use pnp_workcell::task::{vec_env, EpisodeEnd, EpisodeStart, StepInfo, WorkcellEnv, ACT_DIM};
use pnp_common::action;
use pnp_common::env::{episode_seed, Env, Step};
use pnp_common::assignment::{Assignment, EvalPolicy, Start, Work};
use pnp_common::rng::LearnerRng;
use pnp_proto::chunk::{ChunkMeta, RolloutChunk, StepFlags};
use pnp_proto::v1::RegisterResponse;
use pnp_proto::LayoutHash;
use pnp_transport::ActorEnd;

use super::policy::Policy;
use super::{ActorCounters, Session};

pub struct Ctx<'a> {
    pub session: &'a Session,
    pub reg: &'a RegisterResponse,
    pub asg: &'a Assignment,
    pub stop: &'a AtomicBool,
    /// Set by the heartbeat thread when this assignment is over.
    pub changed: &'a AtomicBool,
    pub counters: &'a ActorCounters,
}

impl Ctx<'_> {
    fn over(&self) -> bool {
        self.changed.load(Ordering::Relaxed) || self.stop.load(Ordering::Relaxed)
    }

    /// Asks the learner whether this assignment is still the current one, and marks it over
    /// when not. The weights stream is the run's, not the assignment's: the next phase's first
    /// weights reach an actor before its heartbeat tells it that the phase changed, and a
    /// rollout with them under the old phase's workcell would pass for the new phase's first
    /// round. The learner hands out a new assignment before it publishes that phase's weights,
    /// so asking after new weights arrived tells the two apart.
    fn still_current(&self) -> bool {
        let (v, steps) = (self.counters.policy_version.load(Ordering::Relaxed), self.counters.env_steps.load(Ordering::Relaxed));
        match self.session.heartbeat(self.reg.actor_id, self.reg.assignment_epoch, v, steps) {
            Ok(r) if r.keep_running && r.assignment_epoch == self.reg.assignment_epoch => true,
            Ok(_) => {
                self.changed.store(true, Ordering::Relaxed);
                false
            }
            // Unreachable learner: the heartbeat thread decides; the round goes on meanwhile.
            Err(_) => !self.over(),
        }
    }
}

pub fn execute(ctx: &Ctx, mut end: Box<dyn ActorEnd>) -> anyhow::Result<()> {
    let cfg: WorkcellConfig = serde_json::from_value(ctx.asg.env_config.clone()).context("the assignment's workcell config")?;
    cfg.validate().context("the assignment's workcell config")?;
    let result = match &ctx.asg.work {
        Work::Expert { demo_phase, seed, noise, .. } => {
            let mut rec = DemoRecorder::new(cfg, *demo_phase, DemoNoise::default().with(noise))?;
            episodes(ctx, end.as_mut(), |i| {
                let ep = rec.record_episode(episode_seed(*seed, i))?;
                let h = ep.acts.len() / ACT_DIM;
                let d = ep.obs.len() / (h + 1);
                let mut c = Rows::new(d);
                for t in 0..h {
                    c.push(&ep.obs[t * d..(t + 1) * d], &ep.obs[(t + 1) * d..(t + 2) * d], &ep.acts[t * ACT_DIM..(t + 1) * ACT_DIM], 0.0, ep.stage[t], &ep.infos[t], if t + 1 == h { EpisodeEnd::Truncated } else { EpisodeEnd::Continues });
                }
                Ok(c)
            })
        }
        Work::Eval { policy, seed, .. } => {
            // The sensing expert reads what the run's layout senses (the camera only in `vision`).
            let expert_cfg = if *policy == EvalPolicy::SensingExpert { ExpertConfig::sensing_for_layout(&cfg.task.obs_layout) } else { ExpertConfig::default() };
            let mut cfg = cfg;
            if *policy != EvalPolicy::Learned {
                pnp_workcell::eval::expert_drive(&mut cfg);
            }
            let mut env = WorkcellEnv::new(cfg, EpisodeStart::Home)?;
            let mut expert = Expert::new(expert_cfg);
            let mut net: Option<Policy> = None;
            if *policy == EvalPolicy::Learned {
                net = Some(wait_policy(ctx, end.as_mut(), 0)?.context("no policy weights before the assignment ended")?);
            }
            episodes(ctx, end.as_mut(), |i| {
                let d = env.obs_dim();
                let (mut obs, mut next) = (vec![0f32; d], vec![0f32; d]);
                env.reset(episode_seed(*seed, i), &mut obs)?;
                expert.reset(&env.env);
                let mut c = Rows::new(d);
                loop {
                    let a: Vec<f32> = match &net {
                        Some(p) => action::clip(&p.mean(&obs)),
                        None => expert.act(&env.env).to_vec(),
                    };
                    let stage = env.env.info().stage;
                    let out = env.step(&a, &mut next)?;
                    c.push_step(&obs, &next, &a, 0.0, stage, &out);
                    if out.end.is_over() {
                        return Ok(c);
                    }
                    obs.copy_from_slice(&next);
                }
            })
        }
        Work::Train { seed, rollout_steps, workcells, sync, start, noise_correlation } => {
            train(ctx, end.as_mut(), cfg, *seed, *rollout_steps as usize, *workcells as usize, *sync, *start, *noise_correlation)
        }
    };
    // Whatever was sent reaches the learner before this actor registers again.
    let _ = end.flush(Duration::from_secs(5));
    result
}

/// Claims episode indices and sends one chunk per episode until every index is done.
fn episodes(ctx: &Ctx, end: &mut dyn ActorEnd, mut run: impl FnMut(u64) -> anyhow::Result<Rows>) -> anyhow::Result<()> {
    while !ctx.over() {
        let claim = match ctx.session.claim(ctx.reg.actor_id, ctx.asg.epoch, 1) {
            Ok(c) => c,
            Err(s) if s.code() == tonic::Code::FailedPrecondition => return Ok(()),
            Err(s) => bail!("claiming episodes: {}", s.message()),
        };
        if claim.episodes.is_empty() {
            if claim.finished {
                // Nothing left: idle until the learner hands out the next assignment.
                while !ctx.over() {
                    std::thread::sleep(Duration::from_millis(50));
                }
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(100));
            continue;
        }
        for i in claim.episodes {
            let rows = run(i)?;
            send(ctx, end, rows, 0, i, 0)?;
        }
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn train(ctx: &Ctx, end: &mut dyn ActorEnd, cfg: WorkcellConfig, seed: u64, steps: usize, k: usize, sync: bool, start: Start, rho: f64) -> anyhow::Result<()> {
    let start = match start {
        Start::Home => EpisodeStart::Home,
        Start::Holding => EpisodeStart::Holding,
    };
    // Actor a's workcells continue the seeds where actor a - 1's end (`training_seed`).
    let first = seed.wrapping_add(ctx.reg.actor_id as u64 * k as u64);
    let mut envs = vec_env(&cfg, k, start, first)?;
    let d = envs.obs_dim();
    let mut rng = LearnerRng::seed_from_u64(first ^ 0xAC70_45EE);
    // Each workcell's exploration noise (unit normal per step; an AR(1) walk when rho > 0).
    let mut noise = ExplorationNoise::new(k, ACT_DIM, rho as f32);
    let mut policy: Option<Policy> = None;
    let mut round = 0u64;
    while !ctx.over() {
        // Sync: a new version for every round (exact on-policy). Async: the newest at hand.
        let have = policy.as_ref().map_or(0, |p| p.version);
        let t_wait = std::time::Instant::now();
        let newer = if sync || policy.is_none() { wait_policy(ctx, end, have)? } else { newest_policy(ctx, end, have)? };
        let wait_s = t_wait.elapsed().as_secs_f64();
        let t_roll = std::time::Instant::now();
        match newer {
            Some(_) if !ctx.still_current() => return Ok(()),
            Some(p) => policy = Some(p),
            None if sync || policy.is_none() => return Ok(()),
            None => {}
        }
        let p = policy.as_ref().expect("a policy");
        ctx.counters.policy_version.store(p.version, Ordering::Relaxed);
        let mut rows: Vec<Rows> = (0..k).map(|_| Rows::new(d)).collect();
        for _ in 0..steps {
            let obs = envs.obs().to_vec();
            let stages: Vec<u8> = envs.envs().iter().map(|e| e.env.info().stage).collect();
            let (actions, log_probs) = p.sample_with_noise(&obs, noise.next(&mut rng));
            // The rollout keeps the unclipped draw; the workcells apply it clipped.
            let out = envs.step(&actions)?;
            for (j, s) in out.iter().enumerate() {
                let (row, a) = (j * d..(j + 1) * d, j * ACT_DIM..(j + 1) * ACT_DIM);
                rows[j].push_step(&obs[row.clone()], &envs.final_obs()[row], &actions[a], log_probs[j], stages[j], s);
                if s.end.is_over() {
                    noise.restart(j);
                }
            }
            if ctx.over() {
                return Ok(());
            }
        }
        let roll_s = t_roll.elapsed().as_secs_f64();
        let t_send = std::time::Instant::now();
        for (j, r) in rows.into_iter().enumerate() {
            send(ctx, end, r, j as u32, round, p.version)?;
        }
        tracing::debug!(round, wait_s, roll_s, send_s = t_send.elapsed().as_secs_f64(), "round");
        round += 1;
    }
    Ok(())
}

/// The actors' exploration noise: per workcell, eps_t = rho eps_{t-1} + sqrt(1 - rho^2) z_t with
/// z_t unit normal, restarted from a fresh draw each episode, so each step's noise is unit
/// normal whatever rho (`ppo.noise_correlation`). With rho = 0 it is the plain stream of normals.
struct ExplorationNoise {
    eps: Vec<f32>,
    fresh: Vec<bool>,
    act_dim: usize,
    rho: f32,
}

impl ExplorationNoise {
    fn new(workcells: usize, act_dim: usize, rho: f32) -> Self {
        Self { eps: vec![0.0; workcells * act_dim], fresh: vec![true; workcells], act_dim, rho }
    }

    /// The next step's noise of every workcell, `[workcells * act_dim]`.
    fn next(&mut self, rng: &mut LearnerRng) -> &[f32] {
        let z = rng.normals(self.eps.len());
        let innovation = (1.0 - self.rho * self.rho).sqrt();
        for (j, fresh) in self.fresh.iter_mut().enumerate() {
            let range = j * self.act_dim..(j + 1) * self.act_dim;
            for (e, z) in self.eps[range.clone()].iter_mut().zip(&z[range]) {
                *e = if *fresh { *z } else { self.rho * *e + innovation * z };
            }
            *fresh = false;
        }
        &self.eps
    }

    fn restart(&mut self, workcell: usize) {
        self.fresh[workcell] = true;
    }
}

/// Waits for weights newer than `have` while the assignment lasts.
fn wait_policy(ctx: &Ctx, end: &mut dyn ActorEnd, have: u64) -> anyhow::Result<Option<Policy>> {
    while !ctx.over() {
        if let Some(w) = end.wait_weights(have, Duration::from_millis(100))? {
            return Ok(Some(load(ctx, &w)?));
        }
    }
    Ok(None)
}

fn newest_policy(ctx: &Ctx, end: &mut dyn ActorEnd, have: u64) -> anyhow::Result<Option<Policy>> {
    match end.latest_weights(have)? {
        Some(w) => Ok(Some(load(ctx, &w)?)),
        None => Ok(None),
    }
}

fn load(ctx: &Ctx, w: &pnp_transport::ReceivedWeights) -> anyhow::Result<Policy> {
    let layout = pnp_workcell::task::obs::layout(&ctx.asg.layout).context("layout")?;
    ctx.counters.policy_version.store(w.version, Ordering::Relaxed);
    Policy::from_weights(w, &layout)
}

fn send(ctx: &Ctx, end: &mut dyn ActorEnd, rows: Rows, env_index: u32, sequence: u64, policy_version: u64) -> anyhow::Result<()> {
    let n = rows.len() as u64;
    let hash = LayoutHash::from_hex(&ctx.asg.layout_hash).map_err(|e| anyhow::anyhow!("layout hash: {e:?}"))?;
    let meta = ChunkMeta { layout_hash: hash, policy_version, reward_net_version: 0, actor_id: ctx.reg.actor_id, env_index, sequence };
    end.publish_chunk(&rows.into_chunk(meta))?;
    ctx.counters.env_steps.fetch_add(n, Ordering::Relaxed);
    ctx.counters.chunks.fetch_add(1, Ordering::Relaxed);
    Ok(())
}

/// The columns of one chunk as they are collected.
struct Rows {
    d: usize,
    c: RolloutChunk,
    /// The episode's grip-failure and safety-violation counts before this row (the flags mark
    /// the steps where they grew).
    prev: (u32, u32),
}

impl Rows {
    fn new(d: usize) -> Rows {
        Rows { d, c: RolloutChunk { obs_dim: d as u16, act_dim: ACT_DIM as u16, ..Default::default() }, prev: (0, 0) }
    }

    fn len(&self) -> usize {
        self.c.obs.len() / self.d
    }

    #[allow(clippy::too_many_arguments)]
    fn push(&mut self, obs: &[f32], next: &[f32], a: &[f32], log_prob: f32, stage: u8, info: &StepInfo, end: EpisodeEnd) {
        if info.episode_steps <= 1 {
            self.prev = (0, 0);
        }
        let grew = (info.grip_failures > self.prev.0, info.safety_violations > self.prev.1);
        self.prev = (info.grip_failures, info.safety_violations);
        let c = &mut self.c;
        c.obs.extend_from_slice(obs);
        c.next_obs.extend_from_slice(next);
        c.actions.extend_from_slice(a);
        c.log_probs.push(log_prob);
        c.rewards.push(info_reward(info));
        c.contact_force_n.push(info.contact_force_n as f32);
        c.gripper_force_n.push(info.gripper_force_n as f32);
        c.stage.push(stage);
        c.flags.push(flags(info, end, grew));
    }

    fn push_step(&mut self, obs: &[f32], next: &[f32], a: &[f32], log_prob: f32, stage: u8, step: &Step<StepInfo>) {
        self.push(obs, next, a, log_prob, stage, &step.info, step.end);
        *self.c.rewards.last_mut().expect("a row") = step.reward;
    }

    fn into_chunk(mut self, meta: ChunkMeta) -> RolloutChunk {
        self.c.meta = meta;
        self.c
    }
}

fn info_reward(info: &StepInfo) -> f32 {
    info.reward.total as f32
}

fn flags(info: &StepInfo, end: EpisodeEnd, (grip_failed, violated): (bool, bool)) -> u8 {
    let mut f = 0u8;
    let mut set = |on: bool, bit: u8| {
        if on {
            f |= bit;
        }
    };
    set(end == EpisodeEnd::Terminated, StepFlags::TERMINATED);
    set(end == EpisodeEnd::Truncated, StepFlags::TRUNCATED);
    set(info.picked, StepFlags::PICKED);
    set(info.placed, StepFlags::PLACED);
    set(info.seated == Some(true), StepFlags::SEATED);
    set(grip_failed, StepFlags::GRIP_FAILURE);
    set(violated, StepFlags::SAFETY_VIOLATION);
    f
}

#[cfg(test)]
mod tests {
    use super::ExplorationNoise;
    use pnp_common::rng::LearnerRng;

    fn moments(rho: f32) -> (f64, f64) {
        let mut rng = LearnerRng::seed_from_u64(3);
        let mut noise = ExplorationNoise::new(2, 1, rho);
        let (mut prev, mut n, mut s2, mut lag1) = (None::<f32>, 0.0, 0.0, 0.0);
        for t in 0..40_000 {
            if t % 400 == 0 {
                noise.restart(0);
                prev = None;
            }
            let e = noise.next(&mut rng)[0];
            s2 += (e * e) as f64;
            if let Some(p) = prev {
                lag1 += (p * e) as f64;
                n += 1.0;
            }
            prev = Some(e);
        }
        (s2 / 40_000.0, lag1 / n)
    }

    #[test]
    fn the_noise_keeps_unit_variance_and_has_the_asked_correlation() {
        for rho in [0.0f32, 0.9] {
            let (var, lag1) = moments(rho);
            assert!((var - 1.0).abs() < 0.05, "rho {rho}: variance {var}");
            assert!((lag1 - rho as f64).abs() < 0.05, "rho {rho}: lag-1 correlation {lag1}");
        }
    }

    #[test]
    fn without_correlation_the_noise_is_the_plain_stream_of_normals() {
        let mut a = LearnerRng::seed_from_u64(5);
        let mut b = LearnerRng::seed_from_u64(5);
        let mut noise = ExplorationNoise::new(3, 5, 0.0);
        for _ in 0..10 {
            assert_eq!(noise.next(&mut a).to_vec(), b.normals(15));
        }
    }
}
