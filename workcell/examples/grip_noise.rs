//! The grip command's hysteresis against the thesis's raw g, measured (docs/results.md, "The
//! grip"): the expert carries from a place start with N(0, sigma^2) added to its g, and we count
//! the pallets it places, for raw g (h = 0) and h = 0.5.
//!
//! `cargo run --release -p pnp-workcell --example grip_noise -- [episodes]`

use pnp_workcell::WorkcellConfig;
use pnp_workcell::expert::{Expert, ExpertConfig};
use pnp_workcell::task::{ACT_DIM, EpisodeStart, PnpEnv, ResetOptions};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

fn main() {
    let episodes: u64 = std::env::args().nth(1).map_or(100, |s| s.parse().expect("episodes"));
    println!("| sigma of the noise on g | placed, raw g | placed, hysteresis 0.5 |");
    println!("|---|---|---|");
    for sigma in [0.3, 0.5, 0.8] {
        let rates: Vec<String> = [0.0, 0.5]
            .iter()
            .map(|&h| {
                let n = places(h, sigma, episodes);
                let [lo, hi] = pnp_workcell::eval::wilson_95(n, episodes);
                format!("{:.1}% [{:.1}, {:.1}]", 100.0 * n as f64 / episodes as f64, 100.0 * lo, 100.0 * hi)
            })
            .collect();
        println!("| {sigma} | {} | {} |", rates[0], rates[1]);
    }
}

fn places(h: f64, sigma: f64, episodes: u64) -> u64 {
    let mut cfg = WorkcellConfig::scenario("smooth").unwrap();
    cfg.motion.grip_hysteresis = h;
    let mut env = PnpEnv::new(cfg).unwrap();
    let mut expert = Expert::new(ExpertConfig::default());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let noise = Normal::new(0.0, sigma).unwrap();
    let mut obs = vec![0f32; env.obs_dim()];
    let mut placed = 0;
    for seed in 0..episodes {
        env.reset(1000 + seed, ResetOptions { start: EpisodeStart::Holding, ..Default::default() }).unwrap();
        expert.reset(&env);
        loop {
            let mut a: [f32; ACT_DIM] = expert.act(&env);
            a[4] = (a[4] as f64 + noise.sample(&mut rng)).clamp(-1.0, 1.0) as f32;
            let out = env.step(&a, &mut obs).unwrap();
            if out.terminated || out.truncated {
                placed += out.info.placed as u64;
                break;
            }
        }
    }
    placed
}
