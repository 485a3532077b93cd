//! The grip command's hysteresis (`motion.grip_hysteresis`): between the thresholds the last
//! command holds, so noise on g no longer lets go of a carried pallet.

use pnp_workcell::WorkcellConfig;
use pnp_workcell::expert::{Expert, ExpertConfig};
use pnp_workcell::task::{ACT_DIM, EpisodeStart, PnpEnv, ResetOptions};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

fn cell(h: f64) -> WorkcellConfig {
    let mut cfg = WorkcellConfig::scenario("smooth").unwrap();
    cfg.motion.grip_hysteresis = h;
    cfg
}

#[test]
fn between_the_thresholds_the_last_grip_command_holds() {
    for (h, expected) in [
        (0.0, [true, true, false, false, true]),
        (0.5, [true, true, true, false, false]),
    ] {
        let mut env = PnpEnv::new(cell(h)).unwrap();
        env.reset(1, ResetOptions::default()).unwrap();
        let mut obs = vec![0f32; env.obs_dim()];
        let mut closes = Vec::new();
        for g in [0.7f32, 0.2, -0.3, -0.6, 0.3] {
            let a = [0.0, 0.0, 0.5, 0.0, g];
            closes.push(env.denormalize(&a).unwrap().2);
            env.step(&a, &mut obs).unwrap();
        }
        assert_eq!(closes, expected, "h = {h}");
    }
    let mut bad = cell(0.0);
    bad.motion.grip_hysteresis = 1.0;
    let e = bad.validate().unwrap_err().to_string();
    assert!(e.contains("motion.grip_hysteresis"), "{e}");
}

/// Places of `episodes` place-start episodes by the expert with N(0, sigma^2) added to g.
fn places_with_grip_noise(h: f64, sigma: f64, episodes: u64) -> u64 {
    let mut env = PnpEnv::new(cell(h)).unwrap();
    let mut expert = Expert::new(ExpertConfig::default());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let noise = Normal::new(0.0, sigma).unwrap();
    let mut obs = vec![0f32; env.obs_dim()];
    let mut placed = 0;
    for seed in 0..episodes {
        env.reset(seed, ResetOptions { start: EpisodeStart::Holding, ..Default::default() }).unwrap();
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

/// With noise on g that crosses zero a few times per carry, the raw g drops the pallet; with
/// hysteresis the grip holds through it.
#[test]
fn with_hysteresis_noise_on_g_no_longer_drops_the_pallet() {
    let raw = places_with_grip_noise(0.0, 0.5, 6);
    let held = places_with_grip_noise(0.5, 0.5, 6);
    assert!(raw <= 1, "raw g lets go under noise: {raw} of 6 placed");
    assert!(held >= 5, "with hysteresis the grip holds: {held} of 6 placed");
}
