//! Forward kinematics, the geometric Jacobian and damped-least-squares IK of a 6-axis arm.
//!
//! Frames: world is z up; J1's axis is the world z axis (`RobotSpec::validate` checks it). Link
//! frame i (J1 = 0) is the frame of the link that joint i moves, with its origin on joint i's
//! axis: `frame_i = frame_{i-1} * T(origin_xyz) * R(origin_rpy) * R(axis, q_i)`, where frame_{-1}
//! is the base link. The flange frame is `frame_5 * flange` (identity for the M-20iD/25), z out
//! of the flange along the tool.
//!
//! Orientation of a tool-down flange is one angle `phi` about the world vertical, see
//! [`tool_down_pose`]. Everything here uses fixed-size nalgebra types; no call allocates except
//! [`Arm::new`].

use nalgebra::{Isometry3, Matrix6, Point3, Translation3, Unit, UnitQuaternion, Vector3, Vector6};
use serde::Deserialize;

use super::spec::{NUM_JOINTS, RobotSpec, SpecError};

/// Joint angles J1..J6, rad.
pub type JointVector = [f64; NUM_JOINTS];

/// Flange pose with the tool z axis along world -z, rotated by `phi_rad` about the vertical.
///
/// Convention: `R = Rz(phi) * Ry(pi)`. At `phi = 0` the flange x axis points along world -x and
/// its y axis along world +y (that is the flange of the M-20iD/25 with J1 = J4 = J6 = 0 and
/// J2 + J3 + J5 = pi/2). Positive phi turns the flange counter-clockwise seen from above. With
/// J4 = 0, `phi = J1 - J6`.
pub fn tool_down_pose(position_m: Vector3<f64>, phi_rad: f64) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::from(position_m), tool_down_rotation(phi_rad))
}

/// Rotation part of [`tool_down_pose`].
pub fn tool_down_rotation(phi_rad: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), phi_rad)
        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::PI)
}

/// Inverse of [`tool_down_pose`]'s angle: the twist about the world vertical of
/// `R * Ry(pi)^T`, in (-pi, pi]. For a tilted flange this is still the rotation "about the palm
/// axis" as seen from above (swing-twist decomposition about z).
pub fn phi_of(pose: &Isometry3<f64>) -> f64 {
    let q =
        pose.rotation * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -std::f64::consts::PI);
    let m = q.to_rotation_matrix();
    let m = m.matrix();
    (m[(1, 0)] - m[(0, 1)]).atan2(m[(0, 0)] + m[(1, 1)])
}

/// Angle between the flange z axis and world -z, rad: 0 when exactly tool down.
pub fn tool_tilt_rad(pose: &Isometry3<f64>) -> f64 {
    let z = pose.rotation * Vector3::z();
    z.xy().norm().atan2(-z.z)
}

/// Pose error `target - actual` as a 6-vector in the world frame: linear (m) then rotation
/// vector (rad) with `R_target = exp(w) * R_actual`.
pub fn pose_error(target: &Isometry3<f64>, actual: &Isometry3<f64>) -> Vector6<f64> {
    let dp = target.translation.vector - actual.translation.vector;
    let dw = (target.rotation * actual.rotation.inverse()).scaled_axis();
    Vector6::new(dp.x, dp.y, dp.z, dw.x, dw.y, dw.z)
}

/// Options of [`Arm::ik`]. Defaults aim at 1 um and 1 urad, far below what the task needs.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IkOptions {
    pub max_iterations: usize,
    /// Converged when the position error is below this, m ...
    pub position_tolerance_m: f64,
    /// ... and the rotation error below this, rad.
    pub rotation_tolerance_rad: f64,
    /// Smallest damping lambda of the damped least squares (m or rad, as the error); the
    /// solver raises it by 10x after a step that made the error worse, and lowers it after one
    /// that helped.
    pub min_damping: f64,
    /// Largest damping before giving up on improving, same unit.
    pub max_damping: f64,
    /// Largest change of any joint in one iteration, rad (the whole step is scaled).
    pub max_step_rad: f64,
    /// When a solve fails (local minimum against a joint limit, or a wander near the wrist
    /// singularity), retry this many times from the seed shifted by a fixed pseudo-random
    /// pattern of amplitude `restart_spread_rad`. Deterministic; 0 disables.
    pub max_restarts: usize,
    pub restart_spread_rad: f64,
}

impl Default for IkOptions {
    fn default() -> Self {
        IkOptions {
            max_iterations: 200,
            position_tolerance_m: 1e-6,
            rotation_tolerance_rad: 1e-6,
            min_damping: 1e-4,
            max_damping: 10.0,
            max_step_rad: 0.5,
            max_restarts: 8,
            restart_spread_rad: 0.5,
        }
    }
}

/// A converged IK result (or, inside [`IkError`], the best the solver found).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkSolution {
    pub q: JointVector,
    pub position_error_m: f64,
    pub rotation_error_rad: f64,
    pub iterations: usize,
}

/// Why IK failed; each variant carries the best configuration found.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum IkError {
    #[error(
        "IK target out of reach: flange {distance_m:.4} m from the shoulder (J2), reach {reach_m:.4} m; \
         best: position error {:.6} m, rotation error {:.6} rad after {} iterations",
        best.position_error_m, best.rotation_error_rad, best.iterations
    )]
    OutOfReach {
        distance_m: f64,
        reach_m: f64,
        best: IkSolution,
    },
    #[error(
        "IK stopped against the limit of joint {} (index {joint_index}); best: position error {:.6} m, \
         rotation error {:.6} rad after {} iterations",
        joint_index + 1, best.position_error_m, best.rotation_error_rad, best.iterations
    )]
    JointLimit {
        joint_index: usize,
        best: IkSolution,
    },
    #[error(
        "IK did not converge: position error {:.6} m, rotation error {:.6} rad after {} iterations",
        best.position_error_m, best.rotation_error_rad, best.iterations
    )]
    NotConverged { best: IkSolution },
}

impl IkError {
    /// The closest configuration the solver found.
    pub fn best(&self) -> &IkSolution {
        match self {
            IkError::OutOfReach { best, .. }
            | IkError::JointLimit { best, .. }
            | IkError::NotConverged { best } => best,
        }
    }
}

/// Parameters of one [`Arm::dls_step`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DlsParams {
    /// Damping lambda (m or rad, as the error).
    pub damping: f64,
    /// Largest change of any joint, rad (the whole step is scaled).
    pub max_step_rad: f64,
    /// Weight of the rotation rows against the position rows, m per rad.
    pub rotation_weight_m_per_rad: f64,
}

/// Per-joint lower and upper bounds, rad.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointRange {
    pub lower_rad: JointVector,
    pub upper_rad: JointVector,
}

impl JointRange {
    pub fn contains(&self, q: &JointVector) -> bool {
        (0..NUM_JOINTS).all(|i| q[i] >= self.lower_rad[i] && q[i] <= self.upper_rad[i])
    }

    pub fn clamp(&self, q: &mut JointVector) {
        for ((v, lo), hi) in q.iter_mut().zip(&self.lower_rad).zip(&self.upper_rad) {
            *v = v.clamp(*lo, *hi);
        }
    }
}

/// A collision capsule riding on a moving link: segment `a`-`b` in link frame `frame_index`
/// (index into [`Arm::joint_frames`], J1 = 0).
#[derive(Debug, Clone, PartialEq)]
pub struct LinkCapsule {
    pub name: String,
    pub frame_index: usize,
    pub a: Point3<f64>,
    pub b: Point3<f64>,
    pub radius_m: f64,
}

/// A fixed collision capsule of the base, segment `a`-`b` in world coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct BaseCapsule {
    pub name: String,
    pub a: Point3<f64>,
    pub b: Point3<f64>,
    pub radius_m: f64,
}

/// The arm's kinematics: the spec turned into precomputed isometries.
#[derive(Debug, Clone)]
pub struct Arm {
    spec: RobotSpec,
    base: Isometry3<f64>,
    /// Parent link frame to joint frame before the joint's rotation.
    joint_origin: [Isometry3<f64>; NUM_JOINTS],
    axis: [Unit<Vector3<f64>>; NUM_JOINTS],
    /// Hard joint limits (the spec's `joints[i].lower_rad/upper_rad`).
    limits: JointRange,
    /// Software limits of the Cartesian drive and of the tool-down IK (`[working_range]`).
    working_range: JointRange,
    max_speed_rad_s: JointVector,
    flange: Isometry3<f64>,
    capsules: Vec<LinkCapsule>,
    base_capsules: Vec<BaseCapsule>,
    /// Largest distance from J2's origin to the flange origin (wrist straight), m.
    reach_m: f64,
    home_q: JointVector,
}

fn iso_from_xyz_rpy(xyz: &[f64; 3], rpy: &[f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(xyz[0], xyz[1], xyz[2]),
        UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]),
    )
}

fn point(p: &[f64; 3]) -> Point3<f64> {
    Point3::new(p[0], p[1], p[2])
}

/// A spec that does not make an arm: its numbers are wrong, or its home pose is out of reach.
#[derive(Debug, thiserror::Error)]
pub enum ArmError {
    #[error(transparent)]
    Spec(#[from] SpecError),
    #[error("robot spec: home pose is not reachable tool-down from `home.seed_rad`: {0}")]
    HomeUnreachable(#[source] IkError),
}

impl Arm {
    /// Validate `spec` and build the arm (solves the home configuration).
    pub fn new(spec: RobotSpec) -> Result<Arm, ArmError> {
        spec.validate()?;
        let mut arm = Arm::build(spec);
        arm.home_q = arm.solve_home_q().map_err(ArmError::HomeUnreachable)?.q;
        Ok(arm)
    }

    /// The embedded FANUC M-20iD/25.
    pub fn default_m20id25() -> Arm {
        Arm::new(RobotSpec::default_m20id25()).expect("embedded M-20iD/25 spec is valid")
    }

    /// Used by `RobotSpec::validate`: solve home for an otherwise validated spec.
    fn solve_home_q(&self) -> Result<IkSolution, IkError> {
        let h = &self.spec.home;
        let target = tool_down_pose(Vector3::from(h.position_m), h.phi_rad);
        self.ik_in_range(
            &target,
            &h.seed_rad,
            &IkOptions::default(),
            &self.working_range,
        )
    }

    /// Build without validation; `home_q` is the seed until solved.
    fn build(spec: RobotSpec) -> Arm {
        let base = iso_from_xyz_rpy(&spec.base.origin_xyz_m, &spec.base.origin_rpy_rad);
        let joint_origin = std::array::from_fn(|i| {
            iso_from_xyz_rpy(&spec.joints[i].origin_xyz_m, &spec.joints[i].origin_rpy_rad)
        });
        let axis = std::array::from_fn(|i| Unit::new_normalize(Vector3::from(spec.joints[i].axis)));
        let limits = JointRange {
            lower_rad: std::array::from_fn(|i| spec.joints[i].lower_rad),
            upper_rad: std::array::from_fn(|i| spec.joints[i].upper_rad),
        };
        let working_range = JointRange {
            lower_rad: spec.working_range.lower_rad,
            upper_rad: spec.working_range.upper_rad,
        };
        let max_speed_rad_s = std::array::from_fn(|i| spec.joints[i].max_speed_rad_s);
        let flange = iso_from_xyz_rpy(&spec.flange.origin_xyz_m, &spec.flange.origin_rpy_rad);
        let capsules = spec
            .capsules
            .iter()
            .map(|c| LinkCapsule {
                name: c.name.clone(),
                frame_index: spec.joint_index(&c.rides_on).unwrap_or(0),
                a: point(&c.a_m),
                b: point(&c.b_m),
                radius_m: c.radius_m,
            })
            .collect();
        let base_capsules = spec
            .base
            .capsules
            .iter()
            .map(|c| BaseCapsule {
                name: c.name.clone(),
                a: base * point(&c.a_m),
                b: base * point(&c.b_m),
                radius_m: c.radius_m,
            })
            .collect();
        let home_q = spec.home.seed_rad;
        let mut arm = Arm {
            spec,
            base,
            joint_origin,
            axis,
            limits,
            working_range,
            max_speed_rad_s,
            flange,
            capsules,
            base_capsules,
            reach_m: 0.0,
            home_q,
        };
        arm.reach_m = arm.compute_reach();
        arm
    }

    /// Max over J3 of the J2-to-flange distance with J4..J6 at zero (1-mrad scan), m.
    fn compute_reach(&self) -> f64 {
        let (lo, hi) = (self.limits.lower_rad[2], self.limits.upper_rad[2]);
        let n = ((hi - lo) / 1e-3).ceil() as usize;
        (0..=n)
            .map(|k| {
                let mut q = [0.0; NUM_JOINTS];
                q[2] = lo + (hi - lo) * k as f64 / n as f64;
                let frames = self.joint_frames(&q);
                (self.fk(&q).translation.vector - frames[1].translation.vector).norm()
            })
            .fold(0.0, f64::max)
    }

    pub fn spec(&self) -> &RobotSpec {
        &self.spec
    }

    /// World pose of the base link.
    pub fn base_pose(&self) -> &Isometry3<f64> {
        &self.base
    }

    /// Pedestal collision cylinder: (height above the floor, radius), m; axis is world z.
    pub fn pedestal_height_radius_m(&self) -> (f64, f64) {
        (
            self.spec.base.pedestal_height_m,
            self.spec.base.pedestal_radius_m,
        )
    }

    /// Hard joint limits.
    pub fn limits(&self) -> &JointRange {
        &self.limits
    }

    /// The drive's software limits: one elbow-up, wrist-unflipped branch (inside `limits`).
    pub fn working_range(&self) -> &JointRange {
        &self.working_range
    }

    pub fn lower_limits_rad(&self) -> &JointVector {
        &self.limits.lower_rad
    }

    pub fn upper_limits_rad(&self) -> &JointVector {
        &self.limits.upper_rad
    }

    pub fn max_speeds_rad_s(&self) -> &JointVector {
        &self.max_speed_rad_s
    }

    /// Tool-down configuration above the cell centre (`[home]` in the spec).
    pub fn home_q(&self) -> JointVector {
        self.home_q
    }

    /// Largest distance from the shoulder (J2 origin) to the flange origin, m.
    pub fn reach_m(&self) -> f64 {
        self.reach_m
    }

    /// Moving-link collision capsules, each in the frame `joint_frames()[frame_index]`.
    pub fn link_capsules(&self) -> &[LinkCapsule] {
        &self.capsules
    }

    /// Fixed base capsules in world coordinates (the pedestal is separate, see
    /// [`Arm::pedestal_height_radius_m`]).
    pub fn base_capsules(&self) -> &[BaseCapsule] {
        &self.base_capsules
    }

    /// True when every joint is within its limits.
    pub fn within_limits(&self, q: &JointVector) -> bool {
        self.limits.contains(q)
    }

    /// Clamp each joint to its limits.
    pub fn clamp_to_limits(&self, q: &mut JointVector) {
        self.limits.clamp(q);
    }

    /// World pose of each moving link frame, J1's link first.
    pub fn joint_frames(&self, q: &JointVector) -> [Isometry3<f64>; NUM_JOINTS] {
        let mut frames = [Isometry3::identity(); NUM_JOINTS];
        let mut t = self.base;
        for i in 0..NUM_JOINTS {
            t = t * self.joint_origin[i] * UnitQuaternion::from_axis_angle(&self.axis[i], q[i]);
            frames[i] = t;
        }
        frames
    }

    /// World pose of the flange.
    pub fn fk(&self, q: &JointVector) -> Isometry3<f64> {
        self.joint_frames(q)[NUM_JOINTS - 1] * self.flange
    }

    /// Flange pose and geometric Jacobian (world frame, rows: linear x y z, then angular x y z;
    /// column i: joint i) in one pass.
    pub fn fk_jacobian(&self, q: &JointVector) -> (Isometry3<f64>, Matrix6<f64>) {
        let frames = self.joint_frames(q);
        let flange = frames[NUM_JOINTS - 1] * self.flange;
        let p = flange.translation.vector;
        let mut jac = Matrix6::zeros();
        for (i, (frame, axis)) in frames.iter().zip(&self.axis).enumerate() {
            let z = frame.rotation * axis.into_inner();
            let v = z.cross(&(p - frame.translation.vector));
            jac.fixed_view_mut::<3, 1>(0, i).copy_from(&v);
            jac.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
        }
        (flange, jac)
    }

    /// Geometric Jacobian of the flange, see [`Arm::fk_jacobian`].
    pub fn jacobian(&self, q: &JointVector) -> Matrix6<f64> {
        self.fk_jacobian(q).1
    }

    /// One damped-least-squares step `dq = J^T (J J^T + lambda^2 I)^-1 e`, on the rotation rows
    /// scaled by `rotation_weight_m_per_rad` (in J and e alike), with joints that sit
    /// at a limit and would be pushed past it taken out of the solve, and the whole step scaled
    /// so no joint moves more than `max_step_rad`. Returns the step (not yet applied).
    pub fn dls_step(
        &self,
        q: &JointVector,
        jac: &Matrix6<f64>,
        error: &Vector6<f64>,
        params: &DlsParams,
        range: &JointRange,
    ) -> JointVector {
        let DlsParams {
            damping,
            max_step_rad,
            rotation_weight_m_per_rad,
        } = *params;
        let mut jac = *jac;
        let mut error = *error;
        jac.fixed_rows_mut::<3>(3)
            .scale_mut(rotation_weight_m_per_rad);
        error
            .fixed_rows_mut::<3>(3)
            .scale_mut(rotation_weight_m_per_rad);
        let error = &error;
        let mut dq = Vector6::zeros();
        // At most two passes: solve, freeze joints pinned at a limit, solve again.
        for pass in 0..2 {
            let a = jac * jac.transpose() + Matrix6::identity() * (damping * damping);
            dq = match a.cholesky() {
                Some(ch) => jac.transpose() * ch.solve(error),
                None => Vector6::zeros(),
            };
            if pass == 1 {
                break;
            }
            let mut frozen = false;
            for i in 0..NUM_JOINTS {
                let pinned_low = q[i] <= range.lower_rad[i] && dq[i] < 0.0;
                let pinned_high = q[i] >= range.upper_rad[i] && dq[i] > 0.0;
                if pinned_low || pinned_high {
                    jac.fixed_view_mut::<6, 1>(0, i).fill(0.0);
                    frozen = true;
                }
            }
            if !frozen {
                break;
            }
        }
        let largest = dq.amax();
        if largest > max_step_rad {
            dq *= max_step_rad / largest;
        }
        [dq[0], dq[1], dq[2], dq[3], dq[4], dq[5]]
    }

    /// Inverse kinematics of the flange pose `target`, warm-started at `seed`.
    ///
    /// Levenberg-Marquardt flavoured damped least squares: a step that lowers the error is kept
    /// and the damping lowered 10x (down to `min_damping`); one that raises it is undone and the
    /// damping raised 10x. Every iterate is clamped to the joint limits, so the answer is always
    /// within them. The seed picks the branch (elbow up/down, wrist flip).
    ///
    /// If the first solve fails, up to `max_restarts` more start from shifted seeds (see
    /// [`IkOptions::max_restarts`]); `iterations` counts all of them. The error carries the
    /// attempt that came closest.
    pub fn ik(
        &self,
        target: &Isometry3<f64>,
        seed: &JointVector,
        opts: &IkOptions,
    ) -> Result<IkSolution, IkError> {
        self.ik_in_range(target, seed, opts, &self.limits)
    }

    /// [`Arm::ik`] within `range` instead of the hard limits (e.g. [`Arm::working_range`]).
    pub fn ik_in_range(
        &self,
        target: &Isometry3<f64>,
        seed: &JointVector,
        opts: &IkOptions,
        range: &JointRange,
    ) -> Result<IkSolution, IkError> {
        let mut best = match self.ik_once(target, seed, opts, range) {
            Ok(sol) => return Ok(sol),
            Err(best) => best,
        };
        let mut total_iterations = best.iterations;
        // SplitMix64 over a fixed state: the same restarts for every call.
        let mut state: u64 = 0x5EED_0F1C_u64;
        let mut next_unit = || {
            state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        for _ in 0..opts.max_restarts {
            let shifted: JointVector =
                std::array::from_fn(|i| seed[i] + opts.restart_spread_rad * next_unit());
            match self.ik_once(target, &shifted, opts, range) {
                Ok(mut sol) => {
                    sol.iterations += total_iterations;
                    return Ok(sol);
                }
                Err(attempt) => {
                    total_iterations += attempt.iterations;
                    let score = |s: &IkSolution| s.position_error_m + s.rotation_error_rad;
                    if score(&attempt) < score(&best) {
                        best = attempt;
                    }
                }
            }
        }
        best.iterations = total_iterations;
        Err(self.classify_failure(target, best, range))
    }

    /// One damped-least-squares solve from `seed`; on failure, the best iterate.
    fn ik_once(
        &self,
        target: &Isometry3<f64>,
        seed: &JointVector,
        opts: &IkOptions,
        range: &JointRange,
    ) -> Result<IkSolution, IkSolution> {
        let mut q = *seed;
        range.clamp(&mut q);
        let (pose, mut jac) = self.fk_jacobian(&q);
        let mut err = pose_error(target, &pose);
        let cost = |e: &Vector6<f64>| e.norm_squared();
        let mut damping = opts.min_damping;
        let mut iterations = 0;
        let solution = |q: JointVector, e: &Vector6<f64>, iterations| IkSolution {
            q,
            position_error_m: e.fixed_rows::<3>(0).norm(),
            rotation_error_rad: e.fixed_rows::<3>(3).norm(),
            iterations,
        };
        while iterations < opts.max_iterations {
            let best = solution(q, &err, iterations);
            if best.position_error_m <= opts.position_tolerance_m
                && best.rotation_error_rad <= opts.rotation_tolerance_rad
            {
                return Ok(best);
            }
            iterations += 1;
            let params = DlsParams {
                damping,
                max_step_rad: opts.max_step_rad,
                rotation_weight_m_per_rad: 1.0,
            };
            let dq = self.dls_step(&q, &jac, &err, &params, range);
            let mut q_new = q;
            for i in 0..NUM_JOINTS {
                q_new[i] += dq[i];
            }
            range.clamp(&mut q_new);
            let (pose_new, jac_new) = self.fk_jacobian(&q_new);
            let err_new = pose_error(target, &pose_new);
            if cost(&err_new) < cost(&err) {
                q = q_new;
                jac = jac_new;
                err = err_new;
                damping = (damping * 0.1).max(opts.min_damping);
            } else {
                damping *= 10.0;
                if damping > opts.max_damping {
                    break;
                }
            }
        }
        let best = solution(q, &err, iterations);
        if best.position_error_m <= opts.position_tolerance_m
            && best.rotation_error_rad <= opts.rotation_tolerance_rad
        {
            return Ok(best);
        }
        Err(best)
    }

    fn classify_failure(
        &self,
        target: &Isometry3<f64>,
        best: IkSolution,
        range: &JointRange,
    ) -> IkError {
        // Shoulder position with J1 turned toward the target (J1 is the world z axis).
        let p = target.translation.vector;
        let mut q_toward = [0.0; NUM_JOINTS];
        q_toward[0] = p.y.atan2(p.x);
        let shoulder = self.joint_frames(&q_toward)[1].translation.vector;
        let distance_m = (p - shoulder).norm();
        if distance_m > self.reach_m {
            return IkError::OutOfReach {
                distance_m,
                reach_m: self.reach_m,
                best,
            };
        }
        let margin = 1e-6;
        if let Some(joint_index) = (0..NUM_JOINTS).find(|&i| {
            best.q[i] <= range.lower_rad[i] + margin || best.q[i] >= range.upper_rad[i] - margin
        }) {
            return IkError::JointLimit { joint_index, best };
        }
        IkError::NotConverged { best }
    }

    /// An elbow-up, wrist-not-flipped starting guess for a tool-down target: home with J1
    /// turned toward the target and J6 set for `phi` (phi = J1 - J6 when J4 = 0).
    pub fn tool_down_seed(&self, position_m: &Vector3<f64>, phi_rad: f64) -> JointVector {
        let mut q = self.home_q;
        q[0] = position_m.y.atan2(position_m.x);
        q[3] = 0.0;
        q[5] = q[0] - phi_rad;
        self.working_range.clamp(&mut q);
        q
    }

    /// IK of a tool-down target from [`Arm::tool_down_seed`], within [`Arm::working_range`]
    /// (the branch the drive can follow).
    pub fn ik_tool_down(
        &self,
        position_m: &Vector3<f64>,
        phi_rad: f64,
        opts: &IkOptions,
    ) -> Result<IkSolution, IkError> {
        let seed = self.tool_down_seed(position_m, phi_rad);
        self.ik_in_range(
            &tool_down_pose(*position_m, phi_rad),
            &seed,
            opts,
            &self.working_range,
        )
    }

    /// Highest flange z at which the tool-down pose above (x, y) is solvable within the
    /// working range (bisection over z from `z_low_m`, 0.1 mm resolution), or `None` when even
    /// `z_low_m` is not. For planning waypoints: a far target high up is out of reach.
    pub fn max_tool_down_height_m(
        &self,
        x_m: f64,
        y_m: f64,
        phi_rad: f64,
        z_low_m: f64,
    ) -> Option<f64> {
        let opts = IkOptions::default();
        let ok = |z: f64| {
            self.ik_tool_down(&Vector3::new(x_m, y_m, z), phi_rad, &opts)
                .is_ok()
        };
        if !ok(z_low_m) {
            return None;
        }
        let (mut lo, mut hi) = (z_low_m, z_low_m + 2.0 * self.reach_m);
        while hi - lo > 1e-4 {
            let mid = 0.5 * (lo + hi);
            if ok(mid) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        Some(lo)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    /// SplitMix64: deterministic test randomness without a dependency.
    pub(crate) struct TestRng(u64);
    impl TestRng {
        pub(crate) fn new(seed: u64) -> Self {
            TestRng(seed)
        }
        pub(crate) fn next_f64(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        }
        pub(crate) fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * self.next_f64()
        }
    }

    fn arm() -> Arm {
        Arm::default_m20id25()
    }

    // Sums of the joint origins in WORKCELL.md's table, relative to J1's origin.
    const J1_Z: f64 = 0.7747 + 0.15701;

    #[test]
    fn unreachable_home_is_refused() {
        let text = crate::robot::spec::M20ID25_TOML.replace("position_m = [0.60, 0.0, 1.60]", "position_m = [3.0, 0.0, 1.60]");
        let spec = RobotSpec::from_toml_str(&text).expect("the numbers are valid");
        let err = Arm::new(spec).unwrap_err();
        assert!(matches!(err, ArmError::HomeUnreachable(_)), "{err}");
        assert!(err.to_string().contains("home pose is not reachable"), "{err}");
    }

    #[test]
    fn fk_at_zero_matches_hand_sum_of_origins() {
        let pose = arm().fk(&[0.0; 6]);
        let x = 0.07493 - 0.01753 + 0.30159 + 0.5842 + 0.08407;
        let y = -0.08509 + 0.01753 + 0.03962 - 0.05588 + 0.05207;
        let z = J1_Z + 0.26797 + 0.84098 + 0.24596;
        let expected = Vector3::new(x, y, z);
        assert!(
            (pose.translation.vector - expected).norm() < 1e-12,
            "{pose}"
        );
        // Flange z (tool axis) along world +x at q = 0 (J6 origin is rotated pi/2 about y).
        let tool_z = pose.rotation * Vector3::z();
        assert!((tool_z - Vector3::x()).norm() < 1e-12);
    }

    #[test]
    fn fk_hand_derived_tool_down_pose() {
        // J2 = 0 (upper arm vertical), J3 = 0 (forearm horizontal), J5 = pi/2 points the tool
        // down; J1 = pi/2 swings everything from +x to +y.
        let q = [FRAC_PI_2, 0.0, 0.0, 0.0, FRAC_PI_2, 0.0];
        let pose = arm().fk(&q);
        // In J1's frame: x = forward sum to J5, y = lateral sum, z down by 0.08407 from J5,
        // with J6's y offset unchanged (J5 rotates about y).
        let fwd = 0.07493 - 0.01753 + 0.30159 + 0.5842;
        let lat = -0.08509 + 0.01753 + 0.03962 - 0.05588 + 0.05207;
        let z = J1_Z + 0.26797 + 0.84098 + 0.24596 - 0.08407;
        // Rotating J1's frame by +90 deg about z: x1 -> world y, y1 -> world -x.
        let expected = Vector3::new(-lat, fwd, z);
        assert!(
            (pose.translation.vector - expected).norm() < 1e-12,
            "{pose}"
        );
        assert!(tool_tilt_rad(&pose) < 1e-12);
        // phi = J1 - J6 when J4 = 0.
        assert!((phi_of(&pose) - FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn tool_down_pose_and_phi_of_are_inverse() {
        for k in -7..=7 {
            let phi = k as f64 * 0.44;
            let pose = tool_down_pose(Vector3::new(0.5, -0.2, 1.0), phi);
            let wrapped = (phi + PI).rem_euclid(2.0 * PI) - PI;
            assert!((phi_of(&pose) - wrapped).abs() < 1e-12, "phi {phi}");
            assert!(tool_tilt_rad(&pose) < 1e-12);
        }
        // phi = 0: flange x along world -x, y along +y.
        let r = tool_down_rotation(0.0);
        assert!((r * Vector3::x() + Vector3::x()).norm() < 1e-12);
        assert!((r * Vector3::y() - Vector3::y()).norm() < 1e-12);
    }

    #[test]
    fn joint_frames_sit_on_their_axes() {
        let arm = arm();
        let frames = arm.joint_frames(&[0.0; 6]);
        // J1's axis is the world z axis.
        assert!(frames[0].translation.vector.xy().norm() < 1e-12);
        assert!((frames[0].translation.z - J1_Z).abs() < 1e-12);
        // The last frame is the flange (identity flange offset).
        assert!(
            (frames[5].translation.vector - arm.fk(&[0.0; 6]).translation.vector).norm() < 1e-12
        );
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let arm = arm();
        let mut rng = TestRng::new(7);
        for _ in 0..50 {
            let q: JointVector = std::array::from_fn(|i| {
                rng.uniform(arm.lower_limits_rad()[i], arm.upper_limits_rad()[i])
            });
            let jac = arm.jacobian(&q);
            let h = 1e-6;
            for i in 0..6 {
                let mut qp = q;
                let mut qm = q;
                qp[i] += h;
                qm[i] -= h;
                let (tp, tm) = (arm.fk(&qp), arm.fk(&qm));
                // Central difference; angular part via the rotation vector of R+ R-^T.
                let num = pose_error(&tp, &tm) / (2.0 * h);
                let col = jac.column(i);
                assert!((num - col).norm() < 1e-7, "joint {i}: {num} vs {col}");
            }
        }
    }

    #[test]
    fn ik_round_trip_random_configurations() {
        let arm = arm();
        let mut rng = TestRng::new(11);
        let opts = IkOptions::default();
        let mut worst = (0.0f64, 0.0f64);
        for trial in 0..300 {
            let q_true: JointVector = std::array::from_fn(|i| {
                rng.uniform(
                    arm.lower_limits_rad()[i] * 0.9,
                    arm.upper_limits_rad()[i] * 0.9,
                )
            });
            let target = arm.fk(&q_true);
            // Warm start a few tenths of a radian away, as a controller would.
            let seed: JointVector = std::array::from_fn(|i| q_true[i] + rng.uniform(-0.3, 0.3));
            let sol = arm
                .ik(&target, &seed, &opts)
                .unwrap_or_else(|e| panic!("trial {trial}: q {q_true:?}: {e}"));
            let achieved = arm.fk(&sol.q);
            let e = pose_error(&target, &achieved);
            let (ep, er) = (e.fixed_rows::<3>(0).norm(), e.fixed_rows::<3>(3).norm());
            assert!(ep < 1e-4 && er < 1e-4, "trial {trial}: {ep} m, {er} rad");
            assert!(arm.within_limits(&sol.q));
            worst = (worst.0.max(ep), worst.1.max(er));
        }
        assert!(worst.0 <= 1e-6 && worst.1 <= 1e-6, "worst {worst:?}");
    }

    #[test]
    fn ik_reports_out_of_reach() {
        let arm = arm();
        let target = tool_down_pose(Vector3::new(2.5, 0.0, 1.2), 0.0);
        let err = arm
            .ik(&target, &arm.home_q(), &IkOptions::default())
            .unwrap_err();
        assert!(matches!(err, IkError::OutOfReach { .. }), "{err}");
        // It got as close as it could: about 2.5 - reach - J2 offset away.
        assert!(
            err.best().position_error_m > 0.5 && err.best().position_error_m < 0.8,
            "{err}"
        );
        assert!(arm.within_limits(&err.best().q));
    }

    #[test]
    fn home_is_tool_down_above_the_cell_centre() {
        let arm = arm();
        let pose = arm.fk(&arm.home_q());
        let spec = &arm.spec().home;
        assert!((pose.translation.vector - Vector3::from(spec.position_m)).norm() < 1e-6);
        assert!(tool_tilt_rad(&pose) < 1e-6);
        assert!(phi_of(&pose).abs() < 1e-6);
        // Elbow up: the elbow (J3's frame) above the shoulder (J2's frame).
        let frames = arm.joint_frames(&arm.home_q());
        assert!(frames[2].translation.z > frames[1].translation.z + 0.5);
    }

    /// WORKCELL.md "Cell layout": flange gripping targets of pallet i at the pick and the place.
    pub(crate) fn pick_target(i: usize) -> Vector3<f64> {
        let (layer, c, r) = ((i / 4) as f64, (i % 2) as f64, ((i / 2) % 2) as f64);
        Vector3::new(
            0.276225 + 0.59055 * c,
            0.803275 + 0.6223 * r,
            0.7343 + 0.1143 * layer,
        )
    }

    pub(crate) fn place_target(i: usize) -> Vector3<f64> {
        let (layer, c, r) = ((i / 4) as f64, (i % 2) as f64, ((i / 2) % 2) as f64);
        let m = 4.0 - layer;
        Vector3::new(
            0.27623 + 0.59055 * c,
            -0.875 - 0.6223 * r,
            0.7624 + 0.1143 * m,
        )
    }

    /// Approach offset above grip height (WORKCELL.md "The expert").
    const APPROACH_M: f64 = 0.112;
    const ABOVE_PLACE_M: f64 = 0.11;

    /// Every grip and place target, its approach point and the point above the place, tool
    /// down, phi = 0, reachable within the limits from the tool-down seed, and the vertical
    /// between them (5 mm steps) too. The 2.0 m-high points are checked separately below.
    #[test]
    fn every_pick_and_place_target_is_reachable_tool_down() {
        let arm = arm();
        let opts = IkOptions::default();
        let mut failures = Vec::new();
        for i in 0..20 {
            for (kind, grip, above) in [
                ("pick", pick_target(i), APPROACH_M),
                ("place", place_target(i), APPROACH_M.max(ABOVE_PLACE_M)),
            ] {
                let mut z = grip.z;
                while z <= grip.z + above + 1e-9 {
                    let p = Vector3::new(grip.x, grip.y, z);
                    match arm.ik_tool_down(&p, 0.0, &opts) {
                        Ok(sol) => assert!(arm.working_range().contains(&sol.q)),
                        Err(e) => failures.push(format!("{kind} {i} at z {z:.4}: {e}")),
                    }
                    z += 0.005;
                }
                let top = Vector3::new(grip.x, grip.y, grip.z + above);
                if let Err(e) = arm.ik_tool_down(&top, 0.0, &opts) {
                    failures.push(format!("{kind} {i} approach {top:?}: {e}"));
                }
            }
        }
        // The whole phi range of the action space at every grip target (J6 = J1 - phi).
        for i in 0..20 {
            for p in [pick_target(i), place_target(i)] {
                for phi in [-PI, -FRAC_PI_2, FRAC_PI_2, PI] {
                    if let Err(e) = arm.ik_tool_down(&p, phi, &opts) {
                        failures.push(format!("pallet {i} {p:?} phi {phi}: {e}"));
                    }
                }
            }
        }
        let pass = Vector3::new(1.0, 0.0, 2.03);
        if let Err(e) = arm.ik_tool_down(&pass, 0.0, &opts) {
            failures.push(format!("pass-through {pass:?}: {e}"));
        }
        assert!(failures.is_empty(), "unreachable:\n{}", failures.join("\n"));
    }

    /// The expert's "approach the place (2.0 m high)" and "above the pick": the largest
    /// tool-down height reachable over each stack position. Far positions cannot reach 2.0 m
    /// (see docs/robot.md); this pins the numbers so a change to the arm data shows up.
    #[test]
    fn max_tool_down_height_over_the_stacks() {
        let arm = arm();
        for i in 0..4 {
            for (kind, p) in [("pick", pick_target(i)), ("place", place_target(i))] {
                let h = arm
                    .max_tool_down_height_m(p.x, p.y, 0.0, p.z)
                    .expect("grip reachable");
                println!(
                    "{kind} column {} row {}: max tool-down z {h:.4} m",
                    i % 2,
                    (i / 2) % 2
                );
                // Every column can rise at least 0.3 m above the top layer's approach point.
                assert!(
                    h > 0.7343 + 0.1143 * 4.0 + APPROACH_M + 0.3,
                    "{kind} {i}: {h}"
                );
            }
        }
    }
}
