//! PPO learns, reproducibly, and resumes exactly.

use pnp_common::ObsLayout;
use pnp_learner::rollout::{evaluate, Collector};
use pnp_learner::tasks::reach::{ppo_config, Reach, ReachConfig};
use pnp_learner::train::{env_reward, train};
use pnp_learner::{Ppo, PpoConfig, UpdateStats};

fn reach_layout() -> ObsLayout {
    ObsLayout::new("reach", &["x", "y", "dx", "dy"])
}

fn reach_collector(cfg: &PpoConfig, seed: u64) -> Collector<Reach> {
    Collector::new(vec![Reach::new(ReachConfig::default()); cfg.num_envs], seed).unwrap()
}

fn weights(ppo: &Ppo) -> Vec<(String, Vec<f32>)> {
    let mut v: Vec<(String, Vec<f32>)> =
        ppo.vs.variables().into_iter().map(|(k, t)| (k, Vec::<f32>::try_from(t.flatten(0, -1)).unwrap())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Stated: PPO reaches a success rate of at least 0.95 (final distance under 5 cm, 200
/// deterministic episodes on held-out resets) within 40,960 environment steps (20 updates of
/// 8 envs x 256 steps). Measured (`reach_ppo` example, `-- SEED 40960`, seed 1 being this test),
/// since the tasks reset from per-episode seeds (decision 080): 0.97, 1.0, 0.915, 1.0, 1.0 for
/// seeds 1 to 5; seed 3 falls short of the statement. With one reset stream for all lanes, before:
/// 0.995, 1.0, 1.0 for seeds 1 to 3.
#[test]
fn ppo_solves_reach_within_40960_steps() {
    tch::set_num_threads(1);
    let cfg = ppo_config();
    let mut ppo = Ppo::new(cfg.clone(), 4, 2, 1, 40_960, tch::Device::Cpu).unwrap();
    let mut col = reach_collector(&cfg, 101);
    let log = train(&mut ppo, &mut col, 40_960, env_reward, |_, _| true).unwrap();
    assert_eq!(ppo.counters.num_timesteps, 40_960);
    let ev = evaluate(&ppo, &mut Reach::new(ReachConfig::default()), 200, 999).unwrap();
    let first = &log[0];
    let last = log.last().unwrap();
    println!("first update {first:?}\nlast update {last:?}\neval {ev:?}");
    assert!(ev.success_rate >= 0.95, "success rate {} < 0.95 after 40,960 steps ({ev:?})", ev.success_rate);
    // The diagnostics move as they should: the value net explains the returns, the policy
    // narrows.
    assert!(last.stats.explained_variance > 0.8, "explained variance {}", last.stats.explained_variance);
    assert!(last.stats.action_std < first.stats.action_std);
}

fn short_run(seed: u64, updates: u64) -> (Vec<(String, Vec<f32>)>, Vec<UpdateStats>) {
    tch::set_num_threads(1);
    let cfg = PpoConfig { num_steps: 64, num_envs: 2, num_minibatches: 4, update_epochs: 2, ..ppo_config() };
    let mut ppo = Ppo::new(cfg.clone(), 4, 2, seed, 1000, tch::Device::Cpu).unwrap();
    let mut col = reach_collector(&cfg, seed + 1);
    let log = train(&mut ppo, &mut col, updates * 128, env_reward, |_, _| true).unwrap();
    (weights(&ppo), log.into_iter().map(|r| UpdateStats { samples_per_s: 0.0, update_seconds: 0.0, ..r.stats }).collect())
}

#[test]
fn same_seed_same_numbers() {
    let (w1, s1) = short_run(5, 3);
    let (w2, s2) = short_run(5, 3);
    let (w3, _) = short_run(6, 3);
    assert_eq!(w1, w2, "same seed gave different weights");
    assert_eq!(s1, s2, "same seed gave different diagnostics");
    assert_ne!(w1, w3, "different seeds gave the same weights");
}

/// Saving after 2 updates and resuming from the file gives, after 2 more, exactly the weights,
/// optimizer state and diagnostics of an uninterrupted 4-update run (with observation and
/// reward normalization on, so that their statistics are covered too).
#[test]
fn checkpoint_resumes_exactly() {
    tch::set_num_threads(1);
    let cfg = PpoConfig {
        num_steps: 64,
        num_envs: 2,
        num_minibatches: 4,
        update_epochs: 2,
        normalize_obs: true,
        normalize_reward: true,
        learning_rate: pnp_learner::Schedule::Linear { start: 1e-3, end: 1e-4 },
        ..ppo_config()
    };
    let strip = |log: Vec<pnp_learner::train::UpdateLog>| -> Vec<UpdateStats> {
        log.into_iter().map(|r| UpdateStats { samples_per_s: 0.0, update_seconds: 0.0, ..r.stats }).collect()
    };
    let mut a = Ppo::new(cfg.clone(), 4, 2, 9, 512, tch::Device::Cpu).unwrap();
    let mut col_a = reach_collector(&cfg, 10);
    let full = strip(train(&mut a, &mut col_a, 512, env_reward, |_, _| true).unwrap());

    let mut b = Ppo::new(cfg.clone(), 4, 2, 9, 512, tch::Device::Cpu).unwrap();
    let mut col_b = reach_collector(&cfg, 10);
    let mut first = strip(train(&mut b, &mut col_b, 256, env_reward, |_, _| true).unwrap());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ppo.ckpt");
    b.save_checkpoint(&path, &reach_layout()).unwrap();
    drop(b);
    let mut c = Ppo::load_checkpoint(&path, &reach_layout(), tch::Device::Cpu).unwrap();
    first.extend(strip(train(&mut c, &mut col_b, 512, env_reward, |_, _| true).unwrap()));
    assert_eq!(full, first, "resumed diagnostics differ");
    assert_eq!(weights(&a), weights(&c), "resumed weights differ");
    assert_eq!(a.counters, c.counters);
    assert_eq!(a.obs_norm, c.obs_norm);
    let sa = a.optimizer.state_tensors();
    let sc = c.optimizer.state_tensors();
    for (k, v) in sa {
        assert!(v.equal(&sc[&k]), "optimizer state `{k}` differs");
    }
}

#[test]
fn checkpoint_refuses_another_layout_and_damage() {
    let cfg = PpoConfig { num_steps: 8, num_envs: 1, num_minibatches: 1, ..ppo_config() };
    let ppo = Ppo::new(cfg, 4, 2, 1, 100, tch::Device::Cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ppo.ckpt");
    ppo.save_checkpoint(&path, &reach_layout()).unwrap();
    let other = ObsLayout::new("reach-swapped", &["y", "x", "dx", "dy"]);
    let err = format!("{:#}", Ppo::load_checkpoint(&path, &other, tch::Device::Cpu).err().unwrap());
    assert!(err.contains("reach-swapped") && err.contains("`reach`"), "{err}");
    let mut bytes = std::fs::read(&path).unwrap();
    let n = bytes.len();
    bytes[n - 3] ^= 0x55;
    std::fs::write(&path, bytes).unwrap();
    let err = format!("{:#}", Ppo::load_checkpoint(&path, &reach_layout(), tch::Device::Cpu).err().unwrap());
    assert!(err.contains("checksum"), "{err}");
}

/// A policy file records the action mode it was trained in; the plain weight blob does not, and
/// both load into the same policy.
#[test]
fn a_policy_file_records_its_action_mode() {
    let cfg = PpoConfig { num_steps: 8, num_envs: 1, num_minibatches: 1, ..ppo_config() };
    let ppo = Ppo::new(cfg.clone(), 4, 2, 1, 100, tch::Device::Cpu).unwrap();
    let file = ppo.encode_policy_file(&reach_layout(), "residual").unwrap();
    let blob = ppo.encode_nets(&reach_layout()).unwrap();
    let header = |b: &[u8]| pnp_common::nets::checkpoint::decode_net(std::path::Path::new("policy.pt"), b, pnp_common::nets::NET_ACTOR_CRITIC).unwrap().0;
    assert_eq!(header(&file).action_mode.as_deref(), Some("residual"));
    assert_eq!(header(&blob).action_mode, None);
    let mut other = Ppo::new(cfg, 4, 2, 2, 100, tch::Device::Cpu).unwrap();
    other.load_nets_bytes(std::path::Path::new("policy.pt"), &file, &reach_layout()).unwrap();
    assert_eq!(weights(&other), weights(&ppo));
}

/// With a target KL far below what one minibatch step produces, the update stops at the first
/// minibatch whose approx_kl exceeds 1.5 * target_kl, without applying it: the first minibatch
/// (ratio 1, KL 0) is applied, the second trips the limit.
#[test]
fn target_kl_stops_the_update_early() {
    tch::set_num_threads(1);
    let cfg = PpoConfig { num_steps: 128, num_envs: 2, num_minibatches: 4, update_epochs: 10, target_kl: Some(1e-6), ..ppo_config() };
    let mut ppo = Ppo::new(cfg.clone(), 4, 2, 3, 1000, tch::Device::Cpu).unwrap();
    let mut col = reach_collector(&cfg, 4);
    let log = train(&mut ppo, &mut col, 256, env_reward, |_, _| true).unwrap();
    let s = &log[0].stats;
    assert!(s.stopped_by_target_kl, "{s:?}");
    assert_eq!(s.minibatches_done, 1, "{s:?}");
    // approx_kl averages the last epoch's evaluated minibatches (SB3's logging): 0 and the
    // second one's KL, which exceeded 1.5e-6.
    assert!(s.approx_kl > 0.75e-6, "{s:?}");
}

#[test]
fn config_errors_name_the_key() {
    let cfg = PpoConfig { num_minibatches: 30, ..PpoConfig::thesis() };
    let err = cfg.validate().unwrap_err();
    assert!(err.contains("ppo.num_minibatches") && err.contains("2048 / 30"), "{err}");
    let cfg = PpoConfig { gae_lambda: 1.5, ..PpoConfig::thesis() };
    assert!(cfg.validate().unwrap_err().contains("ppo.gae_lambda"));
}
