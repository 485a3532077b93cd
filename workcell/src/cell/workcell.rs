//! The `Workcell` facade: one rapier world with the stands, 20 pallets, the arm (kinematic links
//! with collision capsules, driven through the Cartesian controller and inverse kinematics) and
//! the gripper. It knows physics only: which pallet is active, where things start and what the
//! noise is come from the task layer in a [`ResetSpec`], so the same spec always gives the same
//! trajectory.
//!
//! A reset rebuilds the world from scratch. That costs well under a millisecond and makes an
//! episode independent of everything simulated before it (warm-start impulses, contact caches
//! and island order would otherwise leak across episodes and break bit-for-bit determinism).

use super::gripper::{self, GripState};
use super::layout;
use super::pallet::{self, NestSphere};
use super::parts::{Part, groups};
use crate::config::WorkcellConfig;
use crate::robot::{Arm, ArmDrive, ControllerLimits, DriveConfig, tool_down_pose};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rapier3d::prelude::*;

/// How an episode starts.
#[derive(Debug, Clone, PartialEq)]
pub struct ResetSpec {
    /// The pallet to move this episode.
    pub active: u32,
    /// Pose noise of each pick column (x m, y m, yaw rad), indexed by `column + 2 * row`.
    pub column_offsets: [[f64; 3]; 4],
    /// Friction of each pallet.
    pub frictions: Vec<f64>,
    /// Nesting-noise spheres on the active pallet's band.
    pub spheres: Vec<NestSphere>,
    /// Where the flange starts (tool down) and how.
    pub start: StartState,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StartState {
    /// Gripper open at this flange position and phi.
    Free { flange: [f64; 3], phi: f64 },
    /// The active pallet already held, lifted to this flange position (place-phase episodes).
    Holding { flange: [f64; 3], phi: f64 },
}

/// What happened during one environment step, beyond the state.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepContacts {
    /// Mean over the step's physics steps of the summed normal force of forbidden contacts (eq.
    /// 3.9's N_t): robot or gripper against anything but the active pallet, and the active pallet
    /// against anything but its support or its target.
    pub forbidden_force_n: f64,
    /// Mean normal force between the gripper and the active pallet.
    pub gripper_force_n: f64,
    /// The robot or gripper touched something other than the active pallet.
    pub robot_collision: bool,
    /// The grip engaged during this step.
    pub grip_engaged: bool,
    /// A closing failed during this step.
    pub grip_failed: bool,
    /// The held pallet was let go during this step.
    pub released: bool,
}

struct Finger {
    body: RigidBodyHandle,
    collider: ColliderHandle,
    joint: ImpulseJointHandle,
    /// The finger's pose in the palm frame when fully open.
    open_local: Pose,
    /// Where the finger rides in the palm frame while parked (see [`Workcell::park_fingers`]).
    parked_local: Pose,
}

struct Link {
    body: RigidBodyHandle,
    frame: usize,
    local: Pose,
}

pub struct Workcell {
    cfg: WorkcellConfig,
    world: PhysicsWorld,
    /// The stacked pallets' shape (`pallet::stacked_pallet_shape`), the active pallet's without
    /// spheres (`pallet::active_pallet_shape`), and the mass properties of each.
    pallet_shape: SharedShape,
    active_shape: SharedShape,
    stacked_mprops: MassProperties,
    active_mprops: MassProperties,
    drive: ArmDrive,
    pallets: Vec<RigidBodyHandle>,
    pallet_colliders: Vec<ColliderHandle>,
    /// Where every pallet started this episode (for the displacement check).
    start_poses: Vec<Isometry3<f64>>,
    links: Vec<Link>,
    palm: RigidBodyHandle,
    fingers: Vec<Finger>,
    grip_joint: Option<ImpulseJointHandle>,
    grip: GripState,
    active: u32,
    /// The collider the active pallet may rest on at the pick, and the one it goes onto.
    support: ColliderHandle,
    target: ColliderHandle,
    time_s: f64,
    physics_steps: u64,
    /// A release commanded since the last step, reported by the next one.
    pending_release: bool,
    /// The common stroke the three fingers are driven to (the centric mechanism couples them):
    /// it ramps at the finger speed toward closed or open.
    finger_target_m: f64,
    fingers_closing: bool,
    /// The fingers of a failed grip ride kinematically, at the stroke they closed to, while they
    /// touch nothing (see [`Workcell::park_fingers`]).
    fingers_parked: bool,
    /// The colliders whose contacts matter (robot, gripper, active pallet), listed at reset so
    /// the per-step accounting does not scan the whole world.
    watched: Vec<(ColliderHandle, Part)>,
}

/// The kinds of part pair [`Workcell::contact_census`] counts.
pub const PAIR_KINDS: [&str; 4] = ["pallet-pallet", "pallet-fixed", "robot-pallet", "robot-fixed"];

/// Contact pairs of one kind that the solver works on: how many, their manifolds with contact
/// points (what the narrow phase updates), and the contacts the solver constrains after
/// clustering.
#[derive(Debug, Clone, Copy, Default)]
pub struct PairCount {
    pub kinds: &'static str,
    pub pairs: usize,
    pub manifolds: usize,
    pub solver_contacts: usize,
}

/// Converts a nalgebra pose (f64, the kinematics) to rapier's (glam, f32).
pub fn to_pose(iso: &Isometry3<f64>) -> Pose {
    let t = iso.translation.vector;
    let q = iso.rotation.quaternion();
    Pose::from_parts(
        Vector::new(t.x as Real, t.y as Real, t.z as Real),
        Rotation::from_xyzw(q.i as Real, q.j as Real, q.k as Real, q.w as Real),
    )
}

/// Converts a rapier pose to nalgebra.
pub fn from_pose(p: &Pose) -> Isometry3<f64> {
    let t = p.translation;
    let r = p.rotation;
    Isometry3::from_parts(
        Translation3::new(t.x as f64, t.y as f64, t.z as f64),
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(r.w as f64, r.x as f64, r.y as f64, r.z as f64)),
    )
}

/// The finger motors are force-based position servos toward the common stroke, stiff enough
/// that a finger held back by a few millimetres pushes with the full grip force (the motor's
/// force limit bounds it). So the finger that meets an off-centre boss first pushes it toward
/// the axis while the others keep pace, as the coupled mechanism of a centric gripper does. (An
/// acceleration-based motor on a 0.2 kg finger pushes with a few newtons and cannot slide a
/// pallet.)
const FINGER_STIFFNESS_N_M: Real = 2.0e5;
const FINGER_DAMPING_N_S_M: Real = 2.0e3;
/// An opening is over once every finger is this close to fully open.
const OPEN_SETTLED_M: f64 = 0.0002;

/// The robot's links, palm and (open or parked) fingers are kinematic, and rapier skips
/// kinematic-fixed pairs by default: without `KINEMATIC_FIXED` the arm would pass through the
/// stands and the floor unnoticed.
const ROBOT_COLLISION_TYPES: ActiveCollisionTypes = ActiveCollisionTypes::DYNAMIC_DYNAMIC
    .union(ActiveCollisionTypes::DYNAMIC_KINEMATIC)
    .union(ActiveCollisionTypes::DYNAMIC_FIXED)
    .union(ActiveCollisionTypes::KINEMATIC_FIXED);

/// A kinematic robot part that penetrates a fixed one (a stand, the floor) has no solver impulse
/// to report: its contact force is taken as this stiffness times the depth. It is the pad
/// servo's stiffness, the robot's compliance elsewhere in the cell (2 mm, 400 N).
const KINEMATIC_CONTACT_STIFFNESS_N_M: f64 = FINGER_STIFFNESS_N_M as f64;

/// A failed grip's fingers park only once they move with the palm to within this speed.
const PARK_MAX_SLIP_M_S: Real = 0.01;

/// A finger this far behind the common stroke is pressing on something (about 400 N with the
/// servo stiffness above).
const PRESS_LAG_M: f64 = 0.002;

fn v(x: f64, y: f64, z: f64) -> Vector {
    Vector::new(x as Real, y as Real, z as Real)
}

impl Workcell {
    /// Builds a workcell; call [`Workcell::reset`] before stepping it.
    pub fn new(cfg: WorkcellConfig) -> Result<Self, crate::CellError> {
        cfg.validate()?;
        let arm = Arm::default_m20id25();
        let limits = ControllerLimits {
            max_speed_m_s: cfg.motion.max_speed_m_s,
            max_accel_m_s2: cfg.motion.max_accel_m_s2,
            max_phi_rate_rad_s: cfg.motion.max_phi_rate_rad_s,
            ..Default::default()
        };
        let drive = ArmDrive::new(arm, limits, DriveConfig::default());
        let pitch = cfg.layout.nesting_pitch_m;
        let pallet_shape = pallet::stacked_pallet_shape(&cfg.pallet, pitch);
        let mass = |shape: &SharedShape| {
            let mut m = shape.mass_properties(1.0);
            m.set_mass(cfg.pallet.mass_kg as Real, true);
            m
        };
        let active_shape = pallet::active_pallet_shape(&cfg.pallet, pitch, &[]);
        let (stacked_mprops, active_mprops) = (mass(&pallet_shape), mass(&active_shape));
        let mut cell = Self {
            cfg,
            world: PhysicsWorld::default(),
            pallet_shape,
            active_shape,
            stacked_mprops,
            active_mprops,
            drive,
            pallets: Vec::new(),
            pallet_colliders: Vec::new(),
            start_poses: Vec::new(),
            links: Vec::new(),
            palm: RigidBodyHandle::invalid(),
            fingers: Vec::new(),
            grip_joint: None,
            grip: GripState::Open,
            active: 0,
            support: ColliderHandle::invalid(),
            target: ColliderHandle::invalid(),
            time_s: 0.0,
            physics_steps: 0,
            pending_release: false,
            watched: Vec::new(),
            finger_target_m: 0.0,
            fingers_closing: false,
            fingers_parked: false,
        };
        let home = cell.cfg.layout.home_m;
        let first = layout::visiting_order(&cell.cfg.layout)[0];
        cell.reset(&ResetSpec {
            active: first,
            column_offsets: [[0.0; 3]; 4],
            frictions: vec![cell.cfg.pallet.friction; cell.cfg.layout.pallet_count as usize],
            spheres: Vec::new(),
            start: StartState::Free { flange: home, phi: 0.0 },
        })?;
        Ok(cell)
    }

    pub fn config(&self) -> &WorkcellConfig {
        &self.cfg
    }

    pub fn arm(&self) -> &Arm {
        self.drive.arm()
    }

    /// Rebuilds the world for a new episode.
    pub fn reset(&mut self, spec: &ResetSpec) -> Result<(), crate::CellError> {
        let cfg = &self.cfg;
        let n = cfg.layout.pallet_count;
        if spec.active >= n {
            return Err(crate::CellError::BadReset(format!("active pallet {} of {n}", spec.active)));
        }
        if spec.frictions.len() != n as usize {
            return Err(crate::CellError::BadReset(format!("{} frictions for {n} pallets", spec.frictions.len())));
        }
        let mut world = PhysicsWorld::default();
        let ip = &mut world.integration_parameters;
        ip.dt = cfg.timing.physics_dt_s() as Real;
        ip.num_solver_iterations = cfg.solver.num_solver_iterations as usize;
        ip.normalized_allowed_linear_error = cfg.solver.allowed_linear_error_m as Real;
        ip.normalized_prediction_distance = cfg.solver.prediction_distance_m as Real;
        ip.contact_softness.natural_frequency = cfg.solver.contact_natural_frequency_hz as Real;
        ip.contact_softness.damping_ratio = cfg.solver.contact_damping_ratio as Real;
        ip.contact_recycling = cfg.solver.contact_recycling;
        ip.normalized_contact_recycle_distance = cfg.solver.contact_recycle_distance_m as Real;
        // No CCD: rapier sweeps a dynamic body against fixed colliders once it moves more than
        // a fraction of its thinnest sub-shape in a step (a 2 mm nesting sphere, a 15 mm plate).
        // The fixed colliders here are the floor slab and the stands, 10 cm to 0.5 m thick, which
        // nothing in this cell can cross in one 1/240 s step; the sweeps were about 7% of a step.
        ip.max_ccd_substeps = 0;
        world.gravity = v(0.0, 0.0, -9.81);

        // Floor and stands.
        let fixed = |world: &mut PhysicsWorld, pos: Vector, half: [f64; 3], part: Part| {
            let body = world.insert_body(RigidBodyBuilder::fixed().translation(pos));
            world.insert_collider(
                ColliderBuilder::cuboid(half[0] as Real, half[1] as Real, half[2] as Real)
                    .collision_groups(groups::world())
                    .friction(0.6)
                    .user_data(part.encode()),
                Some(body),
            )
        };
        fixed(&mut world, v(0.0, 0.0, -0.05), [5.0, 5.0, 0.05], Part::Floor);
        let mut stand_colliders = [ColliderHandle::invalid(); 2];
        for (side, top) in [(0u8, cfg.layout.pick_stand_top_m), (1, cfg.layout.place_stand_top_m)] {
            let (a, b) = if side == 0 {
                (layout::pick_target(&cfg.layout, 0), layout::pick_target(&cfg.layout, 3))
            } else {
                (layout::place_target(&cfg.layout, 0), layout::place_target(&cfg.layout, 3))
            };
            let c = (a + b) / 2.0;
            let half = [(b.x - a.x).abs() / 2.0 + 0.35, (b.y - a.y).abs() / 2.0 + 0.35, top / 2.0];
            stand_colliders[side as usize] = fixed(&mut world, v(c.x, c.y, top / 2.0), half, Part::Stand(side));
        }

        // Where the flange starts, and (for a place-phase start) where the held pallet hangs: the
        // active pallet is created there, not moved there after the fact.
        let arm = self.drive.arm().clone();
        let (flange0, phi0, holding) = match spec.start {
            StartState::Free { flange, phi } => (flange, phi, false),
            StartState::Holding { flange, phi } => (flange, phi, true),
        };
        let flange_pos = Vector3::from(flange0);
        let q0 = arm
            .ik(&tool_down_pose(flange_pos, phi0), &arm.home_q(), &Default::default())
            .map_err(|e| crate::CellError::Unreachable(format!("start flange {flange0:?}: {e}")))?
            .q;
        let flange_iso = arm.fk(&q0);
        let (_, ac, ar) = layout::slot_indices(spec.active);
        let [gdx, gdy, gyaw] = spec.column_offsets[(ac + 2 * ar) as usize];
        let grip_offset = if holding { Vector3::new(gdx, gdy, 0.0) } else { Vector3::zeros() };
        let held_pose = Isometry3::new(
            flange_iso.translation.vector - Vector3::z() * cfg.pallet.grip_height_above_bottom_m + grip_offset,
            Vector3::z() * gyaw,
        );

        // Pallets: on the place stack those visited before the active one, the rest on the pick
        // stack with their column's pose noise.
        let placed = layout::pallets_already_placed(&cfg.layout, spec.active);
        self.pallets.clear();
        self.pallet_colliders.clear();
        self.start_poses.clear();
        for i in 0..n {
            let pose = if holding && i == spec.active {
                held_pose
            } else if placed[i as usize] {
                Isometry3::translation(0.0, 0.0, 0.0) * Translation3::from(layout::place_seat(&cfg.layout, i))
            } else {
                let (_, c, r) = layout::slot_indices(i);
                let [dx, dy, yaw] = spec.column_offsets[(c + 2 * r) as usize];
                let seat = layout::pick_seat(&cfg.layout, i) + Vector3::new(dx, dy, 0.0);
                Isometry3::new(seat, Vector3::z() * yaw)
            };
            let body = world.insert_body(
                RigidBodyBuilder::dynamic()
                    .pose(to_pose(&pose))
                    .can_sleep(cfg.solver.allow_sleep),
            );
            // Pallets start at rest and fall asleep after a short quiet spell. (Bodies created
            // asleep get no contacts and sink through one another when woken; putting them to
            // sleep by hand trips rapier's island bookkeeping.)
            world.bodies[body].activation_mut().time_until_sleep = cfg.solver.time_until_sleep_s as Real;
            // The active pallet: square band corners and the nesting-noise spheres in its
            // compound (`pallet::active_pallet_shape`). Its mass properties are those of the
            // pallet without spheres: the spheres used to be massless colliders of their own.
            let (shape, mprops) = if i == spec.active && !spec.spheres.is_empty() {
                (pallet::active_pallet_shape(&cfg.pallet, cfg.layout.nesting_pitch_m, &spec.spheres), self.active_mprops)
            } else if i == spec.active {
                (self.active_shape.clone(), self.active_mprops)
            } else {
                (self.pallet_shape.clone(), self.stacked_mprops)
            };
            let collider = world.insert_collider(
                ColliderBuilder::new(shape)
                    .mass_properties(mprops)
                    .friction(spec.frictions[i as usize] as Real)
                    .collision_groups(groups::pallets())
                    .user_data(Part::Pallet(i as u8).encode()),
                Some(body),
            );
            self.pallets.push(body);
            self.pallet_colliders.push(collider);
            self.start_poses.push(pose);
        }
        let active_body = self.pallets[spec.active as usize];

        // What the active pallet may touch without penalty: the one below it (or the stand) at
        // the pick, and the one it nests onto (or the stand) at the place.
        let (layer, c, r) = layout::slot_indices(spec.active);
        self.support = if layer == 0 { stand_colliders[0] } else { self.pallet_colliders[(spec.active - 4) as usize] };
        let place_layer = layout::place_layer(&cfg.layout, spec.active);
        self.target = if place_layer == 0 {
            stand_colliders[1]
        } else {
            // The pallet already in the place slot one layer down: same column and row, and its
            // own place layer is one lower.
            (0..n)
                .find(|&j| {
                    let (_, cj, rj) = layout::slot_indices(j);
                    cj == c && rj == r && placed[j as usize] && layout::place_layer(&cfg.layout, j) + 1 == place_layer
                })
                .map(|j| self.pallet_colliders[j as usize])
                .unwrap_or(stand_colliders[1])
        };

        // The robot: pedestal, kinematic links, palm and fingers.
        let (ped_h, ped_r) = arm.pedestal_height_radius_m();
        let ped_body = world.insert_body(RigidBodyBuilder::fixed().translation(v(0.0, 0.0, ped_h / 2.0)));
        world.insert_collider(
            ColliderBuilder::cylinder((ped_h / 2.0) as Real, ped_r as Real)
                .rotation(Vector::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0))
                .collision_groups(groups::pedestal())
                .user_data(Part::Pedestal.encode()),
            Some(ped_body),
        );
        for cap in arm.base_capsules() {
            world.insert_collider(
                ColliderBuilder::capsule_from_endpoints(v(cap.a.x, cap.a.y, cap.a.z - ped_h / 2.0), v(cap.b.x, cap.b.y, cap.b.z - ped_h / 2.0), cap.radius_m as Real)
                    .collision_groups(groups::pedestal())
                    .user_data(Part::Pedestal.encode()),
                Some(ped_body),
            );
        }
        self.drive.reset(q0);
        let frames = arm.joint_frames(&q0);
        self.links.clear();
        for (k, cap) in arm.link_capsules().iter().enumerate() {
            let body = world.insert_body(RigidBodyBuilder::kinematic_position_based().pose(to_pose(&frames[cap.frame_index])));
            let a = cap.a;
            let b = cap.b;
            world.insert_collider(
                ColliderBuilder::capsule_from_endpoints(v(a.x, a.y, a.z), v(b.x, b.y, b.z), cap.radius_m as Real)
                    .collision_groups(groups::robot())
                    .active_collision_types(ROBOT_COLLISION_TYPES)
                    .user_data(Part::ArmLink(k as u8).encode()),
                Some(body),
            );
            self.links.push(Link { body, frame: cap.frame_index, local: Pose::IDENTITY });
        }

        let g = &cfg.gripper;
        self.palm = world.insert_body(RigidBodyBuilder::kinematic_position_based().pose(to_pose(&flange_iso)));
        // Palm body: a cylinder from the flange down to just above the pads. The flange's z axis
        // points out of the tool (down); parry cylinders stand on y.
        let palm_len = g.pad_top_below_flange_m - 0.02;
        world.insert_collider(
            ColliderBuilder::cylinder((palm_len / 2.0) as Real, (g.open_radius_m + g.pad_thickness_m + 0.006) as Real)
                .translation(v(0.0, 0.0, palm_len / 2.0))
                .rotation(Vector::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0))
                .collision_groups(groups::robot())
                .active_collision_types(ROBOT_COLLISION_TYPES)
                .user_data(Part::Palm.encode()),
            Some(self.palm),
        );
        let boss_r = cfg.pallet.boss_diameter_m / 2.0;
        // A place-phase start holds the pallet with the pads just on the boss.
        let held_stroke = (0..3).map(|i| gripper::stroke_touching(g, i, palm_frame_offset(&flange_iso, grip_offset), boss_r)).fold(0.0, f64::max);
        self.fingers.clear();
        let pad_z = gripper::pad_centre_below_flange_m(g);
        let pad_half_h = (g.pad_bottom_below_flange_m - g.pad_top_below_flange_m) / 2.0;
        for i in 0..3 {
            let u = gripper::finger_direction(i);
            // The flange frame has z pointing down along the tool: pads sit at +z.
            let anchor = u * (g.open_radius_m + g.pad_thickness_m / 2.0) + Vector3::z() * pad_z;
            // In the palm frame a finger's yaw puts its local x along u.
            let yaw = (u.y).atan2(u.x);
            let stroke0 = if holding { gripper::stroke_touching(g, i, palm_frame_offset(&flange_iso, grip_offset), boss_r) } else { 0.0 };
            let local = Isometry3::new(anchor - u * stroke0, Vector3::z() * yaw);
            // An open, idle gripper carries its fingers kinematically (their slide joints then
            // cost the solver nothing, about a third of an idle step); they turn dynamic when a
            // closing starts.
            let builder = if holding { RigidBodyBuilder::dynamic() } else { RigidBodyBuilder::kinematic_position_based() };
            let body = world.insert_body(builder.pose(to_pose(&(flange_iso * local))).can_sleep(false));
            let open_local = to_pose(&Isometry3::new(anchor, Vector3::z() * yaw));
            let collider = world.insert_collider(
                ColliderBuilder::cuboid((g.pad_thickness_m / 2.0) as Real, (g.pad_width_m / 2.0) as Real, pad_half_h as Real)
                    .mass(g.finger_mass_kg as Real)
                    .friction(g.friction as Real)
                    .collision_groups(groups::robot())
                    .active_collision_types(ROBOT_COLLISION_TYPES)
                    .user_data(Part::Finger(i as u8).encode()),
                Some(body),
            );
            // The slide's frames are given whole (a prismatic builder completes the frames from
            // the axes alone, which can disagree with the finger's orientation by a half turn
            // about the axis; the solver then flips the finger in one step, through the boss).
            // Frame 1 sits at the open position with x pointing inward, so a positive coordinate
            // is the closing stroke; frame 2 makes the finger's rest orientation its yaw.
            let half_turn = Rotation::from_rotation_z(std::f32::consts::PI);
            let frame1 = Pose::from_parts(v(anchor.x, anchor.y, anchor.z), Rotation::from_rotation_z(yaw as Real) * half_turn);
            let frame2 = Pose::from_parts(Vector::ZERO, half_turn);
            let joint = GenericJointBuilder::new(JointAxesMask::LOCKED_PRISMATIC_AXES)
                .local_frame1(frame1)
                .local_frame2(frame2)
                .limits(JointAxis::LinX, [0.0, g.stroke_m as Real])
                .motor_model(JointAxis::LinX, MotorModel::ForceBased)
                .motor_position(JointAxis::LinX, if holding { held_stroke as Real } else { 0.0 }, FINGER_STIFFNESS_N_M, FINGER_DAMPING_N_S_M)
                .motor_max_force(JointAxis::LinX, g.grip_force_n as Real)
                .contacts_enabled(false);
            let mut joint: GenericJoint = joint.into();
            // Enabled only while the finger is dynamic (see `set_fingers_dynamic`).
            joint.set_enabled(holding);
            let joint = world.insert_impulse_joint(self.palm, body, joint);
            self.fingers.push(Finger { body, collider, joint, open_local, parked_local: open_local });
        }

        self.grip_joint = None;
        self.grip = GripState::Open;
        self.fingers_parked = false;
        self.fingers_closing = holding;
        self.finger_target_m = if holding { held_stroke } else { 0.0 };
        if holding {
            // The held pallet hangs from the palm, offset as the blind grip left it; its start pose
            // for the displacement check is its pick seat.
            let pose = held_pose;
            self.start_poses[spec.active as usize] = Isometry3::new(layout::pick_seat(&cfg.layout, spec.active), Vector3::zeros());
            let rel = flange_iso.inverse() * pose;
            let joint = FixedJointBuilder::new().local_frame1(to_pose(&rel)).local_frame2(Pose::IDENTITY).contacts_enabled(false);
            self.grip_joint = Some(world.insert_impulse_joint(self.palm, active_body, joint));
            self.grip = GripState::Holding;
        }
        let active_part = Part::Pallet(spec.active as u8);
        self.watched = world
            .colliders
            .iter()
            .map(|(h, c)| (h, Part::decode(c.user_data)))
            .filter(|(_, p)| p.is_robot() || *p == active_part)
            .collect();
        self.world = world;
        self.active = spec.active;
        self.time_s = 0.0;
        self.physics_steps = 0;
        self.pending_release = false;
        self.drive.set_target(flange_pos, phi0);
        Ok(())
    }

    /// Sets the Cartesian target of the flange and the grip command.
    pub fn command(&mut self, target: Vector3<f64>, phi: f64, close: bool) {
        self.drive.set_target(target, phi);
        match (self.grip, close) {
            (GripState::Open | GripState::Opening, true) => {
                self.grip = GripState::Closing { since_s: self.time_s };
                self.drive_fingers(true);
            }
            (GripState::Closing { .. } | GripState::Failed, false) => {
                self.unpark_fingers();
                self.grip = GripState::Opening;
                self.drive_fingers(false);
            }
            (GripState::Holding, false) => {
                if let Some(j) = self.grip_joint.take() {
                    self.world.impulse_joints.remove(j, true);
                }
                self.grip = GripState::Opening;
                self.drive_fingers(false);
                self.pending_release = true;
            }
            _ => {}
        }
    }

    fn drive_fingers(&mut self, close: bool) {
        self.fingers_closing = close;
        if close {
            self.set_fingers_dynamic(true, true);
        }
    }

    /// Makes the fingers dynamic bodies on their slides, or kinematic riders with the slides off:
    /// between a kinematic palm and a kinematic finger the slide does nothing, but rapier still
    /// builds and solves it (a third of a free-space step). Velocities are the caller's.
    fn set_fingers_dynamic(&mut self, dynamic: bool, wake_up: bool) {
        let ty = if dynamic { RigidBodyType::Dynamic } else { RigidBodyType::KinematicPositionBased };
        for f in &self.fingers {
            self.world.bodies[f.body].set_body_type(ty, wake_up);
            if let Some(j) = self.world.impulse_joints.get_mut(f.joint, wake_up) {
                j.data.set_enabled(dynamic);
            }
        }
    }

    /// Back to kinematic fingers once an opening has finished.
    fn settle_open_fingers(&mut self) {
        if self.grip != GripState::Opening || self.finger_target_m > 0.0 {
            return;
        }
        if self.fingers.iter().all(|f| self.finger_stroke(f) < OPEN_SETTLED_M) {
            self.set_fingers_dynamic(false, true);
            for f in &self.fingers {
                self.world.bodies[f.body].set_vels(RigidBodyVelocity::zero(), false);
            }
            self.grip = GripState::Open;
        }
    }

    /// Parks or unparks the fingers of a failed grip. A failed closing leaves the fingers closed
    /// on nothing, pressed by their servos against the end of the stroke, and they stay so until
    /// the command opens the gripper: their slides cost the solver as much as the rest of a
    /// free-space step. While no finger has a contact (within the prediction distance) and the
    /// stroke has stopped moving, they ride kinematically where they are, which is where the
    /// stiff servos held them. The first contact turns them dynamic again, so a pad that meets a
    /// pallet or a stand pushes with the servo's limited force, as before.
    fn park_fingers(&mut self) {
        if self.grip != GripState::Failed {
            return;
        }
        let near_anything = self.fingers.iter().any(|f| self.finger_has_contacts(f));
        if self.fingers_parked {
            if near_anything {
                self.unpark_fingers();
            }
            return;
        }
        let stroke_settled = self.finger_target_m >= self.cfg.gripper.stroke_m
            && self.fingers.iter().all(|f| {
                let b = &self.world.bodies[f.body];
                let carried = self.world.bodies[self.palm].velocity_at_point(b.translation());
                (b.linvel() - carried).length() < PARK_MAX_SLIP_M_S
            });
        if near_anything || !stroke_settled {
            return;
        }
        let palm_inv = self.world.bodies[self.palm].position().inverse();
        self.set_fingers_dynamic(false, false);
        for f in &mut self.fingers {
            let b = &mut self.world.bodies[f.body];
            f.parked_local = palm_inv * *b.position();
            b.set_vels(RigidBodyVelocity::zero(), false);
        }
        self.fingers_parked = true;
    }

    fn unpark_fingers(&mut self) {
        if !std::mem::take(&mut self.fingers_parked) {
            return;
        }
        self.set_fingers_dynamic(true, true);
        for f in &self.fingers {
            let palm = &self.world.bodies[self.palm];
            // Carried along with the palm, as the servo held it.
            let carried = RigidBodyVelocity::new(palm.velocity_at_point(self.world.bodies[f.body].translation()), palm.angvel());
            self.world.bodies[f.body].set_vels(carried, true);
        }
    }

    fn finger_has_contacts(&self, f: &Finger) -> bool {
        self.world.narrow_phase.contact_pairs_with(f.collider).any(|pair| match &pair.contacts {
            PairContacts::Rigid(r) => r.manifolds.iter().any(|m| !m.points.is_empty()),
            PairContacts::Soft { touching, .. } => *touching,
        })
    }

    /// Ramps the common finger stroke and hands it to the three servos.
    fn advance_fingers(&mut self, dt: f64) {
        let g = &self.cfg.gripper;
        // Once the grip has engaged the joint holds the pallet: the stroke stays where it was, so
        // the pads keep pressing with the force they had, and nothing fights the joint.
        let goal = match (self.grip, self.fingers_closing) {
            (GripState::Holding, _) => self.finger_target_m,
            (_, true) => g.stroke_m,
            (_, false) => 0.0,
        };
        let step = g.finger_speed_m_s * dt;
        let next = if goal > self.finger_target_m { (self.finger_target_m + step).min(goal) } else { (self.finger_target_m - step).max(goal) };
        if next == self.finger_target_m {
            return;
        }
        self.finger_target_m = next;
        for f in &self.fingers {
            if let Some(j) = self.world.impulse_joints.get_mut(f.joint, false) {
                j.data.set_motor_position(JointAxis::LinX, next as Real, FINGER_STIFFNESS_N_M, FINGER_DAMPING_N_S_M);
            }
        }
    }

    /// Advances the physics by `n` steps and reports the contacts and grip events.
    pub fn step(&mut self, n: u32) -> StepContacts {
        let mut out = StepContacts::default();
        if std::mem::take(&mut self.pending_release) {
            out.released = true;
        }
        let dt = self.cfg.timing.physics_dt_s();
        for _ in 0..n {
            let q = self.drive.step(dt);
            let frames = self.drive.arm().joint_frames(&q);
            for link in &self.links {
                let pose = to_pose(&frames[link.frame]) * link.local;
                self.world.bodies[link.body].set_next_kinematic_position(pose);
            }
            let flange = self.drive.arm().fk(&q);
            let palm_pose = to_pose(&flange);
            self.world.bodies[self.palm].set_next_kinematic_position(palm_pose);
            if self.grip == GripState::Open {
                for f in &self.fingers {
                    self.world.bodies[f.body].set_next_kinematic_position(palm_pose * f.open_local);
                }
            } else if self.fingers_parked {
                for f in &self.fingers {
                    self.world.bodies[f.body].set_next_kinematic_position(palm_pose * f.parked_local);
                }
            }
            self.advance_fingers(dt);
            self.world.step();
            self.time_s += dt;
            self.physics_steps += 1;
            self.account_contacts(&mut out, dt);
            self.update_grip(&mut out, &flange);
            self.settle_open_fingers();
            self.park_fingers();
        }
        out.forbidden_force_n /= n.max(1) as f64;
        out.gripper_force_n /= n.max(1) as f64;
        out
    }

    fn account_contacts(&self, out: &mut StepContacts, dt: f64) {
        let active = Part::Pallet(self.active as u8);
        let np = &self.world.narrow_phase;
        let cs = &self.world.colliders;
        let mut visit = |handle: ColliderHandle, part: Part| {
            let from_robot = part.is_robot();
            for pair in np.contact_pairs_with(handle) {
                let other = if pair.collider1 == handle { pair.collider2 } else { pair.collider1 };
                let Some(oc) = cs.get(other) else { continue };
                let other_part = Part::decode(oc.user_data);
                let solved = pair.has_any_active_contact();
                let mut force = if solved { pair.total_impulse_magnitude() as f64 / dt } else { 0.0 };
                if force == 0.0 && from_robot && matches!(other_part, Part::Floor | Part::Stand(_)) {
                    // Kinematic against fixed: no impulse, so the depth stands in for it.
                    force = KINEMATIC_CONTACT_STIFFNESS_N_M * penetration_depth_m(pair);
                }
                if !solved && force == 0.0 {
                    continue;
                }
                if from_robot {
                    // Only the gripper may touch the active pallet; an arm link touching it is a
                    // collision like any other.
                    let gripper = matches!(part, Part::Palm | Part::Finger(_));
                    if other_part == active && gripper {
                        out.gripper_force_n += force;
                    } else if !other_part.is_robot() {
                        out.forbidden_force_n += force;
                        out.robot_collision = true;
                    }
                } else if other != self.support && other != self.target && !other_part.is_robot() {
                    out.forbidden_force_n += force;
                }
            }
        };
        for &(h, part) in &self.watched {
            visit(h, part);
        }
    }

    fn update_grip(&mut self, out: &mut StepContacts, flange: &Isometry3<f64>) {
        let GripState::Closing { since_s } = self.grip else { return };
        let g = &self.cfg.gripper;
        let active_collider = self.pallet_colliders[self.active as usize];
        let touching = self
            .fingers
            .iter()
            .filter(|f| {
                self.world
                    .narrow_phase
                    .contact_pair(f.collider, active_collider)
                    .is_some_and(|p| p.has_any_active_contact())
            })
            .count();
        let pallet = self.pallet_pose(self.active);
        let height_error = flange.translation.z - (pallet.translation.z + self.cfg.pallet.grip_height_above_bottom_m);
        let at_height = height_error.abs() <= g.grip_height_tolerance_m;
        // Engaged once all three pads press on the boss: touching, and held back from the common
        // stroke (so the boss has been pushed as far toward the axis as it would go).
        let pressing = touching == 3 && self.fingers.iter().all(|f| self.finger_target_m - self.finger_stroke(f) > PRESS_LAG_M);
        if pressing && at_height {
            let rel = flange.inverse() * pallet;
            let joint = FixedJointBuilder::new().local_frame1(to_pose(&rel)).local_frame2(Pose::IDENTITY).contacts_enabled(false);
            let body = self.pallets[self.active as usize];
            self.grip_joint = Some(self.world.impulse_joints.insert(self.palm, body, joint, true));
            self.grip = GripState::Holding;
            out.grip_engaged = true;
            return;
        }
        let fully_closed = self.fingers.iter().all(|f| self.finger_stroke(f) >= g.stroke_m - 5e-4);
        let timed_out = self.time_s - since_s >= g.close_timeout_s;
        if fully_closed || timed_out || (pressing && !at_height) {
            self.grip = GripState::Failed;
            out.grip_failed = true;
        }
    }

    fn finger_stroke(&self, f: &Finger) -> f64 {
        let palm = from_pose(self.world.bodies[self.palm].position());
        let finger = from_pose(self.world.bodies[f.body].position());
        let rel = palm.inverse() * finger;
        let g = &self.cfg.gripper;
        g.open_radius_m + g.pad_thickness_m / 2.0 - rel.translation.vector.xy().norm()
    }

    // ---- state for the task layer -------------------------------------------------------

    pub fn grip_state(&self) -> GripState {
        self.grip
    }
    pub fn active(&self) -> u32 {
        self.active
    }
    pub fn time_s(&self) -> f64 {
        self.time_s
    }
    pub fn physics_steps(&self) -> u64 {
        self.physics_steps
    }
    /// Actual flange pose (forward kinematics of the joint state).
    pub fn flange_pose(&self) -> Isometry3<f64> {
        self.drive.flange_pose()
    }
    /// The flange's phi (rotation about the vertical).
    pub fn flange_phi(&self) -> f64 {
        crate::robot::phi_of(&self.drive.flange_pose())
    }
    pub fn joint_positions(&self) -> [f64; 6] {
        self.drive.q()
    }
    /// The controller's current target.
    pub fn target(&self) -> (Vector3<f64>, f64) {
        let c = self.drive.controller();
        (c.target_position_m(), c.target_phi_rad())
    }
    /// Pose of pallet `i`'s underside centre.
    pub fn pallet_pose(&self, i: u32) -> Isometry3<f64> {
        from_pose(self.world.bodies[self.pallets[i as usize]].position())
    }
    pub fn pallet_start_pose(&self, i: u32) -> Isometry3<f64> {
        self.start_poses[i as usize]
    }
    pub fn pallet_is_sleeping(&self, i: u32) -> bool {
        self.world.bodies[self.pallets[i as usize]].is_sleeping()
    }
    /// Number of pallets whose bodies are awake (for the benchmark's breakdown).
    pub fn awake_pallets(&self) -> usize {
        self.pallets.iter().filter(|&&b| !self.world.bodies[b].is_sleeping()).count()
    }
    /// Applies an impulse to a pallet (physical sanity tests).
    pub fn push_pallet(&mut self, i: u32, impulse: Vector3<f64>) {
        let b = &mut self.world.bodies[self.pallets[i as usize]];
        b.apply_impulse(v(impulse.x, impulse.y, impulse.z), true);
    }
}

/// The deepest penetration among a pair's contact points (0 when none penetrates).
fn penetration_depth_m(pair: &ContactPair) -> f64 {
    let PairContacts::Rigid(r) = &pair.contacts else { return 0.0 };
    r.manifolds.iter().flat_map(|m| m.points.iter()).map(|p| -p.dist as f64).fold(0.0, f64::max)
}

/// The grip offset expressed in the palm frame (xy only: the palm is tool-down).
fn palm_frame_offset(flange: &Isometry3<f64>, world_offset: Vector3<f64>) -> Vector3<f64> {
    let local = flange.inverse_transform_vector(&world_offset);
    Vector3::new(local.x, local.y, 0.0)
}

/// Diagnostics for the examples and for debugging the physics (not used in the step loop).
impl Workcell {
    /// Contacts of pallet `i` (diagnostics): other part, sub-shapes, deepest distance (m), normal.
    pub fn debug_contacts(&self, i: u32) -> Vec<String> {
        let h = self.pallet_colliders[i as usize];
        let mut out = Vec::new();
        for pair in self.world.narrow_phase.contact_pairs_with(h) {
            let other = if pair.collider1 == h { pair.collider2 } else { pair.collider1 };
            let part = Part::decode(self.world.colliders[other].user_data);
            if let PairContacts::Rigid(r) = &pair.contacts {
                for m in &r.manifolds {
                    let d = m.points.iter().map(|p| p.dist).fold(f32::INFINITY, f32::min);
                    out.push(format!("{part:?} sub {}/{} n={:?} pts {} min_dist {:.4}", m.subshape1, m.subshape2, m.local_n1, m.points.len(), d));
                }
            }
        }
        out
    }

    /// The sub-shape pairs (pallet `a`'s part, pallet `b`'s part) through which pallets `a` and `b`
    /// hold contact points, speculative ones within the prediction distance included: each is
    /// a manifold the narrow phase updates and the solver constrains while the two are awake.
    pub fn pallet_contact_subshapes(&self, a: u32, b: u32) -> Vec<(u32, u32)> {
        let (ha, hb) = (self.pallet_colliders[a as usize], self.pallet_colliders[b as usize]);
        let Some(pair) = self.world.narrow_phase.contact_pair(ha, hb) else { return Vec::new() };
        let PairContacts::Rigid(r) = &pair.contacts else { return Vec::new() };
        let a_first = pair.collider1 == ha;
        let mut out: Vec<(u32, u32)> = r
            .manifolds
            .iter()
            .filter(|m| !m.points.is_empty())
            .map(|m| if a_first { (m.subshape1, m.subshape2) } else { (m.subshape2, m.subshape1) })
            .collect();
        out.sort_unstable();
        out.dedup();
        out
    }

    /// What the solver works on this step: every contact pair with an awake dynamic body and at
    /// least one contact point, counted by the kinds of its two parts (`pallet-pallet`,
    /// `pallet-fixed` for the stands, the floor and the pedestal, `robot-pallet`, `robot-fixed`).
    pub fn contact_census(&self) -> Vec<PairCount> {
        let w = &self.world;
        let kind = |h: ColliderHandle| match Part::decode(w.colliders[h].user_data) {
            Part::Pallet(_) => 0,
            p if p.is_robot() => 1,
            _ => 2,
        };
        let awake = |h: ColliderHandle| {
            w.colliders[h].parent().is_some_and(|b| w.bodies[b].is_dynamic() && !w.bodies[b].is_sleeping())
        };
        let mut out: Vec<PairCount> = PAIR_KINDS.iter().map(|&kinds| PairCount { kinds, ..Default::default() }).collect();
        for pair in w.narrow_phase.contact_pairs() {
            let PairContacts::Rigid(r) = &pair.contacts else { continue };
            let manifolds = r.manifolds.iter().filter(|m| !m.points.is_empty()).count();
            if manifolds == 0 || !(awake(pair.collider1) || awake(pair.collider2)) {
                continue;
            }
            // With contact clustering the solver reads the clusters, else the manifolds.
            let solved = if r.solver_clusters.is_empty() { &r.manifolds } else { &r.solver_clusters };
            let (a, b) = (kind(pair.collider1), kind(pair.collider2));
            let slot = match (a.min(b), a.max(b)) {
                (0, 0) => 0,
                (0, 2) => 1,
                (0, 1) => 2,
                _ => 3,
            };
            let c = &mut out[slot];
            c.pairs += 1;
            c.manifolds += manifolds;
            c.solver_contacts += solved.iter().map(|m| m.data.solver_contacts.len()).sum::<usize>();
        }
        out
    }

    /// Whether a failed grip's fingers are riding kinematically (see `park_fingers`).
    pub fn fingers_parked(&self) -> bool {
        self.fingers_parked
    }

    /// Current stroke of each finger (0 open, `stroke_m` closed).
    pub fn finger_strokes(&self) -> [f64; 3] {
        [0, 1, 2].map(|i| self.finger_stroke(&self.fingers[i]))
    }

    /// World positions of the finger bodies (diagnostics).
    pub fn finger_positions(&self) -> [[f64; 3]; 3] {
        [0, 1, 2].map(|i| {
            let p = from_pose(self.world.bodies[self.fingers[i].body].position()).translation.vector;
            [p.x, p.y, p.z]
        })
    }
}
