//! `pnp bench env`: environment and physics steps per second on one core (one workcell with
//! random actions in the `worn` scenario, and a vector of K workcells), with where the time goes.
//! Benchmarks print figures; tests never time things.

use crate::CellError;
use crate::cell::workcell::PAIR_KINDS;
use crate::config::{EpisodeMode, WorkcellConfig};
use crate::expert::{Expert, ExpertConfig};
use crate::task::{vec_env, ACT_DIM, EpisodeStart, PnpEnv, ResetOptions};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::time::Instant;

#[derive(Debug, Clone, Serialize)]
pub struct EnvBench {
    pub scenario: String,
    pub env_steps: u64,
    pub env_steps_per_sec: f64,
    pub physics_steps_per_sec: f64,
    /// Mean microseconds per environment step, and its part spent inside rapier's step.
    pub us_per_env_step: f64,
    pub us_per_reset: f64,
    pub mean_awake_pallets: f64,
    /// Where the random walk's time goes, by the state the step started in: `free` (gripper
    /// open, no pallet awake), `gripper` (fingers dynamic, no pallet awake), `contact` (a pallet
    /// awake). Each is the share of steps and the mean microseconds of one.
    pub states: Vec<StateCost>,
    /// The `contact` steps split by how many pallets were awake when the step started: what a
    /// woken pallet costs.
    pub contact_by_awake: Vec<AwakeCost>,
    /// The contact pairs the solver worked on after a `contact` step, per such step on average,
    /// by the kinds of part (`cell::workcell::PAIR_KINDS`). Counted outside the timed steps.
    pub contact_pairs: Vec<MeanPairCount>,
    /// The floor: the arm holding still at home with the gripper open and every pallet asleep
    /// (the cost of the robot and the world alone).
    pub idle_env_steps_per_sec: f64,
    /// The expert's own episodes in the same scenario (terminate on success, so each ends
    /// shortly after the seat): the workload of demonstrations and evaluation, with a reset
    /// about every 230 steps.
    pub expert_env_steps_per_sec: f64,
    pub vec_k: usize,
    pub vec_env_steps_per_sec: f64,
    pub vec_physics_steps_per_sec: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct StateCost {
    pub state: &'static str,
    pub share_of_steps: f64,
    pub us_per_env_step: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct AwakeCost {
    pub awake_pallets: usize,
    pub steps: u64,
    pub us_per_env_step: f64,
    pub share_of_contact_time: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct MeanPairCount {
    pub kinds: &'static str,
    pub pairs: f64,
    pub manifolds: f64,
    pub solver_contacts: f64,
}

const STATES: [&str; 3] = ["free", "gripper", "contact"];

fn step_state(env: &PnpEnv) -> usize {
    let cell = env.cell();
    if cell.awake_pallets() > 0 {
        2
    } else if cell.grip_state() != crate::cell::GripState::Open {
        1
    } else {
        0
    }
}

/// Random actions: a target that wanders smoothly over the workspace, and a grip command that
/// flips now and then (uniform noise every step would only jitter in place).
struct Wander {
    rng: ChaCha8Rng,
    a: [f32; ACT_DIM],
}

impl Wander {
    fn new(seed: u64) -> Self {
        Self { rng: ChaCha8Rng::seed_from_u64(seed), a: [0.0; ACT_DIM] }
    }
    fn next(&mut self) -> [f32; ACT_DIM] {
        for x in self.a.iter_mut().take(4) {
            *x = (*x + self.rng.random_range(-0.1..0.1f32)).clamp(-1.0, 1.0);
        }
        if self.rng.random_bool(0.02) {
            self.a[4] = -self.a[4].signum().max(0.0) * 2.0 + 1.0;
        }
        self.a
    }
}

pub fn bench_env(scenario: &str, env_steps: u64, vec_k: usize) -> Result<EnvBench, CellError> {
    let mut cfg = WorkcellConfig::scenario(scenario)?;
    cfg.task.episode_mode = EpisodeMode::FixedHorizon;
    let phys_per_step = cfg.timing.physics_steps_per_env_step as f64;

    // One workcell.
    let mut env = PnpEnv::new(cfg.clone())?;
    let mut obs = vec![0f32; env.obs_dim()];
    let mut act = Wander::new(7);
    let (mut resets, mut reset_s, mut awake_sum) = (0u64, 0.0, 0u64);
    let (mut state_n, mut state_s) = ([0u64; 3], [0f64; 3]);
    let pallets = cfg.layout.pallet_count as usize;
    let (mut awake_n, mut awake_s) = (vec![0u64; pallets + 1], vec![0f64; pallets + 1]);
    let mut census = [[0usize; 3]; PAIR_KINDS.len()];
    let mut census_s = 0.0;
    let t0 = Instant::now();
    for i in 0..env_steps {
        let state = step_state(&env);
        let awake = env.cell().awake_pallets();
        let ts = Instant::now();
        let out = env.step(&act.next(), &mut obs)?;
        let dt = ts.elapsed().as_secs_f64();
        state_s[state] += dt;
        state_n[state] += 1;
        if state == 2 {
            awake_n[awake] += 1;
            awake_s[awake] += dt;
            let tc = Instant::now();
            for (sum, c) in census.iter_mut().zip(env.cell().contact_census()) {
                *sum = [sum[0] + c.pairs, sum[1] + c.manifolds, sum[2] + c.solver_contacts];
            }
            census_s += tc.elapsed().as_secs_f64();
        }
        awake_sum += env.cell().awake_pallets() as u64;
        if out.terminated || out.truncated {
            let r0 = Instant::now();
            env.reset(1000 + i, ResetOptions::default())?;
            reset_s += r0.elapsed().as_secs_f64();
            resets += 1;
            // A fresh walk each episode: one walk can spend a whole run pressed into a stack,
            // and the figure would then describe that walk rather than the cell.
            act = Wander::new(1000 + i);
        }
    }
    let wall = t0.elapsed().as_secs_f64() - census_s;
    let contact_s: f64 = awake_s.iter().sum();
    let contact_n = state_n[2].max(1) as f64;

    // The floor: the arm still at home, nothing awake.
    env.reset(7, ResetOptions::default())?;
    let home = env.cell().flange_pose().translation.vector;
    let hold = env.normalize(&home, 0.0, false);
    let idle_steps = (env_steps / 4).clamp(100, 600); // within one episode's horizon
    for _ in 0..24 {
        env.step(&hold, &mut obs)?;
    }
    let ti = Instant::now();
    for _ in 0..idle_steps {
        env.step(&hold, &mut obs)?;
    }
    let idle_rate = idle_steps as f64 / ti.elapsed().as_secs_f64();

    // The expert, episode after episode.
    let mut ecfg = cfg.clone();
    ecfg.task.episode_mode = EpisodeMode::TerminateOnSuccess;
    let mut eenv = PnpEnv::new(ecfg)?;
    let mut expert = Expert::new(ExpertConfig::default());
    let expert_steps = (env_steps / 2).max(1);
    let (mut done_steps, mut episode) = (0u64, 0u64);
    let te = Instant::now();
    while done_steps < expert_steps {
        eenv.reset(5000 + episode, ResetOptions::default())?;
        expert.reset(&eenv);
        episode += 1;
        loop {
            let a = expert.act(&eenv);
            let out = eenv.step(&a, &mut obs)?;
            done_steps += 1;
            if out.terminated || out.truncated {
                break;
            }
        }
    }
    let expert_rate = done_steps as f64 / te.elapsed().as_secs_f64();

    // K workcells stepped together on the same core.
    let mut venv = vec_env(&cfg, vec_k, EpisodeStart::Home, 99)?;
    let mut acts = vec![0f32; vec_k * ACT_DIM];
    let mut wanders: Vec<Wander> = (0..vec_k).map(|i| Wander::new(100 + i as u64)).collect();
    let vec_steps = (env_steps / vec_k as u64).max(1);
    let t1 = Instant::now();
    for _ in 0..vec_steps {
        for (i, w) in wanders.iter_mut().enumerate() {
            acts[i * ACT_DIM..(i + 1) * ACT_DIM].copy_from_slice(&w.next());
        }
        venv.step(&acts)?;
    }
    let vwall = t1.elapsed().as_secs_f64();
    let vec_rate = (vec_steps * vec_k as u64) as f64 / vwall;
    let rate = env_steps as f64 / wall;
    Ok(EnvBench {
        scenario: scenario.into(),
        env_steps,
        env_steps_per_sec: rate,
        physics_steps_per_sec: rate * phys_per_step,
        us_per_env_step: wall * 1e6 / env_steps as f64,
        us_per_reset: if resets > 0 { reset_s * 1e6 / resets as f64 } else { 0.0 },
        mean_awake_pallets: awake_sum as f64 / env_steps as f64,
        states: (0..3)
            .map(|k| StateCost {
                state: STATES[k],
                share_of_steps: state_n[k] as f64 / env_steps as f64,
                us_per_env_step: if state_n[k] > 0 { state_s[k] * 1e6 / state_n[k] as f64 } else { 0.0 },
            })
            .collect(),
        contact_by_awake: (1..=pallets)
            .filter(|&a| awake_n[a] > 0)
            .map(|a| AwakeCost {
                awake_pallets: a,
                steps: awake_n[a],
                us_per_env_step: awake_s[a] * 1e6 / awake_n[a] as f64,
                share_of_contact_time: awake_s[a] / contact_s,
            })
            .collect(),
        contact_pairs: PAIR_KINDS
            .iter()
            .zip(census)
            .map(|(&kinds, [p, m, c])| MeanPairCount {
                kinds,
                pairs: p as f64 / contact_n,
                manifolds: m as f64 / contact_n,
                solver_contacts: c as f64 / contact_n,
            })
            .collect(),
        idle_env_steps_per_sec: idle_rate,
        expert_env_steps_per_sec: expert_rate,
        vec_k,
        vec_env_steps_per_sec: vec_rate,
        vec_physics_steps_per_sec: vec_rate * phys_per_step,
    })
}
