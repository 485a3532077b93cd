//! Learning speed on Pendulum, ours against Stable-Baselines3 (see
//! `pnp_learner::bench::pendulum_speed`).
//! `cargo run --release -p pnp-learner --example pendulum_speed -- [target] [max_steps] [threads] [seed] [skip_sb3]`
fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let target: f64 = a.get(1).map(|s| s.parse().unwrap()).unwrap_or(-250.0);
    let max_steps: u64 = a.get(2).map(|s| s.parse().unwrap()).unwrap_or(300_000);
    let threads: i32 = a.get(3).map(|s| s.parse().unwrap()).unwrap_or(1);
    let seed: u64 = a.get(4).map(|s| s.parse().unwrap()).unwrap_or(1);
    let out = pnp_learner::bench::pendulum_speed(target, max_steps, threads, seed, a.get(5).is_none())?;
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}
