//! Hand-made residuals while carrying (residual mode, the default `residual_while_holding`): does
//! any fixed correction seat more often than the blind expert? Which is what a learned residual
//! has to find. Seeds 5000+ (disjoint from every run's).
//! `cargo run --release -p pnp-workcell --example seat_probe -- worn 5000 100`
use pnp_workcell::WorkcellConfig;
use pnp_workcell::config::ActionMode;
use pnp_workcell::eval::evaluate_policy;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let scenario = args.get(1).cloned().unwrap_or("worn".into());
    let seed: u64 = args.get(2).map(|s| s.parse().unwrap()).unwrap_or(5000);
    let episodes: u64 = args.get(3).map(|s| s.parse().unwrap()).unwrap_or(100);
    let mut cfg = WorkcellConfig::scenario(&scenario).unwrap();
    cfg.motion.action_mode = ActionMode::Residual;
    cfg.task.obs_layout = "sensing".into();
    // sensing (raw): 6 e_place, 11 gripped, 12-14 held offset.
    // Near the place (e_place < 6 cm) while holding, the target dz lower (residual_max z is 3 cm).
    let press = |dz: f32| move |o: &[f32]| if o[11] > 0.5 && o[6] < 0.06 { vec![0.0, 0.0, dz / 0.03, 0.0, 0.0] } else { vec![0.0; 5] };
    use rand::SeedableRng;
    use rand_distr::Distribution;
    let noisy = |sx: f32, sz: f32, sphi: f32| {
        let rng = std::cell::RefCell::new(rand_chacha::ChaCha8Rng::seed_from_u64(9));
        move |_o: &[f32]| {
            let mut r = rng.borrow_mut();
            let n = |s: f32, r: &mut rand_chacha::ChaCha8Rng| { let x: f64 = rand_distr::StandardNormal.sample(r); s * x as f32 };
            let v = vec![n(sx, &mut r), n(sx, &mut r), n(sz, &mut r), n(sphi, &mut r), 0.0];
            v
        }
    };
    let probes: Vec<(&str, Box<dyn Fn(&[f32]) -> Vec<f32>>)> = vec![
        ("zero (the expert)", Box::new(|_o: &[f32]| vec![0.0; 5])),
        ("press -1 cm", Box::new(press(-0.01))),
        ("press -2 cm", Box::new(press(-0.02))),
        ("press -3 cm", Box::new(press(-0.03))),
        ("lift +0.5 cm", Box::new(press(0.005))),
        ("xy -0.5 held offset", Box::new(|o: &[f32]| if o[11] > 0.5 { vec![-0.5 * o[12] / 0.02, -0.5 * o[13] / 0.02, 0.0, 0.0, 0.0] } else { vec![0.0; 5] })),
        ("phi +0.02 rad", Box::new(|o: &[f32]| if o[11] > 0.5 && o[6] < 0.06 { vec![0.0, 0.0, 0.0, 0.4, 0.0] } else { vec![0.0; 5] })),
        ("noise xy .08 z .3 phi .05", Box::new(noisy(0.08, 0.3, 0.05))),
    ];
    for (name, p) in probes {
        let r = evaluate_policy(cfg.clone(), name, episodes, seed, |o| p(o), |_, _| {}).unwrap();
        println!(
            "{name:24} pick {:.3} place {:.3} seated {:.3} [{:.3}, {:.3}] steps {:.0} viol {:.2}",
            r.pick, r.place, r.seated, r.seated_ci[0], r.seated_ci[1], r.mean_steps, r.safety_violations_per_episode
        );
    }
}
