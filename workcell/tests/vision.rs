//! The stack camera (the `vision` layout's sensor) and the rules that read it: the camera expert,
//! and the sensing expert as the residual base.

use pnp_workcell::WorkcellConfig;
use pnp_workcell::cell::layout;
use pnp_workcell::config::{ActionMode, ResidualBase};
use pnp_workcell::eval::{evaluate_expert_with, evaluate_policy};
use pnp_workcell::expert::ExpertConfig;
use pnp_workcell::task::{ACT_DIM, PnpEnv, ResetOptions};

/// Pose noise past the fingers' capture range (harsh has 15 mm), so that the blind pick misses
/// often and the camera's worth shows in a few episodes.
fn wide_noise() -> WorkcellConfig {
    let mut cfg = WorkcellConfig::scenario("harsh").unwrap();
    cfg.wear.pose_noise_xy_m = 0.025;
    cfg
}

/// The camera reads the active pallet's column offset (its pose at the reset, less the nominal
/// seat): exactly without noise (to f32, the physics' precision), within its noise otherwise,
/// and the `vision` layout's last two inputs are that reading.
#[test]
fn the_camera_reads_the_pick_columns_offset() {
    let mut cfg = wide_noise();
    cfg.task.obs_layout = "vision:scaled".into();
    let sigma = cfg.task.sensor_noise.pick_offset_sigma_m;
    assert!(sigma > 0.0);
    let mut exact_cfg = cfg.clone();
    exact_cfg.task.sensor_noise.pick_offset_sigma_m = 0.0;
    let (mut env, mut exact) = (PnpEnv::new(cfg.clone()).unwrap(), PnpEnv::new(exact_cfg).unwrap());
    let mut obs = vec![0f32; env.obs_dim()];
    let (mut sq, mut n, mut moved) = (0.0, 0, 0);
    for seed in 0..60 {
        for e in [&mut env, &mut exact] {
            e.reset(seed, ResetOptions::default()).unwrap();
        }
        let active = exact.info().active;
        let truth = exact.cell().pallet_pose(active).translation.vector - layout::pick_seat(&cfg.layout, active);
        let exact_reading = exact.sensed_pick_offset();
        for i in 0..2 {
            assert!((exact_reading[i] - truth[i]).abs() < 1e-6, "seed {seed} axis {i}: {exact_reading:?} vs {truth:?}");
            sq += (env.sensed_pick_offset()[i] - truth[i]).powi(2);
            n += 1;
        }
        moved += (truth.xy().norm() > 0.005) as u32;
        env.observe(&mut obs);
        let reading = env.sensed_pick_offset();
        for i in 0..2 {
            assert!((obs[23 + i] as f64 * 0.02 - reading[i]).abs() < 1e-6, "the layout carries the reading");
        }
    }
    let rms = (sq / n as f64).sqrt();
    assert!(rms > 0.5 * sigma && rms < 1.5 * sigma, "the reading's error {rms} m against sigma {sigma} m");
    assert!(moved > 30, "the pose noise moves most columns: {moved} of 60");
}

/// With the camera the expert grips where the column is, so pose noise past the capture range
/// no longer costs picks; blind, it does.
#[test]
fn the_camera_expert_picks_what_pose_noise_makes_the_blind_one_miss() {
    let blind = evaluate_expert_with(wide_noise(), ExpertConfig::default(), 16, 1, |_, _| {}).unwrap();
    let camera = evaluate_expert_with(wide_noise(), ExpertConfig::sensing(true), 16, 1, |_, _| {}).unwrap();
    assert_eq!(camera.policy, "expert-vision");
    assert!(blind.pick <= 0.8, "the blind pick misses under 25 mm of pose noise: {blind:?}");
    assert!(camera.pick >= 0.95 && camera.place >= 0.9, "the camera expert picks and places: {camera:?}");
}

/// Over the sensing base a zero residual is the camera expert (the same picks and places), and
/// the blind expert evaluated in that cell is still the blind rule, not the base.
#[test]
fn over_the_sensing_base_a_zero_residual_is_the_sensing_rule() {
    let mut cfg = wide_noise();
    cfg.motion.action_mode = ActionMode::Residual;
    cfg.motion.residual_base = ResidualBase::Sensing;
    let zero = evaluate_policy(cfg.clone(), "zero", 10, 1, |_| vec![0.0; ACT_DIM], |_, _| {}).unwrap();
    let camera = evaluate_expert_with(wide_noise(), ExpertConfig::sensing(true), 10, 1, |_, _| {}).unwrap();
    assert_eq!((zero.pick, zero.place), (camera.pick, camera.place), "zero residual {zero:?} vs camera expert {camera:?}");
    let blind_here = evaluate_expert_with(cfg, ExpertConfig::default(), 10, 1, |_, _| {}).unwrap();
    let blind = evaluate_expert_with(wide_noise(), ExpertConfig::default(), 10, 1, |_, _| {}).unwrap();
    assert_eq!((blind_here.pick, blind_here.place, blind_here.env_steps), (blind.pick, blind.place, blind.env_steps));
    assert!(blind.pick < zero.pick, "the base is not the blind rule: {blind:?} vs {zero:?}");
}
