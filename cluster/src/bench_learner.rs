//! Benchmarks (figures, not tests): AIRL discriminator updates per second next to imitation's,
//! and [`bench_learner`], the figures behind `pnp bench learner --json`.

use std::time::Instant;

use anyhow::Context;
use serde_json::json;

use pnp_discriminator::trainer::{Airl, AirlConfig};
use pnp_discriminator::transitions::Transitions;
use pnp_common::nets::RewardNetArch;
use pnp_learner::bench::{bench_config, reference_figures, BenchOpts};
use pnp_common::rng::LearnerRng;
use pnp_learner::Ppo;

fn random_transitions(n: usize, od: usize, ad: usize, rng: &mut LearnerRng) -> Transitions {
    let mut t = Transitions::new(od, ad);
    for _ in 0..n {
        let a: Vec<f32> = rng.normals(ad).iter().map(|x| x.clamp(-1.0, 1.0)).collect();
        t.push(&rng.normals(od), &a, &rng.normals(od), false);
    }
    t
}

/// Seconds per discriminator update with the thesis's settings (`demo_batch_size` 256 from a
/// full 50,000-transition replay buffer, imitation's `BasicShapedRewardNet` sizes with a
/// state-only g), log-probabilities from a `[256, 256]` generator policy.
pub fn time_disc_update(opts: &BenchOpts) -> anyhow::Result<f64> {
    let device = opts.tch_device()?;
    let (od, ad) = (opts.obs_dim, opts.act_dim);
    let mut rng = LearnerRng::seed_from_u64(0);
    let cfg = AirlConfig::thesis(RewardNetArch::shaped_state_only(od as i64, ad as i64, 0.99));
    let mut airl = Airl::new(cfg, vec![("pick".into(), random_transitions(4096, od, ad, &mut rng))], 0, device)?;
    airl.store_gen("pick", &random_transitions(50_000, od, ad, &mut rng))?;
    let ppo = Ppo::new(bench_config(opts)?, od, ad, 0, 1, device)?;
    let lp = |o: &[f32], a: &[f32]| ppo.log_prob(o, a);
    for _ in 0..5 {
        airl.train_disc("pick", &lp)?;
    }
    let n = 20 * opts.repeats.max(1);
    let t0 = Instant::now();
    for _ in 0..n {
        airl.train_disc("pick", &lp)?;
    }
    Ok(t0.elapsed().as_secs_f64() / n as f64)
}

/// Everything `pnp bench learner --json` reports: PPO update throughput and AIRL discriminator
/// updates per second, ours and (with `opts.with_reference`) Stable-Baselines3's and
/// imitation's measured in the same run with the same thread count, and the ratios
/// `ppo_vs_sb3_update_ratio` and `airl_vs_imitation_update_ratio` (reference time / ours).
pub fn bench_learner(opts: &BenchOpts) -> anyhow::Result<serde_json::Value> {
    let mut out = pnp_learner::bench::bench_ppo(&BenchOpts { with_reference: false, ..opts.clone() })?;
    let threads = opts.apply_threads();
    let disc = time_disc_update(opts)?;
    out["airl_disc_update_seconds"] = json!(disc);
    out["airl_disc_updates_per_s"] = json!(1.0 / disc);
    out["airl_config"] = json!("demo_batch_size 256 + 256 replay samples (capacity 50,000), shaped reward net [32] / [32, 32], state-only g");
    if opts.with_reference {
        let r = reference_figures(opts, threads, true, true)?;
        let imit = r["airl_disc_update_seconds"].as_f64().context("no airl_disc_update_seconds from imitation")?;
        pnp_learner::bench::add_sb3_figures(&mut out, &r)?;
        out["imitation_disc_update_seconds"] = json!(imit);
        out["imitation_disc_updates_per_s"] = json!(1.0 / imit);
        out["airl_vs_imitation_update_ratio"] = json!(imit / disc);
    }
    out["load_average_1min"] = json!(std::fs::read_to_string("/proc/loadavg").ok().and_then(|s| s.split_whitespace().next().map(String::from)));
    Ok(out)
}
