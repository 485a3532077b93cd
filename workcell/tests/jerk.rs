//! The flange jerk reported with every evaluation (thesis ch. 3's reason for the action filter):
//! the workcell's own figure, the one the cluster's evaluation recovers from the observations,
//! and what the filter does to a jittery policy.

use pnp_workcell::WorkcellConfig;
use pnp_workcell::config::ActionMode;
use pnp_workcell::task::{ACT_DIM, PnpEnv, ResetOptions, filter, obs};
use rand::{Rng, SeedableRng};

/// Runs one episode of a jittery delta-mode policy (uniform in [-1, 1]) and returns the env's
/// jerk sum and terms, and the flange path its observations hold.
fn jittery_episode(layout: &str, filtered: bool, steps: usize) -> (f64, u32, Vec<[f64; 3]>) {
    let mut cfg = WorkcellConfig::scenario("smooth").unwrap();
    cfg.motion.action_mode = ActionMode::Delta;
    cfg.motion.filter.enabled = filtered;
    cfg.task.obs_layout = layout.into();
    let features = obs::features(layout).unwrap();
    let mut env = PnpEnv::new(cfg).unwrap();
    let mut o = vec![0f32; env.obs_dim()];
    env.reset(11, ResetOptions::default()).unwrap();
    env.observe(&mut o);
    let mut path = vec![obs::flange_position(&features, &o)];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut info = *env.info();
    for _ in 0..steps {
        let mut a = [0f32; ACT_DIM];
        for x in &mut a[..4] {
            *x = rng.random_range(-1.0..1.0);
        }
        a[4] = -1.0;
        let out = env.step(&a, &mut o).unwrap();
        path.push(obs::flange_position(&features, &o));
        info = out.info;
        if out.terminated || out.truncated {
            break;
        }
    }
    (info.jerk_sum_m_s3, info.jerk_terms, path)
}

/// The cluster's evaluation computes the jerk from the observed flange positions; it must be
/// the workcell's, scaled layout or raw.
#[test]
fn the_jerk_from_observations_is_the_workcells() {
    for layout in ["thesis", "sensing:scaled"] {
        let (sum, terms, path) = jittery_episode(layout, false, 60);
        assert_eq!(terms as usize, path.len() - 3, "{layout}: one term per step after the third");
        let from_obs = filter::jerk(&path, 10.0 / 240.0) * terms as f64;
        assert!(sum > 0.0);
        assert!((from_obs - sum).abs() <= 1e-3 * sum, "{layout}: from observations {from_obs} vs the workcell's {sum}");
    }
}

/// A policy that jumps around its target every step moves the arm jerkily; the filter (one-euro,
/// slew limit) smooths part of that out (measured: 46.9 against 38.1 m/s^3; the arm's own speed
/// and acceleration limits already smooth the rest).
#[test]
fn the_filter_lowers_a_jittery_policys_jerk() {
    let (raw, n_raw, _) = jittery_episode("thesis", false, 120);
    let (smooth, n_smooth, _) = jittery_episode("thesis", true, 120);
    let (raw, smooth) = (raw / n_raw as f64, smooth / n_smooth as f64);
    assert!(smooth < 0.9 * raw, "mean jerk with the filter {smooth:.2} vs without {raw:.2} m/s^3");
}
