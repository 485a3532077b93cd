//! PPO on the reaching task, printing one line per update.
//! `cargo run --release -p pnp-learner --example reach_ppo -- [seed] [timesteps]`
use pnp_learner::rollout::{evaluate, Collector};
use pnp_learner::tasks::reach::{Reach, ReachConfig};
use pnp_learner::{train, Ppo, PpoConfig};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let seed: u64 = args.get(1).map(|s| s.parse().unwrap()).unwrap_or(1);
    let steps: u64 = args.get(2).map(|s| s.parse().unwrap()).unwrap_or(60_000);
    tch::set_num_threads(1);
    let cfg = pnp_learner::tasks::reach::ppo_config();
    let mut ppo = Ppo::new(cfg.clone(), 4, 2, seed, steps, tch::Device::Cpu)?;
    let mut col = Collector::new(vec![Reach::new(ReachConfig::default()); cfg.num_envs], seed + 100)?;
    let t0 = std::time::Instant::now();
    train::train(&mut ppo, &mut col, steps, train::env_reward, |p, row| {
        println!(
            "{:>7} ret {:>7.2} succ {:.2} kl {:.4} cf {:.3} ev {:.3} std {:.3} ent {:.3} {:.0} sps",
            row.num_timesteps, row.mean_episode_return, row.success_rate, row.stats.approx_kl, row.stats.clip_fraction,
            row.stats.explained_variance, row.stats.action_std, row.stats.entropy, row.stats.samples_per_s
        );
        let _ = p;
        true
    })?;
    let ev = evaluate(&ppo, &mut Reach::new(ReachConfig::default()), 200, 999)?;
    println!("eval {:?} in {:.1}s", ev, t0.elapsed().as_secs_f64());
    let _ = PpoConfig::default();
    Ok(())
}
