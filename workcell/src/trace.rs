//! Records an expert episode as a [`RenderTrace`] for `pnp render`.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::CellError;
use crate::cell::{GripState, Workcell, gripper, layout};
use crate::config::{EpisodeMode, WorkcellConfig};
use crate::expert::{Expert, ExpertConfig};
use crate::render::{RenderTrace, RobotBase, Slot, TraceStep};
use crate::replay::{BodyKind, GripPhase, Pose, Replay, ReplayBody, ReplayStep, Solid};
use crate::task::{PnpEnv, ResetOptions, StepInfo};

/// Runs one expert episode with `seed` and records what the pictures need.
pub fn trace_expert_episode(mut cfg: WorkcellConfig, seed: u64) -> Result<(RenderTrace, StepInfo), CellError> {
    crate::eval::expert_drive(&mut cfg);
    let mut expert = Expert::new(ExpertConfig::default());
    trace_episode(cfg, seed, "expert", |env, _, first| {
        if first {
            expert.reset(env);
        }
        expert.act(env).to_vec()
    })
}

/// One whole-task episode of any policy, named `who` in the pictures' title: `act(env, obs,
/// first_step)` gives the normalised action (a learned policy's mean, for one); the same reset
/// as evaluation's episode `seed`.
pub fn trace_episode(mut cfg: WorkcellConfig, seed: u64, who: &str, mut act: impl FnMut(&PnpEnv, &[f32], bool) -> Vec<f32>) -> Result<(RenderTrace, StepInfo), CellError> {
    cfg.task.episode_mode = EpisodeMode::TerminateOnSuccess;
    let mut env = PnpEnv::new(cfg.clone())?;
    env.reset(seed, ResetOptions::default())?;
    let mut obs = vec![0f32; env.obs_dim()];
    env.observe(&mut obs);
    let mut first = true;
    let (pick, place) = env.targets();
    let active = env.info().active;
    let mut steps = Vec::new();
    let mut replay = Replay { bodies: replay_bodies(env.cell(), pick, place), steps: Vec::new() };
    let mut events = Vec::new();
    let mut last = *env.info();
    loop {
        let a = pnp_common::action::clip(&act(&env, &obs, first));
        first = false;
        let out = env.step(&a, &mut obs)?;
        let i = out.info;
        let f = env.cell().flange_pose().translation.vector;
        let (t, _) = env.cell().target();
        steps.push(TraceStep {
            flange: f.into(),
            target: t.into(),
            stage: i.stage,
            e_pick: (f - pick).norm(),
            e_place: (f - place).norm(),
            gripper_closed: env.cell().grip_state().fingers_closing() || env.cell().grip_state() == GripState::Holding,
            contact_force_n: i.contact_force_n,
        });
        replay.steps.push(replay_step(env.cell()));
        let k = steps.len() - 1;
        if i.stage == 1 && last.stage == 0 {
            events.push((k, "grip".to_string()));
        }
        if i.grip_failures > last.grip_failures {
            events.push((k, "grip failed".to_string()));
        }
        if i.picked && !last.picked {
            events.push((k, "lifted clear".to_string()));
        }
        if i.stage == 2 && last.stage == 1 {
            events.push((k, "released in tolerance".to_string()));
        }
        if let (Some(s), None) = (i.seated, last.seated) {
            events.push((k, if s { "seated" } else { "not seated" }.to_string()));
        }
        if i.safety_violations > last.safety_violations {
            events.push((k, "safety violation".to_string()));
        }
        last = i;
        if out.terminated || out.truncated {
            break;
        }
    }
    let p = &cfg.pallet;
    let half = [p.footprint_m[0] / 2.0, p.footprint_m[1] / 2.0];
    let height = p.wall_top_m(cfg.layout.nesting_pitch_m);
    let placed = layout::pallets_already_placed(&cfg.layout, active);
    let slot = |seat: nalgebra::Vector3<f64>, occupied: bool| Slot {
        centre_xy: [seat.x, seat.y],
        half_extents_xy: half,
        z_bottom: seat.z,
        z_top: seat.z + height,
        occupied,
    };
    let n = cfg.layout.pallet_count;
    let pick_slots = (0..n).map(|j| slot(layout::pick_seat(&cfg.layout, j), !placed[j as usize])).collect();
    let place_slots = (0..n).map(|j| slot(layout::place_seat(&cfg.layout, j), placed[j as usize])).collect();
    let (ped_h, ped_r) = env.cell().arm().pedestal_height_radius_m();
    let trace = RenderTrace {
        title: format!("{who} · {} · seed {seed} · pallet {active}", cfg.scenario),
        dt_s: cfg.timing.env_dt_s(),
        steps,
        pick_slots,
        place_slots,
        active_pick: pick.into(),
        active_place: place.into(),
        events,
        robot_base: RobotBase { centre_xy: [0.0, 0.0], radius_m: ped_r, height_m: ped_h },
        replay,
    };
    Ok((trace, last))
}

// ---- the 3-D replay (`crate::replay`) ---------------------------------------------------------

const LINK_YELLOW: [f32; 4] = [0.95, 0.72, 0.05, 1.0];
const BASE_GREY: [f32; 4] = [0.28, 0.28, 0.30, 1.0];
const PALM_GREY: [f32; 4] = [0.62, 0.63, 0.66, 1.0];
const FINGER_DARK: [f32; 4] = [0.12, 0.12, 0.14, 1.0];
const PALLET_GREY: [f32; 4] = [0.62, 0.66, 0.72, 1.0];
const PALLET_ACTIVE: [f32; 4] = [0.10, 0.35, 0.90, 1.0];
const PICK_GREEN: [f32; 4] = [0.10, 0.80, 0.20, 1.0];
const PLACE_MAGENTA: [f32; 4] = [0.85, 0.10, 0.60, 1.0];
const STAND_BROWN: [f32; 4] = [0.42, 0.37, 0.32, 1.0];
const FORCE_RED: [f32; 4] = [1.0, 0.08, 0.05, 0.6];
/// Radius of the pick and place target markers (m).
const TARGET_MARKER_M: f64 = 0.03;

fn body(name: impl Into<String>, kind: BodyKind, colour: [f32; 4], solids: Vec<Solid>, animated: bool) -> ReplayBody {
    ReplayBody { name: name.into(), kind, colour, solids, animated, extras: Default::default() }
}

fn arr(p: impl Into<[f64; 3]>) -> [f64; 3] {
    p.into()
}

/// The stands' boxes (centre, half extents), as `Workcell::reset` builds them.
fn stands(cfg: &WorkcellConfig) -> [([f64; 3], [f64; 3]); 2] {
    let l = &cfg.layout;
    [(layout::pick_target(l, 0), layout::pick_target(l, 3), l.pick_stand_top_m), (layout::place_target(l, 0), layout::place_target(l, 3), l.place_stand_top_m)].map(|(a, b, top)| {
        let c = (a + b) / 2.0;
        ([c.x, c.y, top / 2.0], [(b.x - a.x).abs() / 2.0 + 0.35, (b.y - a.y).abs() / 2.0 + 0.35, top / 2.0])
    })
}

/// The pallet's parts as boxes and a cylinder, in its own frame (origin at the underside's
/// centre, z up): the band (its chamfer left out), the base plate, the nest walls, the boss
/// (`cell::pallet`'s compound shape).
fn pallet_solids(cfg: &WorkcellConfig) -> Vec<Solid> {
    let p = &cfg.pallet;
    let (fx, fy) = (p.footprint_m[0] / 2.0, p.footprint_m[1] / 2.0);
    let (bx, by) = crate::cell::pallet::band_half_extents(p);
    let (h, t, bt, wt) = (p.band_height_m, p.band_thickness_m, p.base_plate_thickness_m, p.wall_thickness_m);
    let cuboid = |centre: [f64; 3], half_extents: [f64; 3]| Solid::Cuboid { centre, half_extents };
    let mut s = Vec::new();
    for sx in [-1.0, 1.0] {
        s.push(cuboid([sx * (bx - t / 2.0), 0.0, h / 2.0], [t / 2.0, by, h / 2.0]));
    }
    for sy in [-1.0, 1.0] {
        s.push(cuboid([0.0, sy * (by - t / 2.0), h / 2.0], [bx - t, t / 2.0, h / 2.0]));
    }
    s.push(cuboid([0.0, 0.0, h + bt / 2.0], [fx, fy, bt / 2.0]));
    let (z0, z1) = (h + bt, p.wall_top_m(cfg.layout.nesting_pitch_m));
    let (zc, wh) = ((z0 + z1) / 2.0, (z1 - z0) / 2.0);
    for sx in [-1.0, 1.0] {
        s.push(cuboid([sx * (fx - wt / 2.0), 0.0, zc], [wt / 2.0, fy, wh]));
    }
    for sy in [-1.0, 1.0] {
        s.push(cuboid([0.0, sy * (fy - wt / 2.0), zc], [fx - wt, wt / 2.0, wh]));
    }
    s.push(Solid::Cylinder { a: [0.0, 0.0, z0], b: [0.0, 0.0, z0 + p.boss_height_m], radius_m: p.boss_diameter_m / 2.0 });
    s
}

/// The cell's bodies for the replay, in the order [`replay_step`] gives their poses: the base and
/// the six links, the palm and the three fingers, the pallets, the pick and place targets, the two
/// stands, the contact-force marker.
fn replay_bodies(cell: &Workcell, pick: Vector3<f64>, place: Vector3<f64>) -> Vec<ReplayBody> {
    let cfg = cell.config();
    let arm = cell.arm();
    let (ped_h, ped_r) = arm.pedestal_height_radius_m();
    let mut base = vec![Solid::Cylinder { a: [0.0, 0.0, 0.0], b: [0.0, 0.0, ped_h], radius_m: ped_r }];
    base.extend(arm.base_capsules().iter().map(|c| Solid::Capsule { a: arr(c.a), b: arr(c.b), radius_m: c.radius_m }));
    let mut bodies = vec![body("base", BodyKind::Link, BASE_GREY, base, false)];
    for (i, joint) in arm.spec().joints.iter().enumerate() {
        let solids = arm.link_capsules().iter().filter(|c| c.frame_index == i).map(|c| Solid::Capsule { a: arr(c.a), b: arr(c.b), radius_m: c.radius_m }).collect();
        let mut b = body(format!("J{}", i + 1), BodyKind::Link, LINK_YELLOW, solids, true);
        b.extras.insert("joint".into(), joint.name.clone().into());
        bodies.push(b);
    }
    // The palm and the fingers as `Workcell::reset` builds them; the flange frame's z points down
    // the tool.
    let g = &cfg.gripper;
    let palm_len = g.pad_top_below_flange_m - 0.02;
    bodies.push(body("palm", BodyKind::Palm, PALM_GREY, vec![Solid::Cylinder { a: [0.0; 3], b: [0.0, 0.0, palm_len], radius_m: g.open_radius_m + g.pad_thickness_m + 0.006 }], true));
    let pad_half_h = (g.pad_bottom_below_flange_m - g.pad_top_below_flange_m) / 2.0;
    for i in 0..3 {
        let pad = Solid::Cuboid { centre: [0.0; 3], half_extents: [g.pad_thickness_m / 2.0, g.pad_width_m / 2.0, pad_half_h] };
        // A stem from the pad up to the palm (drawn only; the collider is the pad).
        let stem = Solid::Cuboid { centre: [0.0, 0.0, -(pad_half_h + 0.01)], half_extents: [g.pad_thickness_m / 2.0, g.pad_width_m / 4.0, 0.01] };
        bodies.push(body(format!("finger{i}"), BodyKind::Finger, FINGER_DARK, vec![pad, stem], true));
    }
    let pallet = pallet_solids(cfg);
    for i in 0..cfg.layout.pallet_count {
        let active = i == cell.active();
        let mut b = body(format!("pallet{i:02}"), BodyKind::Pallet, if active { PALLET_ACTIVE } else { PALLET_GREY }, pallet.clone(), true);
        b.extras.insert("index".into(), i.into());
        b.extras.insert("active".into(), active.into());
        bodies.push(b);
    }
    let marker = |c: Vector3<f64>| vec![Solid::Sphere { centre: arr(c), radius_m: TARGET_MARKER_M }];
    bodies.push(body("pick_target", BodyKind::Target, PICK_GREEN, marker(pick), false));
    bodies.push(body("place_target", BodyKind::Target, PLACE_MAGENTA, marker(place), false));
    for (name, (centre, half_extents)) in ["pick_stand", "place_stand"].into_iter().zip(stands(cfg)) {
        bodies.push(body(name, BodyKind::Stand, STAND_BROWN, vec![Solid::Cuboid { centre, half_extents }], false));
    }
    bodies.push(body("contact_force", BodyKind::ForceMarker, FORCE_RED, vec![Solid::Sphere { centre: [0.0; 3], radius_m: 1.0 }], true));
    bodies
}

/// Every body's pose now, in [`replay_bodies`]' order, with the joints and the gripper.
fn replay_step(cell: &Workcell) -> ReplayStep {
    let cfg = cell.config();
    let arm = cell.arm();
    let q = cell.joint_positions();
    let frames = arm.joint_frames(&q);
    let flange = cell.flange_pose();
    let mut poses = vec![Pose::IDENTITY];
    poses.extend(frames.iter().map(Pose::from_isometry));
    poses.push(Pose::from_isometry(&flange));
    for (i, p) in cell.finger_positions().iter().enumerate() {
        // The finger's body turns with the palm, its x axis along its radial direction.
        let u = gripper::finger_direction(i);
        let rot = flange.rotation * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), u.y.atan2(u.x));
        poses.push(Pose::from_isometry(&Isometry3::from_parts(Translation3::from(Vector3::from(*p)), rot)));
    }
    poses.extend((0..cfg.layout.pallet_count).map(|i| Pose::from_isometry(&cell.pallet_pose(i))));
    // Targets and stands carry their place in their solids.
    poses.extend([Pose::IDENTITY; 4]);
    let pads = flange * nalgebra::Point3::new(0.0, 0.0, gripper::pad_centre_below_flange_m(&cfg.gripper));
    poses.push(Pose { translation: [pads.x, pads.y, pads.z], rotation: Pose::IDENTITY.rotation });
    let grip = match cell.grip_state() {
        GripState::Open => GripPhase::Open,
        GripState::Closing { .. } => GripPhase::Closing,
        GripState::Holding => GripPhase::Engaged,
        GripState::Failed => GripPhase::Failed,
        GripState::Opening => GripPhase::Opening,
    };
    ReplayStep { poses, joints_rad: q, grip, finger_strokes_m: cell.finger_strokes() }
}
