//! The two-thread update (`parallel_nets`) computes what the sequential one-thread update
//! computes. Its own test binary: it changes libtorch's global thread count.

use pnp_learner::bench::random_rollout;
use pnp_learner::{NetConfig, Ppo, PpoConfig};

fn run(threads: i32, target_kl: Option<f64>) -> (Vec<(String, Vec<f32>)>, pnp_learner::UpdateStats) {
    tch::set_num_threads(threads);
    let cfg = PpoConfig {
        num_steps: 256,
        num_minibatches: 4,
        update_epochs: 3,
        clip_coef_vf: Some(0.2),
        ent_coef: 0.01,
        target_kl,
        net: NetConfig { pi_hidden: vec![64, 64], vf_hidden: vec![32], ..Default::default() },
        ..PpoConfig::default()
    };
    let mut ppo = Ppo::new(cfg, 6, 3, 4, 1, tch::Device::Cpu).unwrap();
    let buf = random_rollout(&ppo, 256, 1);
    let mut stats = ppo.update(&buf);
    stats.samples_per_s = 0.0;
    stats.update_seconds = 0.0;
    let mut w: Vec<_> = ppo.vs.variables().into_iter().map(|(k, t)| (k, Vec::<f32>::try_from(t.flatten(0, -1)).unwrap())).collect();
    w.sort_by(|a, b| a.0.cmp(&b.0));
    (w, stats)
}

#[test]
fn parallel_update_equals_sequential_update() {
    for target_kl in [None, Some(0.002), Some(0.8)] {
        let (w_par, s_par) = run(2, target_kl);
        let (w_seq, s_seq) = run(1, target_kl);
        assert!(s_par.parallel_nets && !s_seq.parallel_nets);
        assert_eq!(s_par.minibatches_done, s_seq.minibatches_done, "{s_par:?} vs {s_seq:?}");
        println!("target_kl {target_kl:?}: {} minibatches applied", s_par.minibatches_done);
        for ((k, a), (_, b)) in w_par.iter().zip(&w_seq) {
            let d = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
            assert!(d <= 1e-6, "{k}: parallel and sequential weights differ by {d} (target_kl {target_kl:?})");
        }
        for (name, x, y) in [("policy_loss", s_par.policy_loss, s_seq.policy_loss), ("value_loss", s_par.value_loss, s_seq.value_loss), ("approx_kl", s_par.approx_kl, s_seq.approx_kl)] {
            assert!((x.is_nan() && y.is_nan()) || (x - y).abs() <= 1e-6 * y.abs().max(1.0), "{name}: {x} vs {y}");
        }
    }
}
