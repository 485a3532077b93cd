//! AIRL on the reaching task from the optimal controller's demonstrations, one line per round.
//! `cargo run --release -p pnp-cluster --example reach_airl -- [seed] [rounds]`
use pnp_cluster::rounds::reach::{reach_airl_config, reach_expert_demos};
use pnp_discriminator::eval::pearson;
use pnp_cluster::rounds::train_airl;
use pnp_discriminator::Airl;
use pnp_common::rng::LearnerRng;
use pnp_learner::rollout::{evaluate, Collector};
use pnp_learner::tasks::reach::{ppo_config, Reach, ReachConfig};
use pnp_learner::Ppo;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let seed: u64 = args.get(1).map(|s| s.parse().unwrap()).unwrap_or(1);
    let rounds: usize = args.get(2).map(|s| s.parse().unwrap()).unwrap_or(30);
    tch::set_num_threads(1);
    let t0 = std::time::Instant::now();
    let mut env = Reach::new(ReachConfig::default());
    let demos = reach_expert_demos(&mut env, 100, seed + 1000);
    let mut cfg = ppo_config();
    if let Ok(v) = std::env::var("GEN_LR") { cfg.learning_rate = pnp_learner::Schedule::Constant(v.parse()?); }
    if let Ok(v) = std::env::var("ENT") { cfg.ent_coef = v.parse()?; }
    let mut ppo = Ppo::new(cfg.clone(), 4, 2, seed, (rounds * cfg.batch_size()) as u64, tch::Device::Cpu)?;
    let mut acfg = reach_airl_config(cfg.gamma);
    if let Ok(v) = std::env::var("DISC_LR") { acfg.disc_learning_rate = v.parse()?; }
    if let Ok(v) = std::env::var("NDISC") { acfg.n_disc_updates_per_round = v.parse()?; }
    if let Ok(v) = std::env::var("CAP") { acfg.gen_replay_buffer_capacity = v.parse()?; }
    if let Ok(v) = std::env::var("BATCH") { acfg.demo_batch_size = v.parse()?; }
    let mut airl = Airl::new(acfg, vec![("reach".into(), demos)], seed + 7, tch::Device::Cpu)?;
    let mut col = Collector::new(vec![Reach::new(ReachConfig::default()); cfg.num_envs], seed + 100)?;
    let mut rng = LearnerRng::seed_from_u64(4242);
    let held: Vec<Vec<f32>> = (0..1000).map(|_| env.random_obs(&mut rng)).collect();
    let held_flat: Vec<f32> = held.iter().flatten().copied().collect();
    let truth: Vec<f32> = held.iter().map(|o| Reach::true_reward(o)).collect();
    train_airl(&mut ppo, &mut col, &mut airl, "reach", rounds, |_, a, row| {
        let g = a.learned_reward("reach", &held_flat, &[]).unwrap();
        println!(
            "r{:>3} {:>6} env_ret {:>7.2} succ {:.2} | disc loss {:.3} acc {:.2} (e {:.2} g {:.2}) ent {:.3} | kl {:.4} std {:.3} | pearson {:.3}",
            row.round, row.num_timesteps, row.mean_env_return, row.success_rate, row.disc.disc_loss, row.disc.disc_acc,
            row.disc.disc_acc_expert, row.disc.disc_acc_gen, row.disc.disc_entropy, row.generator.approx_kl, row.generator.action_std,
            pearson(&g, &truth)
        );
    })?;
    let ev = evaluate(&ppo, &mut Reach::new(ReachConfig::default()), 200, 999)?;
    let g = airl.learned_reward("reach", &held_flat, &[])?;
    println!("eval {:?} pearson {:.3} in {:.1}s", ev, pearson(&g, &truth), t0.elapsed().as_secs_f64());
    Ok(())
}
