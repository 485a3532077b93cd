//! Reward transfer (AIRL's point): learn g(s) by AIRL in the nominal reaching task, then train a
//! fresh PPO policy on g alone in the task with changed dynamics (weaker actuation and a
//! constant drift), against one trained on the true reward there; also the AIRL generator
//! policy carried over unchanged. Prints JSON.
//! `cargo run --release -p pnp-discriminator --example transfer -- [seed] [ppo_steps]`
use pnp_cluster::rounds::reach::{reach_airl_config, reach_expert_demos};
use pnp_cluster::rounds::train_airl;
use pnp_discriminator::Airl;
use pnp_learner::rollout::{evaluate, Collector};
use pnp_learner::tasks::reach::{ppo_config, Reach, ReachConfig};
use pnp_learner::train::{env_reward, train};
use pnp_learner::Ppo;
use serde_json::json;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let seed: u64 = a.get(1).map(|s| s.parse().unwrap()).unwrap_or(1);
    let ppo_steps: u64 = a.get(2).map(|s| s.parse().unwrap()).unwrap_or(81_920);
    tch::set_num_threads(1);
    let t0 = std::time::Instant::now();
    let nominal = ReachConfig::default();
    let changed = ReachConfig { gain: 0.8, drift_m: [0.03, -0.02], ..ReachConfig::default() };
    let cfg = ppo_config();

    // Stage 1: AIRL in the nominal task.
    let demos = reach_expert_demos(&mut Reach::new(nominal.clone()), 100, seed + 1000);
    let rounds = 30;
    let mut generator = Ppo::new(cfg.clone(), 4, 2, seed, (rounds * cfg.batch_size()) as u64, tch::Device::Cpu)?;
    let mut airl = Airl::new(reach_airl_config(cfg.gamma), vec![("reach".into(), demos)], seed + 7, tch::Device::Cpu)?;
    let mut col = Collector::new(vec![Reach::new(nominal.clone()); cfg.num_envs], seed + 100)?;
    train_airl(&mut generator, &mut col, &mut airl, "reach", rounds, |_, _, _| {})?;
    let gen_nominal = evaluate(&generator, &mut Reach::new(nominal.clone()), 200, 999)?;
    let gen_changed = evaluate(&generator, &mut Reach::new(changed.clone()), 200, 999)?;

    // Stage 2: fresh PPO in the changed task, on the true reward or on g(s') alone.
    let run = |use_g: bool| -> anyhow::Result<pnp_learner::rollout::EvalReport> {
        let mut ppo = Ppo::new(cfg.clone(), 4, 2, seed + 50, ppo_steps, tch::Device::Cpu)?;
        let mut col = Collector::new(vec![Reach::new(changed.clone()); cfg.num_envs], seed + 200)?;
        if use_g {
            train(&mut ppo, &mut col, ppo_steps, |_, buf| {
                buf.rewards = airl.learned_reward("reach", &buf.next_obs, &[]).expect("phase exists");
            }, |_, _| true)?;
        } else {
            train(&mut ppo, &mut col, ppo_steps, env_reward, |_, _| true)?;
        }
        Ok(evaluate(&ppo, &mut Reach::new(changed.clone()), 200, 999)?)
    };
    let on_true = run(false)?;
    let on_g = run(true)?;
    let expert_in = |cfg: &ReachConfig| {
        use pnp_common::env::{episode_seed, Env};
        let mut env = Reach::new(cfg.clone());
        let (mut ret, mut succ) = (0.0, 0);
        let mut obs = vec![0f32; 4];
        for i in 0..200 {
            let Ok(()) = env.reset(episode_seed(999, i), &mut obs);
            loop {
                let a = env.expert_action(&obs);
                let Ok(out) = env.step(&a, &mut obs);
                ret += out.reward as f64;
                if out.end.is_over() {
                    succ += out.success as usize;
                    break;
                }
            }
        }
        json!({"mean_return": ret / 200.0, "success_rate": succ as f64 / 200.0})
    };
    let expert = expert_in(&changed);
    let expert_nominal = expert_in(&nominal);
    let out = json!({
        "seed": seed,
        "changed_dynamics": {"gain": changed.gain, "drift_m": changed.drift_m},
        "airl_rounds": rounds,
        "ppo_steps": ppo_steps,
        "airl_generator_nominal": gen_nominal,
        "airl_generator_in_changed_dynamics": gen_changed,
        "fresh_ppo_on_true_reward": on_true,
        "fresh_ppo_on_learned_g": on_g,
        "optimal_controller_in_changed_dynamics": expert,
        "optimal_controller_nominal": expert_nominal,
        "seconds": t0.elapsed().as_secs_f64(),
    });
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}
