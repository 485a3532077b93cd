//! Learning speed on Pendulum: wall-clock time until the episodes finished in one rollout
//! average at least `target` return, ours against Stable-Baselines3 with the same
//! hyperparameters (gymnasium's Pendulum-v1, actions rescaled to [-1, 1]), in one run.
//! `cargo run --release -p pnp-learner --example pendulum_speed -- [target] [max_steps] [threads] [seed] [skip_sb3]`
use std::time::Instant;

use pnp_learner::rollout::Collector;
use pnp_learner::tasks::pendulum::{ppo_config, Pendulum};
use pnp_learner::train::{env_reward, train};
use pnp_learner::Ppo;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let target: f64 = a.get(1).map(|s| s.parse().unwrap()).unwrap_or(-250.0);
    let max_steps: u64 = a.get(2).map(|s| s.parse().unwrap()).unwrap_or(300_000);
    let threads: i32 = a.get(3).map(|s| s.parse().unwrap()).unwrap_or(1);
    let seed: u64 = a.get(4).map(|s| s.parse().unwrap()).unwrap_or(1);
    let skip_sb3 = a.get(5).is_some();
    tch::set_num_threads(threads);
    let cfg = ppo_config();
    let mut ppo = Ppo::new(cfg.clone(), 3, 1, seed, max_steps, tch::Device::Cpu)?;
    let mut col = Collector::new(vec![Pendulum::default(); cfg.num_envs], seed + 1);
    let t0 = Instant::now();
    let mut reached = None;
    let mut last = f64::NAN;
    train(&mut ppo, &mut col, max_steps, env_reward, |p, row| {
        last = row.mean_episode_return;
        eprintln!("ours {:>7} {:>8.1} {:.1}s", row.num_timesteps, row.mean_episode_return, t0.elapsed().as_secs_f64());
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
    if !skip_sb3 {
        pnp_learner::parity::require_python_modules(&["stable_baselines3", "gymnasium"])?;
        let args = serde_json::json!({"target": target, "max_steps": max_steps, "threads": threads, "seed": seed});
        let s = pnp_learner::parity::run_script("pendulum_sb3.py", &[&args.to_string()])?;
        out["sb3"] = serde_json::from_str(s.lines().last().unwrap_or("null"))?;
        if let (Some(o), Some(r)) = (out["ours"]["seconds_to_target"].as_f64(), out["sb3"]["seconds_to_target"].as_f64()) {
            out["sb3_over_ours_time_ratio"] = serde_json::json!(r / o);
        }
    }
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}
