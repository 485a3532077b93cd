//! Residual action mode: the blind expert runs inside the environment and the policy's x, y, z,
//! phi shift its command by a bounded amount.

use pnp_workcell::WorkcellConfig;
use pnp_workcell::config::ActionMode;
use pnp_workcell::eval::{evaluate_expert, evaluate_policy};
use pnp_workcell::task::{ACT_DIM, PnpEnv, ResetOptions};
use rand::{Rng, SeedableRng};

fn residual(scenario: &str) -> WorkcellConfig {
    let mut cfg = WorkcellConfig::scenario(scenario).unwrap();
    cfg.motion.action_mode = ActionMode::Residual;
    cfg
}

/// A zero correction is the expert: the same picks and places, episode for episode, in as
/// many steps. (Not the same seats: the expert's command goes through the f32 action, the base's
/// does not, and a sub-micrometre difference at the release decides some seats either way; over
/// 200 worn episodes both seat about 75%, docs/results.md.)
#[test]
fn a_zero_residual_does_what_the_expert_does() {
    let expert = evaluate_expert(WorkcellConfig::scenario("worn").unwrap(), 6, 1, |_, _| {}).unwrap();
    let zero = evaluate_policy(residual("worn"), "zero", 6, 1, |_| vec![0.0; ACT_DIM], |_, _| {}).unwrap();
    assert!(expert.place >= 5.0 / 6.0, "the expert places in worn: {expert:?}");
    assert_eq!((zero.pick, zero.place, zero.env_steps), (expert.pick, expert.place, expert.env_steps), "zero residual {zero:?} vs expert {expert:?}");
}

/// Whatever the policy outputs, the flange target stays within `residual_max` of the expert's
/// (and is the expert's until the grip holds), the grip is the expert's, and the state machine
/// still finishes the task under small noise.
#[test]
fn the_correction_is_bounded_and_the_grip_is_the_experts() {
    let cfg = residual("smooth");
    let bound = cfg.motion.residual_max;
    let mut env = PnpEnv::new(cfg).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut obs = vec![0f32; env.obs_dim()];
    env.reset(3, ResetOptions::default()).unwrap();
    let mut placed = false;
    while !env.done() {
        let (base, base_phi, base_close) = env.base_plan().expect("residual mode has a base");
        // Mostly small noise (the task must still get done), sometimes a saturating push.
        let big = rng.random_bool(0.05);
        let mut a = [0f32; ACT_DIM];
        for x in &mut a {
            *x = if big { rng.random_range(-3.0..3.0) } else { rng.random_range(-0.05..0.05) };
        }
        let (target, phi, close) = env.denormalize(&a).unwrap();
        if env.cell().grip_state() != pnp_workcell::cell::GripState::Holding {
            // `residual_while_holding` (the default): the pick is the expert's alone.
            assert_eq!((target, phi), (base, base_phi), "no correction before the grip");
        }
        for i in 0..3 {
            assert!((target[i] - base[i]).abs() <= bound[i] + 1e-9, "axis {i}: {} vs base {}", target[i], base[i]);
        }
        assert!((phi - base_phi).abs() <= bound[3] + 1e-9);
        assert_eq!(close, base_close, "the grip is the expert's whatever g says");
        placed |= env.step(&a, &mut obs).unwrap().info.placed;
    }
    assert!(placed, "the expert with a noisy residual still places");
}

#[test]
fn a_residual_bound_must_be_positive() {
    let mut cfg = residual("smooth");
    cfg.motion.residual_max[2] = 0.0;
    let err = cfg.validate().unwrap_err().to_string();
    assert!(err.contains("motion.residual_max"), "{err}");
}

/// With the action filter on, what the policy outputs before the grip holds (and the workcell
/// ignores) must not leak into the correction afterwards through the filter's state: a policy
/// that flails before the grip and one that outputs zero there run the same episode.
#[test]
fn with_the_filter_the_ignored_correction_does_not_leak() {
    let run = |flail: bool| {
        let mut cfg = residual("smooth");
        cfg.motion.filter.enabled = true;
        let mut env = PnpEnv::new(cfg).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let mut obs = vec![0f32; env.obs_dim()];
        env.reset(4, ResetOptions::default()).unwrap();
        let mut path = Vec::new();
        while !env.done() {
            let holding = env.cell().grip_state() == pnp_workcell::cell::GripState::Holding;
            let mut a = [0f32; ACT_DIM];
            if !holding && flail {
                for x in &mut a {
                    *x = rng.random_range(-1.0..1.0);
                }
            } else if holding {
                a[2] = -0.5;
            }
            let out = env.step(&a, &mut obs).unwrap();
            path.push((out.info.placed, obs.clone()));
        }
        path
    };
    let (calm, flailing) = (run(false), run(true));
    assert!(calm.iter().any(|(placed, _)| *placed), "the episode places");
    assert_eq!(calm, flailing, "the ignored actions changed the episode");
}
