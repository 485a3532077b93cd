//! Learning on the real workcell (issue 9): behaviour cloning from a few noisy expert
//! demonstrations gives a policy that picks, on evaluation seeds disjoint from the
//! demonstrations' seeds. Fixed seeds; nothing is timed.

use pnp_workcell::config::WorkcellConfig;
use pnp_workcell::demos::{record, DemoNoise};
use pnp_common::dataset::DemoPhase;
use pnp_learner::bc::{clone_policy, BcConfig, BcData};

fn cloned_policy(layout: &str, episodes: u64, steps: usize) -> (pnp_learner::Ppo, WorkcellConfig) {
    tch::set_num_threads(1);
    let mut cfg = WorkcellConfig::scenario("smooth").unwrap();
    cfg.task.obs_layout = layout.into();
    cfg.motion.action_mode = pnp_workcell::config::ActionMode::Delta;
    let noise = DemoNoise::default();
    let mut data = BcData::default();
    // Demonstration seeds 1000.. (pick) and 2000.. (place); evaluation uses 1..
    for (phase, seed) in [(DemoPhase::Pick, 1000), (DemoPhase::Place, 2000)] {
        let ds = record(cfg.clone(), phase, episodes, seed, &noise, |_| {}).unwrap();
        data.add(&ds);
    }
    let spec = pnp_common::runspec::small_run_spec();
    let mut ppo = pnp_learner::Ppo::new(pnp_learner::spec::ppo_config(&spec), data.obs_dim, 5, 7, 0, tch::Device::Cpu).unwrap();
    let stats = clone_policy(&mut ppo, &data, &BcConfig { gradient_steps: steps, ..Default::default() }, 7).unwrap();
    assert!(stats.validation_mse.iter().all(|m| m.is_finite()), "{stats:?}");
    (ppo, cfg)
}

fn evaluate(ppo: &pnp_learner::Ppo, cfg: WorkcellConfig, episodes: u64) -> pnp_workcell::eval::EvalReport {
    pnp_workcell::eval::evaluate_policy(cfg, "bc", episodes, 1, |obs| ppo.act_deterministic(obs), |_, _| {}).unwrap()
}

#[test]
fn bc_from_a_few_demonstrations_picks_most_smooth_episodes() {
    // The `small` spec's settings (assets/runs/small.toml): 150 + 150 demonstrations, 30,000 steps.
    let (ppo, cfg) = cloned_policy("sensing:scaled", 150, 30_000);
    let r = evaluate(&ppo, cfg, 20);
    assert!(r.pick >= 0.8, "bc picked {:.0}% of 20 smooth episodes: {r:?}", 100.0 * r.pick);
}
