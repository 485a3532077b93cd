use std::time::Instant;
use pnp_learner::bench::random_rollout;
use pnp_learner::{Ppo, PpoConfig};
fn main() -> anyhow::Result<()> {
    for (par, threads) in [(false, 2), (true, 2), (false, 1)] {
        tch::set_num_threads(threads);
        let cfg = PpoConfig { parallel_nets: par, ..PpoConfig::thesis() };
        let mut ppo = Ppo::new(cfg.clone(), 8, 5, 0, 1, tch::Device::Cpu)?;
        let buf = random_rollout(&ppo, 2048, 0);
        ppo.update(&buf);
        let t0 = Instant::now();
        for _ in 0..3 { ppo.update(&buf); }
        println!("parallel {par} threads {threads}: {:.3} s/update", t0.elapsed().as_secs_f64() / 3.0);
    }
    Ok(())
}
