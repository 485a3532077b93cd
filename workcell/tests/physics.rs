//! Physical sanity of the workcell and determinism of the environment (issue 2, "What it must
//! show"). Run in release: debug rapier is ~150x slower.

use nalgebra::Vector3;
use pnp_workcell::WorkcellConfig;
use pnp_workcell::cell::{ResetSpec, StartState, Workcell, layout, pallet};
use pnp_workcell::config::WearConfig;
use pnp_workcell::expert::{Expert, ExpertConfig};
use pnp_workcell::task::{PnpEnv, ResetOptions};
use rand::SeedableRng;

fn quiet_reset(cfg: &WorkcellConfig, active: u32) -> ResetSpec {
    ResetSpec {
        active,
        column_offsets: [[0.0; 3]; 4],
        frictions: vec![cfg.pallet.friction; cfg.layout.pallet_count as usize],
        spheres: Vec::new(),
        start: StartState::Free { flange: cfg.layout.home_m, phi: 0.0 },
    }
}

/// Holds the arm still at home for `steps` control steps.
fn idle(cell: &mut Workcell, steps: u32) {
    let home = Vector3::from(cell.config().layout.home_m);
    for _ in 0..steps {
        cell.command(home, 0.0, false);
        cell.step(cell.config().timing.physics_steps_per_env_step);
    }
}

/// Where a sideways sweep of the gripper through the walls of pick-stack pallet `victim` starts
/// (45 cm beside it) and ends (10 cm past its centre), with the pads at the height of its walls.
fn sweep_through(cfg: &WorkcellConfig, victim: u32) -> (Vector3<f64>, Vector3<f64>) {
    let target = layout::pick_target(&cfg.layout, victim);
    let wall_z = layout::pick_seat(&cfg.layout, victim).z + cfg.pallet.wall_top_m(cfg.layout.nesting_pitch_m) + 0.12;
    (Vector3::new(target.x + 0.45, target.y, wall_z), Vector3::new(target.x - 0.1, target.y, wall_z))
}

#[test]
fn a_pallet_set_on_a_stand_stays_put() {
    let cfg = WorkcellConfig::scenario("smooth").unwrap();
    let mut cell = Workcell::new(cfg.clone()).unwrap();
    // Pallet 0 sits alone at the bottom of its column once 16, 12, 8, 4 have gone... simpler:
    // every bottom-layer pallet stands on the tray; check all of them over two seconds.
    cell.reset(&quiet_reset(&cfg, 16)).unwrap();
    idle(&mut cell, 48);
    for i in 0..4 {
        let moved = cell.pallet_pose(i).translation.vector - cell.pallet_start_pose(i).translation.vector;
        assert!(moved.norm() < 0.0005, "pallet {i} moved {:?} mm", moved * 1000.0);
        assert!(cell.pallet_is_sleeping(i), "pallet {i} should have come to rest and slept");
    }
}

#[test]
fn a_nested_pallet_sits_at_the_nominal_pitch() {
    let cfg = WorkcellConfig::scenario("smooth").unwrap();
    let mut cell = Workcell::new(cfg.clone()).unwrap();
    cell.reset(&quiet_reset(&cfg, 16)).unwrap();
    idle(&mut cell, 48);
    // Column 0: pallets 0, 4, 8, 12, 16 nested on the pick stand.
    for (lower, upper) in [(0u32, 4u32), (4, 8), (8, 12), (12, 16)] {
        let dz = cell.pallet_pose(upper).translation.z - cell.pallet_pose(lower).translation.z;
        let err = (dz - cfg.layout.nesting_pitch_m).abs();
        assert!(err < 0.0005, "pitch {lower}->{upper} is {dz:.5} m, nominal {}", cfg.layout.nesting_pitch_m);
    }
}

/// The pallet compound's sub-shapes (`cell::pallet::pallet_parts`): band walls 0-3, base plate
/// 4, nest walls 5-8, boss 9.
const BAND_WALLS: std::ops::Range<u32> = 0..4;
const BASE_PLATE: u32 = 4;
const NEST_WALLS: std::ops::Range<u32> = 5..9;

#[test]
fn a_stacked_band_wall_meets_only_the_nest_wall_it_faces() {
    // In a column at rest, a pallet touches the one below through its plate on the four wall
    // tops and each band wall on the one nest wall it faces: eight sub-shape pairs, once the
    // band's corners are relieved. With square corners (the default, and always the active
    // pallet's), each band wall's ends also lie within the prediction distance of the two nest
    // walls beside it, and the pair holds sixteen.
    for relief in [Some(0.006), None] {
        let mut cfg = WorkcellConfig::scenario("smooth").unwrap();
        if let Some(r) = relief {
            cfg.pallet.band_corner_relief_m = r;
        }
        let mut cell = Workcell::new(cfg.clone()).unwrap();
        cell.reset(&quiet_reset(&cfg, 16)).unwrap();
        idle(&mut cell, 2);
        // Column 0 from the bottom: 0, 4, 8, 12, then 16, the active pallet.
        for (lower, upper) in [(0u32, 4u32), (4, 8), (8, 12), (12, 16)] {
            let expect = if relief.is_some() && upper != 16 { 8 } else { 16 };
            let pairs = cell.pallet_contact_subshapes(lower, upper);
            assert_eq!(pairs.len(), expect, "relief {relief:?}, pallets {lower}/{upper}: {pairs:?}");
            let plate_on_tops = pairs.iter().filter(|&&(l, u)| NEST_WALLS.contains(&l) && u == BASE_PLATE).count();
            let band_in_nest = pairs.iter().filter(|&&(l, u)| NEST_WALLS.contains(&l) && BAND_WALLS.contains(&u)).count();
            assert_eq!((plate_on_tops, band_in_nest), (4, expect - 4), "relief {relief:?}, pallets {lower}/{upper}: {pairs:?}");
        }
    }
}

#[test]
fn the_census_counts_the_settling_nests_and_nothing_once_they_sleep() {
    // Four columns of five on the pick stand, the arm at home: while the stacks settle after the
    // reset, the solver works on the 16 nested pairs (sixteen manifolds each at square corners,
    // as above) and the 4 bottom pallets on the stand, and on nothing of the robot's. Once the
    // stacks sleep (0.5 s, 12 control steps), on nothing at all.
    let cfg = WorkcellConfig::scenario("smooth").unwrap();
    let mut cell = Workcell::new(cfg.clone()).unwrap();
    cell.reset(&quiet_reset(&cfg, 16)).unwrap();
    idle(&mut cell, 2);
    let census = cell.contact_census();
    let kinds: Vec<&str> = census.iter().map(|c| c.kinds).collect();
    assert_eq!(kinds, ["pallet-pallet", "pallet-fixed", "robot-pallet", "robot-fixed"]);
    let [nests, stand, robot, robot_fixed] = census[..] else { unreachable!() };
    assert_eq!((nests.pairs, nests.manifolds), (16, 16 * 16), "{census:?}");
    assert!(nests.solver_contacts > 0 && nests.solver_contacts <= 4 * nests.manifolds, "{census:?}");
    assert_eq!(stand.pairs, 4, "{census:?}");
    assert_eq!((robot.pairs, robot_fixed.pairs), (0, 0), "{census:?}");
    idle(&mut cell, 30);
    assert_eq!(cell.awake_pallets(), 0);
    assert!(cell.contact_census().iter().all(|c| c.pairs == 0), "{:?}", cell.contact_census());
}

#[test]
fn a_pallet_pushed_by_the_arm_moves_and_registers_a_contact() {
    let cfg = WorkcellConfig::scenario("smooth").unwrap();
    let mut cell = Workcell::new(cfg.clone()).unwrap();
    cell.reset(&quiet_reset(&cfg, 16)).unwrap();
    // Drive the open gripper sideways through pallet 18 (top layer, column 0, row 1) at the
    // height of its walls, while pallet 16 is the active one.
    let victim = 18;
    let (start, end) = sweep_through(&cfg, victim);
    for _ in 0..60 {
        cell.command(start, 0.0, false);
        cell.step(10);
    }
    let before = cell.pallet_pose(victim).translation.vector;
    let mut max_force: f64 = 0.0;
    let mut collided = false;
    for _ in 0..48 {
        cell.command(end, 0.0, false);
        let c = cell.step(10);
        max_force = max_force.max(c.forbidden_force_n);
        collided |= c.robot_collision;
    }
    let moved = (cell.pallet_pose(victim).translation.vector - before).norm();
    assert!(collided, "the sweep should register a robot collision");
    assert!(max_force > 1.0, "contact normal force {max_force} N");
    assert!(moved > 0.005, "pallet {victim} moved only {moved} m");
}

#[test]
fn the_open_gripper_driven_into_an_empty_stand_registers_a_collision() {
    // The first pallet of the visiting order: nothing has been placed yet, so the place stand's
    // tray is bare. The open gripper (palm and fingers kinematic) goes down into it.
    let cfg = WorkcellConfig::scenario("smooth").unwrap();
    let mut cell = Workcell::new(cfg.clone()).unwrap();
    let first = layout::visiting_order(&cfg.layout)[0];
    cell.reset(&quiet_reset(&cfg, first)).unwrap();
    let over = layout::place_target(&cfg.layout, 0);
    let above = Vector3::new(over.x, over.y, over.z + 0.2);
    for _ in 0..96 {
        cell.command(above, 0.0, false);
        cell.step(10);
    }
    let (mut collided, mut max_force) = (false, 0.0f64);
    for _ in 0..48 {
        cell.command(Vector3::new(over.x, over.y, cfg.motion.workspace_min[2]), 0.0, false);
        let c = cell.step(10);
        collided |= c.robot_collision;
        max_force = max_force.max(c.forbidden_force_n);
    }
    assert_eq!(cell.grip_state(), pnp_workcell::cell::GripState::Open);
    assert!(collided, "the gripper went into the place stand's tray unnoticed");
    assert!(max_force > 1.0, "contact force {max_force} N");
}

#[test]
fn a_failed_grip_parks_its_fingers_in_free_space_and_unparks_on_contact() {
    let cfg = WorkcellConfig::scenario("smooth").unwrap();
    let mut cell = Workcell::new(cfg.clone()).unwrap();
    cell.reset(&quiet_reset(&cfg, 16)).unwrap();
    let victim = 18;
    let (start, end) = sweep_through(&cfg, victim);
    // Close on nothing beside the stack: the closing fails and the fingers park at full stroke.
    let mut failed = false;
    for _ in 0..72 {
        cell.command(start, 0.0, true);
        failed |= cell.step(10).grip_failed;
    }
    assert!(failed, "closing on nothing should fail");
    assert!(cell.fingers_parked(), "a failed grip touching nothing should park its fingers");
    for s in cell.finger_strokes() {
        assert!((s - cfg.gripper.stroke_m).abs() < 0.001, "parked at stroke {s} m, full stroke {}", cfg.gripper.stroke_m);
    }
    // Sweep the closed gripper through pallet 18: the fingers turn dynamic on the first contact.
    let before = cell.pallet_pose(victim).translation.vector;
    let (mut unparked, mut collided) = (false, false);
    for _ in 0..48 {
        cell.command(end, 0.0, true);
        let c = cell.step(10);
        collided |= c.robot_collision;
        unparked |= !cell.fingers_parked();
    }
    assert!(collided, "the sweep should register a robot collision");
    assert!(unparked, "the fingers should have turned dynamic on touching the pallet");
    assert!((cell.pallet_pose(victim).translation.vector - before).norm() > 0.005, "pallet {victim} should have been pushed");
    // Opening unparks them too, and the gripper ends open.
    for _ in 0..48 {
        cell.command(start, 0.0, false);
        cell.step(10);
    }
    assert!(!cell.fingers_parked());
    assert_eq!(cell.grip_state(), pnp_workcell::cell::GripState::Open);
}

#[test]
fn the_gripper_centres_an_off_centre_boss_within_capture_and_fails_outside() {
    // A free pallet on the floor of the pick stand's bottom layer: the gripper closes at the
    // grip height with the boss offset by d along x.
    let outcome = |offset_m: f64| {
        let mut cfg = WorkcellConfig::scenario("smooth").unwrap();
        cfg.layout.pallet_count = 4; // one layer: the active pallet stands on the tray, free to slide
        let mut cell = Workcell::new(cfg.clone()).unwrap();
        let mut spec = quiet_reset(&cfg, 0);
        spec.column_offsets[0] = [offset_m, 0.0, 0.0];
        cell.reset(&spec).unwrap();
        let target = layout::pick_target(&cfg.layout, 0);
        let above = target + Vector3::new(0.0, 0.0, 0.15);
        for _ in 0..72 {
            cell.command(above, 0.0, false);
            cell.step(10);
        }
        for _ in 0..48 {
            cell.command(target, 0.0, false);
            cell.step(10);
        }
        let (mut engaged, mut failed) = (false, false);
        for _ in 0..24 {
            cell.command(target, 0.0, true);
            let c = cell.step(10);
            engaged |= c.grip_engaged;
            failed |= c.grip_failed;
        }
        let boss = cell.pallet_pose(0).translation.vector;
        let flange = cell.flange_pose().translation.vector;
        (engaged, failed, (boss.xy() - flange.xy()).norm())
    };
    let (engaged, failed, residual) = outcome(0.008);
    assert!(engaged && !failed, "8 mm off centre: engaged {engaged} failed {failed}");
    assert!(residual < 0.004, "the fingers should drag the boss toward the axis, residual {residual} m");
    let (engaged, failed, _) = outcome(0.030);
    assert!(!engaged && failed, "30 mm off centre is outside the pads' capture range");
}

#[test]
fn nesting_spheres_change_the_seat() {
    let cfg = WorkcellConfig::scenario("smooth").unwrap();
    let seat_of = |spheres: Vec<pallet::NestSphere>| {
        let mut cell = Workcell::new(cfg.clone()).unwrap();
        // Pallet 16 held above its own slot, then released onto pallet 12.
        let mut spec = quiet_reset(&cfg, 16);
        spec.spheres = spheres;
        let t = layout::pick_target(&cfg.layout, 16);
        spec.start = StartState::Holding { flange: [t.x, t.y, t.z + 0.02], phi: 0.0 };
        cell.reset(&spec).unwrap();
        for _ in 0..24 {
            cell.command(Vector3::new(t.x, t.y, t.z + 0.02), 0.0, true);
            cell.step(10);
        }
        // Release as the expert does: open, dwell in place until the fingers clear, then leave.
        for _ in 0..24 {
            cell.command(Vector3::new(t.x, t.y, t.z + 0.02), 0.0, false);
            cell.step(10);
        }
        for _ in 0..24 {
            cell.command(Vector3::new(t.x, t.y, t.z + 0.10), 0.0, false);
            cell.step(10);
        }
        cell.pallet_pose(16).translation.z - cell.pallet_pose(12).translation.z
    };
    let clean = seat_of(Vec::new());
    assert!((clean - cfg.layout.nesting_pitch_m).abs() < 0.001, "clean seat pitch {clean}");
    // Worn: spheres protruding more than the band clearance hold the pallet up off its seat.
    let wear = WearConfig { sphere_count: 60, sphere_protrusion_m: [0.0015, 0.0020], sphere_radius_m: [0.003, 0.006], ..WearConfig::default() };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let spheres = pallet::sample_nest_spheres(&cfg.pallet, &wear, &mut rng);
    let worn = seat_of(spheres);
    assert!((worn - clean).abs() > 0.002, "spheres should change the seat: clean {clean}, worn {worn}");
}

fn expert_trajectory(scenario: &str, seed: u64) -> Vec<f32> {
    let cfg = WorkcellConfig::scenario(scenario).unwrap();
    let mut env = PnpEnv::new(cfg).unwrap();
    env.reset(seed, ResetOptions::default()).unwrap();
    let mut ex = Expert::new(ExpertConfig::default());
    ex.reset(&env);
    let mut obs = vec![0f32; env.obs_dim()];
    let mut all = Vec::new();
    for _ in 0..200 {
        let a = ex.act(&env);
        let out = env.step(&a, &mut obs).unwrap();
        all.extend_from_slice(&obs);
        all.push(out.reward as f32);
        if out.terminated || out.truncated {
            break;
        }
    }
    all
}

#[test]
fn same_seed_same_trajectory_bit_for_bit() {
    let a = expert_trajectory("worn", 5);
    let b = expert_trajectory("worn", 5);
    assert_eq!(a.len(), b.len());
    assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()), "trajectories differ");
    let c = expert_trajectory("worn", 6);
    assert_ne!(a, c, "another seed should give another trajectory");
}

#[test]
fn a_reset_does_not_depend_on_what_ran_before() {
    let cfg = WorkcellConfig::scenario("worn").unwrap();
    let mut env = PnpEnv::new(cfg).unwrap();
    let mut obs = vec![0f32; env.obs_dim()];
    // Run another episode first, then the one under test.
    env.reset(99, ResetOptions::default()).unwrap();
    for _ in 0..50 {
        env.step(&[0.3, 0.2, 0.1, 0.0, 1.0], &mut obs).unwrap();
    }
    env.reset(5, ResetOptions::default()).unwrap();
    let mut ex = Expert::new(ExpertConfig::default());
    ex.reset(&env);
    let mut after = Vec::new();
    for _ in 0..200 {
        let a = ex.act(&env);
        let out = env.step(&a, &mut obs).unwrap();
        after.extend_from_slice(&obs);
        after.push(out.reward as f32);
        if out.terminated || out.truncated {
            break;
        }
    }
    let fresh = expert_trajectory("worn", 5);
    assert!(after.iter().zip(&fresh).all(|(x, y)| x.to_bits() == y.to_bits()) && after.len() == fresh.len());
}

#[test]
fn bad_actions_are_refused() {
    let mut env = PnpEnv::new(WorkcellConfig::scenario("smooth").unwrap()).unwrap();
    let mut obs = vec![0f32; env.obs_dim()];
    let e = env.step(&[0.0, 0.0, f32::NAN, 0.0, 0.0], &mut obs).unwrap_err().to_string();
    assert!(e.contains("not finite"), "{e}");
    let e = env.step(&[0.0, 0.0], &mut obs).unwrap_err().to_string();
    assert!(e.contains("expected 5"), "{e}");
}
