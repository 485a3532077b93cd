//! Benchmarks (figures, not tests): PPO update throughput at the thesis's sizes, next to
//! Stable-Baselines3 measured in the same run on the same CPU and thread count.

use std::time::Instant;

use anyhow::Context;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::buffer::RolloutBuffer;
use crate::config::PpoConfig;
use crate::ppo::Ppo;
use crate::rng::LearnerRng;

/// What to measure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchOpts {
    /// Timed PPO updates (after one warm-up); the median is reported.
    pub repeats: usize,
    /// Observation and action sizes of the benchmark nets (the thesis layout: 8 and 5).
    pub obs_dim: usize,
    pub act_dim: usize,
    /// libtorch intra-op threads for both sides; `None` keeps libtorch's default.
    pub threads: Option<i32>,
    /// Also measure Stable-Baselines3 / imitation through `$PNP_PYTHON` (fails if missing).
    pub with_reference: bool,
    /// `cpu` or `cuda` (both sides).
    pub device: String,
    /// Hidden widths of policy and value nets (thesis: `[256, 256]`).
    pub hidden: Vec<i64>,
    /// PPO minibatch size (thesis: 256; Stable-Baselines3's default: 64).
    pub minibatch_size: usize,
}

impl Default for BenchOpts {
    fn default() -> Self {
        Self {
            repeats: 5,
            obs_dim: 8,
            act_dim: 5,
            threads: None,
            with_reference: true,
            device: "cpu".into(),
            hidden: vec![256, 256],
            minibatch_size: 256,
        }
    }
}

impl BenchOpts {
    pub fn tch_device(&self) -> anyhow::Result<tch::Device> {
        match self.device.as_str() {
            "cpu" => Ok(tch::Device::Cpu),
            "cuda" if tch::Cuda::is_available() => Ok(tch::Device::Cuda(0)),
            "cuda" => anyhow::bail!("bench device `cuda` requested, but libtorch sees no CUDA device"),
            other => anyhow::bail!("bench device must be `cpu` or `cuda`, got `{other}`"),
        }
    }

    /// Applies `threads` and returns the thread count in effect.
    pub fn apply_threads(&self) -> i32 {
        if let Some(n) = self.threads {
            tch::set_num_threads(n);
        }
        tch::get_num_threads()
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// A full rollout of random data at the given sizes, advantages computed.
pub fn random_rollout(ppo: &Ppo, num_steps: usize, seed: u64) -> RolloutBuffer {
    let mut rng = LearnerRng::seed_from_u64(seed);
    let (od, ad) = (ppo.obs_dim(), ppo.act_dim());
    let mut buf = RolloutBuffer::new(num_steps, 1, od, ad);
    for _ in 0..num_steps {
        let obs = rng.normals(od);
        let act = rng.normals(ad);
        let r = rng.normals(2);
        buf.add(&obs, &act, &[r[0] - 3.0], &[r[1]], &[r[0]], &rng.normals(od), &[false], &[false]);
    }
    buf.last_obs = rng.normals(od);
    ppo.compute_advantages(&mut buf);
    buf
}

/// The PPO config a benchmark times: 2048 steps of one env, 10 epochs, `opts.hidden` tanh
/// nets, `opts.minibatch_size`.
pub fn bench_config(opts: &BenchOpts) -> anyhow::Result<PpoConfig> {
    let mut cfg = PpoConfig::thesis();
    anyhow::ensure!(opts.minibatch_size > 0 && 2048 % opts.minibatch_size == 0, "bench `minibatch_size` must divide 2048, got {}", opts.minibatch_size);
    cfg.num_minibatches = 2048 / opts.minibatch_size;
    cfg.net.pi_hidden = opts.hidden.clone();
    cfg.net.vf_hidden = opts.hidden.clone();
    Ok(cfg)
}

/// Seconds per PPO update (2048 steps, 10 epochs; the thesis's minibatch 256 and `[256, 256]`
/// tanh nets by default), median of `opts.repeats`.
pub fn time_ppo_update(opts: &BenchOpts) -> anyhow::Result<f64> {
    let cfg = bench_config(opts)?;
    let mut ppo = Ppo::new(cfg.clone(), opts.obs_dim, opts.act_dim, 0, 1, opts.tch_device()?)?;
    let mut times = Vec::new();
    for r in 0..=opts.repeats {
        let buf = random_rollout(&ppo, cfg.num_steps, r as u64);
        let t0 = Instant::now();
        ppo.update(&buf);
        if r > 0 {
            times.push(t0.elapsed().as_secs_f64());
        }
    }
    Ok(median(times))
}

/// Runs `scripts/parity/bench_reference.py` and returns its JSON.
pub fn reference_figures(opts: &BenchOpts, threads: i32, ppo: bool, airl: bool) -> anyhow::Result<serde_json::Value> {
    crate::parity::require_python_modules(&["stable_baselines3", "gymnasium", "imitation"])?;
    let args = json!({
        "obs_dim": opts.obs_dim, "act_dim": opts.act_dim, "threads": threads, "repeats": opts.repeats,
        "ppo": ppo, "airl": airl, "hidden": opts.hidden, "minibatch_size": opts.minibatch_size, "device": opts.device,
    });
    let out = crate::parity::run_script("bench_reference.py", &[&args.to_string()])?;
    let line = out.lines().last().context("bench_reference.py printed nothing")?;
    serde_json::from_str(line).with_context(|| format!("parsing bench_reference.py output `{line}`"))
}

/// PPO update figures, ours and (with `with_reference`) Stable-Baselines3's, with
/// `ppo_vs_sb3_update_ratio` = SB3 seconds per update / ours.
pub fn bench_ppo(opts: &BenchOpts) -> anyhow::Result<serde_json::Value> {
    let threads = opts.apply_threads();
    let secs = time_ppo_update(opts)?;
    let samples = (2048 * 10) as f64;
    let mut out = json!({
        "ppo_update_seconds": secs,
        "ppo_update_samples_per_s": samples / secs,
        "ppo_config": format!("2048 steps x 1 env, minibatch {}, 10 epochs, {:?} tanh, Adam", opts.minibatch_size, opts.hidden),
        "obs_dim": opts.obs_dim,
        "act_dim": opts.act_dim,
        "threads": threads,
        "device": opts.device,
    });
    if opts.with_reference {
        let r = reference_figures(opts, threads, true, false)?;
        let sb3 = r["ppo_update_seconds"].as_f64().context("no ppo_update_seconds from SB3")?;
        out["sb3_ppo_update_seconds"] = json!(sb3);
        out["sb3_ppo_update_samples_per_s"] = json!(samples / sb3);
        out["ppo_vs_sb3_update_ratio"] = json!(sb3 / secs);
    }
    Ok(out)
}

/// Learning speed on Pendulum: wall-clock seconds until the episodes finished in one rollout
/// average at least `target` return (checked after each update), ours against
/// Stable-Baselines3 with the same hyperparameters ([`crate::tasks::pendulum::ppo_config`]) on
/// gymnasium's Pendulum-v1 with actions rescaled to [-1, 1], in one run (the reference only
/// with `with_reference`). `sb3_over_ours_time_ratio` is SB3's seconds over ours.
pub fn pendulum_speed(target: f64, max_steps: u64, threads: i32, seed: u64, with_reference: bool) -> anyhow::Result<serde_json::Value> {
    use crate::rollout::Collector;
    use crate::tasks::pendulum::{ppo_config, Pendulum};
    use crate::train::{env_reward, train};
    tch::set_num_threads(threads);
    let cfg = ppo_config();
    let mut ppo = Ppo::new(cfg.clone(), 3, 1, seed, max_steps, tch::Device::Cpu)?;
    let mut col = Collector::new(vec![Pendulum::default(); cfg.num_envs], seed + 1);
    let t0 = Instant::now();
    let mut reached = None;
    let mut last = f64::NAN;
    train(&mut ppo, &mut col, max_steps, env_reward, |p, row| {
        last = row.mean_episode_return;
        if row.mean_episode_return >= target {
            reached = Some((t0.elapsed().as_secs_f64(), p.counters.num_timesteps));
            return false;
        }
        true
    });
    let ours = serde_json::json!({
        "seconds_to_target": reached.map(|r| r.0), "steps_to_target": reached.map(|r| r.1),
        "last_rollout_mean_return": last, "total_seconds": t0.elapsed().as_secs_f64(),
    });
    let mut out = serde_json::json!({"target_return": target, "max_steps": max_steps, "threads": threads, "seed": seed, "ours": ours});
    if with_reference {
        crate::parity::require_python_modules(&["stable_baselines3", "gymnasium"])?;
        let args = serde_json::json!({"target": target, "max_steps": max_steps, "threads": threads, "seed": seed});
        let s = crate::parity::run_script("pendulum_sb3.py", &[&args.to_string()])?;
        out["sb3"] = serde_json::from_str(s.lines().last().unwrap_or("null"))?;
        if let (Some(o), Some(r)) = (out["ours"]["seconds_to_target"].as_f64(), out["sb3"]["seconds_to_target"].as_f64()) {
            out["sb3_over_ours_time_ratio"] = serde_json::json!(r / o);
        }
    }
    Ok(out)
}
