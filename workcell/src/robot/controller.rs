//! The Cartesian motion controller and the joint drive under it.
//!
//! [`CartesianController`] moves a setpoint (flange position and tool-down angle phi) toward a
//! commanded target with speed and acceleration limits; [`ArmDrive`] follows that setpoint with
//! a few warm-started damped-least-squares IK iterations per physics step, clamped to the joint
//! limits and speeds. Both use fixed-size types only and never allocate in `step`.

use nalgebra::{Isometry3, Vector3, Vector6};
use serde::Deserialize;

use super::kinematics::{
    Arm, DlsParams, IkError, IkOptions, JointVector, phi_of, pose_error, tool_down_pose,
};
use super::spec::NUM_JOINTS;

/// Limits of the Cartesian setpoint (WORKCELL.md "Robot": 1.0 m/s, 4 m/s^2; the phi limits are
/// our defaults).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerLimits {
    pub max_speed_m_s: f64,
    pub max_accel_m_s2: f64,
    pub max_phi_rate_rad_s: f64,
    pub max_phi_accel_rad_s2: f64,
}

impl Default for ControllerLimits {
    fn default() -> Self {
        ControllerLimits {
            max_speed_m_s: 1.0,
            max_accel_m_s2: 4.0,
            max_phi_rate_rad_s: std::f64::consts::FRAC_PI_2,
            max_phi_accel_rad_s2: 2.0 * std::f64::consts::PI,
        }
    }
}

/// Largest speed from which a discrete-time trajectory (velocity held over each step of `dt_s`,
/// speed changing by at most `accel * dt_s` per step) can still stop exactly at distance
/// `distance`, moving at that speed for this step. Exact for the discrete system, so the
/// profile neither overshoots nor chatters at the end.
///
/// In units of `accel*dt` (speed) and `accel*dt^2` (distance): braking from u covers
/// G(u) = u + (u-1) + ... (positive terms) = n u - n(n-1)/2 with n = ceil(u); this returns
/// G^-1(distance), piecewise linear.
fn stoppable_speed(distance: f64, accel: f64, dt_s: f64) -> f64 {
    if distance <= 0.0 {
        return 0.0;
    }
    let unit_speed = accel * dt_s;
    let d = distance / (unit_speed * dt_s);
    // Smallest n >= 1 with n(n+1)/2 >= d.
    let mut n = ((-1.0 + (1.0 + 8.0 * d).sqrt()) * 0.5).ceil().max(1.0);
    while n > 1.0 && (n - 1.0) * n * 0.5 >= d {
        n -= 1.0;
    }
    while n * (n + 1.0) * 0.5 < d {
        n += 1.0;
    }
    let u = (d + n * (n - 1.0) * 0.5) / n;
    u * unit_speed
}

/// Relative tolerance on the acceleration limit for floating-point rounding.
const ACCEL_SLACK: f64 = 1e-10;

/// Moves a Cartesian setpoint toward a target: straight lines from rest, trapezoidal speed
/// profile, no overshoot.
///
/// Each step the controller picks the velocity it wants, `v_des` = toward the target at
/// `min(max_speed, stoppable_speed(distance))`, and turns the current velocity toward it by at
/// most `max_accel * dt`. With a fixed target and the setpoint at rest (or moving toward it),
/// velocity and `v_des` stay parallel to the segment, so the path is the straight segment and
/// the profile the discrete time-optimal trapezoid. When the target moves (every 10 physics
/// steps from a 24 Hz policy), the path bends smoothly instead, still within both limits.
/// Phi has its own 1-D profile with its own limits; it is not wrapped (a target of +pi from
/// -pi turns a full half turn, never across the seam).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CartesianController {
    limits: ControllerLimits,
    position_m: Vector3<f64>,
    velocity_m_s: Vector3<f64>,
    phi_rad: f64,
    phi_rate_rad_s: f64,
    target_position_m: Vector3<f64>,
    target_phi_rad: f64,
}

impl CartesianController {
    /// A controller at rest at (position, phi), targeting where it stands.
    pub fn new(limits: ControllerLimits, position_m: Vector3<f64>, phi_rad: f64) -> Self {
        CartesianController {
            limits,
            position_m,
            velocity_m_s: Vector3::zeros(),
            phi_rad,
            phi_rate_rad_s: 0.0,
            target_position_m: position_m,
            target_phi_rad: phi_rad,
        }
    }

    /// Jump to rest at (position, phi) and target it.
    pub fn reset(&mut self, position_m: Vector3<f64>, phi_rad: f64) {
        *self = CartesianController::new(self.limits, position_m, phi_rad);
    }

    /// Command a new target; takes effect at the next `step`.
    pub fn set_target(&mut self, position_m: Vector3<f64>, phi_rad: f64) {
        self.target_position_m = position_m;
        self.target_phi_rad = phi_rad;
    }

    /// Advance the setpoint by `dt_s` and return it (position m, phi rad).
    pub fn step(&mut self, dt_s: f64) -> (Vector3<f64>, f64) {
        debug_assert!(dt_s > 0.0, "dt_s must be positive, got {dt_s}");
        let lim = &self.limits;

        let to_target = self.target_position_m - self.position_m;
        let distance = to_target.norm();
        let dv_max = lim.max_accel_m_s2 * dt_s;
        let mut arrive = false;
        let v_des = if distance > 0.0 {
            let stop = stoppable_speed(distance, lim.max_accel_m_s2, dt_s);
            let speed = lim.max_speed_m_s.min(stop);
            // Landing on the target this step (speed * dt == distance): snap there exactly.
            arrive = speed * dt_s >= distance * (1.0 - 1e-12);
            to_target * (speed / distance)
        } else {
            Vector3::zeros()
        };
        let mut dv = v_des - self.velocity_m_s;
        let dv_norm = dv.norm();
        // The slack lets rounding in the last braking step through (it is 1e-10 relative),
        // so the profile lands on the target instead of a hair past it.
        if dv_norm > dv_max * (1.0 + ACCEL_SLACK) {
            dv *= dv_max / dv_norm;
            arrive = false;
        }
        self.velocity_m_s += dv;
        if arrive {
            self.position_m = self.target_position_m;
        } else {
            self.position_m += self.velocity_m_s * dt_s;
        }

        let dphi = self.target_phi_rad - self.phi_rad;
        let dw_max = lim.max_phi_accel_rad_s2 * dt_s;
        let rate =
            lim.max_phi_rate_rad_s
                .min(stoppable_speed(dphi.abs(), lim.max_phi_accel_rad_s2, dt_s));
        let rate_des = rate.copysign(dphi) * if dphi == 0.0 { 0.0 } else { 1.0 };
        let mut phi_arrive = rate * dt_s >= dphi.abs() * (1.0 - 1e-12) && dphi != 0.0;
        let mut dw = rate_des - self.phi_rate_rad_s;
        if dw.abs() > dw_max * (1.0 + ACCEL_SLACK) {
            dw = dw_max.copysign(dw);
            phi_arrive = false;
        }
        self.phi_rate_rad_s += dw;
        if phi_arrive {
            self.phi_rad = self.target_phi_rad;
        } else {
            self.phi_rad += self.phi_rate_rad_s * dt_s;
        }
        (self.position_m, self.phi_rad)
    }

    /// Move the setpoint to (position, phi) with the given velocities (clamped to the limits),
    /// keeping the target: used by [`ArmDrive`] when the arm cannot follow (out of reach,
    /// working-range corner, joint speed), so the setpoint never runs away from the arm. The
    /// velocity jumps to the arm's, by design: the arm is what moves.
    pub fn hold_at(
        &mut self,
        position_m: Vector3<f64>,
        phi_rad: f64,
        velocity_m_s: Vector3<f64>,
        phi_rate_rad_s: f64,
    ) {
        self.position_m = position_m;
        let speed = velocity_m_s.norm();
        self.velocity_m_s = if speed > self.limits.max_speed_m_s {
            velocity_m_s * (self.limits.max_speed_m_s / speed)
        } else {
            velocity_m_s
        };
        self.phi_rad = phi_rad;
        self.phi_rate_rad_s = phi_rate_rad_s.clamp(
            -self.limits.max_phi_rate_rad_s,
            self.limits.max_phi_rate_rad_s,
        );
    }

    /// True when the setpoint is within `tol_m` of the target position and `tol_rad` of the
    /// target phi.
    pub fn is_settled(&self, tol_m: f64, tol_rad: f64) -> bool {
        (self.target_position_m - self.position_m).norm() <= tol_m
            && (self.target_phi_rad - self.phi_rad).abs() <= tol_rad
    }

    pub fn limits(&self) -> &ControllerLimits {
        &self.limits
    }

    /// Current setpoint position, m.
    pub fn position_m(&self) -> Vector3<f64> {
        self.position_m
    }

    /// Current setpoint phi, rad.
    pub fn phi_rad(&self) -> f64 {
        self.phi_rad
    }

    /// Setpoint velocity over the last step, m/s.
    pub fn velocity_m_s(&self) -> Vector3<f64> {
        self.velocity_m_s
    }

    /// Setpoint phi rate over the last step, rad/s.
    pub fn phi_rate_rad_s(&self) -> f64 {
        self.phi_rate_rad_s
    }

    pub fn target_position_m(&self) -> Vector3<f64> {
        self.target_position_m
    }

    pub fn target_phi_rad(&self) -> f64 {
        self.target_phi_rad
    }
}

/// Options of the joint drive under the Cartesian controller.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DriveConfig {
    /// DLS iterations toward the new setpoint per physics step (1-3 is plenty: the setpoint
    /// moves at most ~4 mm per 240 Hz step).
    pub ik_iterations_per_step: usize,
    /// Damping lambda of those iterations (m or rad). Small: it only matters near singularity.
    pub damping: f64,
    /// Skip further iterations once the pose error is below this, m (and the same number in
    /// rad for rotation).
    pub tolerance: f64,
    /// Weight of rotation error against position error in the least squares, m per rad. Only
    /// matters when the setpoint is out of reach: a high weight keeps the tool down and gives
    /// up position instead of tilting the tool to get closer.
    pub rotation_weight_m_per_rad: f64,
    /// When the flange lags the setpoint by more than this (m), or phi by more than
    /// `max_phi_lag_rad`, the setpoint is pulled back to this distance from the flange and
    /// stopped ([`CartesianController::hold_at`]). Normal tracking lags are below 0.1 mm.
    pub max_lag_m: f64,
    pub max_phi_lag_rad: f64,
}

impl Default for DriveConfig {
    fn default() -> Self {
        DriveConfig {
            ik_iterations_per_step: 2,
            damping: 1e-3,
            tolerance: 1e-7,
            rotation_weight_m_per_rad: 10.0,
            max_lag_m: 0.005,
            max_phi_lag_rad: 0.02,
        }
    }
}

/// Owns the arm, the Cartesian controller and the joint state; one `step` per physics step.
#[derive(Debug, Clone)]
pub struct ArmDrive {
    arm: Arm,
    controller: CartesianController,
    config: DriveConfig,
    q: JointVector,
    joint_velocity_rad_s: JointVector,
    flange_pose: Isometry3<f64>,
    setpoint_pose: Isometry3<f64>,
    holding: bool,
}

impl ArmDrive {
    /// A drive at rest in the arm's home configuration.
    pub fn new(arm: Arm, limits: ControllerLimits, config: DriveConfig) -> Self {
        let q = arm.home_q();
        let flange_pose = arm.fk(&q);
        let controller =
            CartesianController::new(limits, flange_pose.translation.vector, phi_of(&flange_pose));
        let mut drive = ArmDrive {
            arm,
            controller,
            config,
            q,
            joint_velocity_rad_s: [0.0; NUM_JOINTS],
            flange_pose,
            setpoint_pose: flange_pose,
            holding: false,
        };
        drive.reset(q);
        drive
    }

    /// Put the arm at rest at `q` (clamped to the limits); the setpoint and target become the
    /// flange's tool-down projection there (position and phi of fk(q)).
    pub fn reset(&mut self, q: JointVector) {
        let mut q = q;
        self.arm.working_range().clamp(&mut q);
        self.q = q;
        self.joint_velocity_rad_s = [0.0; NUM_JOINTS];
        self.flange_pose = self.arm.fk(&q);
        let p = self.flange_pose.translation.vector;
        let phi = phi_of(&self.flange_pose);
        self.controller.reset(p, phi);
        self.setpoint_pose = tool_down_pose(p, phi);
        self.holding = false;
    }

    /// Put the arm at rest tool down at (position, phi), solved by [`Arm::ik_tool_down`] within
    /// the working range (e.g. a perturbed start pose). On error the drive is unchanged.
    pub fn reset_to_pose(&mut self, position_m: Vector3<f64>, phi_rad: f64) -> Result<(), IkError> {
        let sol = self
            .arm
            .ik_tool_down(&position_m, phi_rad, &IkOptions::default())?;
        self.reset(sol.q);
        Ok(())
    }

    /// Back to the home configuration, at rest.
    pub fn reset_home(&mut self) {
        self.reset(self.arm.home_q());
    }

    /// Command a flange target (tool down, phi about the vertical).
    pub fn set_target(&mut self, position_m: Vector3<f64>, phi_rad: f64) {
        self.controller.set_target(position_m, phi_rad);
    }

    /// Advance one physics step: move the setpoint, run the warm-started DLS iterations toward
    /// it, clamp to the joint limits, then scale the whole joint step down uniformly if any
    /// joint would exceed `max_speed * dt` (which keeps the flange on its path direction).
    /// Returns the new joint angles.
    pub fn step(&mut self, dt_s: f64) -> JointVector {
        let (p, phi) = self.controller.step(dt_s);
        self.setpoint_pose = tool_down_pose(p, phi);
        let q_start = self.q;
        let mut q = q_start;
        let tol = self.config.tolerance;
        let w = self.config.rotation_weight_m_per_rad;
        let cost = |e: &Vector6<f64>| {
            e.fixed_rows::<3>(0).norm_squared() + w * w * e.fixed_rows::<3>(3).norm_squared()
        };
        let max_speed = *self.arm.max_speeds_rad_s();
        let (mut pose, mut jac) = self.arm.fk_jacobian(&q);
        let mut err: Vector6<f64> = pose_error(&self.setpoint_pose, &pose);
        let mut damping = self.config.damping;
        for _ in 0..self.config.ik_iterations_per_step {
            if err.fixed_rows::<3>(0).norm() <= tol && err.fixed_rows::<3>(3).norm() <= tol {
                break;
            }
            let range = *self.arm.working_range();
            let params = DlsParams {
                damping,
                max_step_rad: f64::INFINITY,
                rotation_weight_m_per_rad: w,
            };
            let dq = self.arm.dls_step(&q, &jac, &err, &params, &range);
            // Scale the step so the change since the start of this physics step stays within
            // max_speed * dt for every joint (uniform scaling keeps the step's direction).
            let mut scale: f64 = 1.0;
            for i in 0..NUM_JOINTS {
                let allowed = max_speed[i] * dt_s;
                let from_start = q[i] - q_start[i];
                let next = from_start + dq[i];
                if next.abs() > allowed {
                    let room = if dq[i] > 0.0 {
                        allowed - from_start
                    } else {
                        allowed + from_start
                    };
                    scale = scale.min((room / dq[i].abs()).max(0.0));
                }
            }
            let mut q_new = q;
            for i in 0..NUM_JOINTS {
                q_new[i] += dq[i] * scale;
            }
            range.clamp(&mut q_new);
            let (pose_new, jac_new) = self.arm.fk_jacobian(&q_new);
            let err_new = pose_error(&self.setpoint_pose, &pose_new);
            // Levenberg-Marquardt guard: never take a step that makes the pose worse (near the
            // stretched-arm singularity an undamped step can flip the elbow or tilt the tool).
            if cost(&err_new) < cost(&err) {
                q = q_new;
                pose = pose_new;
                jac = jac_new;
                err = err_new;
            } else {
                damping *= 10.0;
            }
        }
        for i in 0..NUM_JOINTS {
            // Guard against rounding past the speed limit.
            let allowed = max_speed[i] * dt_s;
            q[i] = q[i].clamp(q_start[i] - allowed, q_start[i] + allowed);
            self.joint_velocity_rad_s[i] = (q[i] - q_start[i]) / dt_s;
        }
        self.q = q;
        let previous_pose = self.flange_pose;
        self.flange_pose = pose;

        // Keep the setpoint within reach of the arm.
        let actual_p = pose.translation.vector;
        let lag = p - actual_p;
        let lag_m = lag.norm();
        let actual_phi = phi_of(&pose);
        // Phi lag as the wrapped difference; the setpoint keeps its unwrapped value.
        let phi_lag = (phi - actual_phi + std::f64::consts::PI)
            .rem_euclid(2.0 * std::f64::consts::PI)
            - std::f64::consts::PI;
        self.holding = lag_m > self.config.max_lag_m || phi_lag.abs() > self.config.max_phi_lag_rad;
        if self.holding {
            let held_p = if lag_m > self.config.max_lag_m {
                actual_p + lag * (self.config.max_lag_m / lag_m)
            } else {
                p
            };
            let held_phi = phi - phi_lag
                + phi_lag.clamp(-self.config.max_phi_lag_rad, self.config.max_phi_lag_rad);
            // The arm's own velocity over this step, so the setpoint moves on with the arm.
            let velocity = (actual_p - previous_pose.translation.vector) / dt_s;
            let phi_step = (actual_phi - phi_of(&previous_pose) + std::f64::consts::PI)
                .rem_euclid(2.0 * std::f64::consts::PI)
                - std::f64::consts::PI;
            self.controller
                .hold_at(held_p, held_phi, velocity, phi_step / dt_s);
            self.setpoint_pose = tool_down_pose(held_p, held_phi);
        }
        q
    }

    pub fn arm(&self) -> &Arm {
        &self.arm
    }

    pub fn controller(&self) -> &CartesianController {
        &self.controller
    }

    pub fn config(&self) -> &DriveConfig {
        &self.config
    }

    /// Joint angles, rad.
    pub fn q(&self) -> JointVector {
        self.q
    }

    /// Joint velocities over the last step, rad/s.
    pub fn joint_velocity_rad_s(&self) -> JointVector {
        self.joint_velocity_rad_s
    }

    /// Actual flange pose, fk(q).
    pub fn flange_pose(&self) -> Isometry3<f64> {
        self.flange_pose
    }

    /// Pose the controller asks for this step (tool down at the setpoint).
    pub fn setpoint_pose(&self) -> Isometry3<f64> {
        self.setpoint_pose
    }

    /// True when the last step held the setpoint back because the arm could not follow it (out
    /// of reach, at the working range, or at a joint speed limit).
    pub fn is_holding(&self) -> bool {
        self.holding
    }

    /// Tracking error of the flange against the setpoint: (position m, rotation rad).
    pub fn tracking_error(&self) -> (f64, f64) {
        let e = pose_error(&self.setpoint_pose, &self.flange_pose);
        (e.fixed_rows::<3>(0).norm(), e.fixed_rows::<3>(3).norm())
    }
}

#[cfg(test)]
mod tests {
    use super::super::kinematics::tests::{TestRng, pick_target, place_target};
    use super::super::kinematics::{phi_of, tool_tilt_rad};
    use super::*;

    const DT: f64 = 1.0 / 240.0;

    #[test]
    fn stoppable_speed_is_exact_on_the_grid() {
        let (a, dt) = (4.0, DT);
        let u = a * dt;
        // Braking from n units covers n(n+1)/2 units of distance.
        for n in 1..50 {
            let d = (n * (n + 1) / 2) as f64 * u * dt;
            assert!((stoppable_speed(d, a, dt) - n as f64 * u).abs() < 1e-12 * n as f64);
        }
        assert_eq!(stoppable_speed(0.0, a, dt), 0.0);
    }

    /// Run a fixed-target move from rest and check straightness, limits, arrival, no overshoot.
    fn check_straight_move(
        from: Vector3<f64>,
        to: Vector3<f64>,
        limits: ControllerLimits,
    ) -> usize {
        let mut c = CartesianController::new(limits, from, 0.0);
        c.set_target(to, 0.0);
        let seg = to - from;
        let len = seg.norm();
        let dir = seg / len;
        let mut v_prev = Vector3::zeros();
        let mut s_prev = 0.0;
        let tol = 1e-9;
        for k in 0..100_000 {
            let (p, _) = c.step(DT);
            let rel = p - from;
            let s = rel.dot(&dir);
            let off_line = (rel - dir * s).norm();
            assert!(
                off_line <= 1e-9 * len.max(1.0),
                "step {k}: {off_line} m off the segment"
            );
            assert!(s <= len + 1e-12, "step {k}: overshoot {} m", s - len);
            assert!(
                s >= s_prev - 1e-15,
                "step {k}: moved backwards {s} {s_prev} {len} {:?} {:?}",
                c.velocity_m_s(),
                p - to
            );
            let v = c.velocity_m_s();
            assert!(
                v.norm() <= limits.max_speed_m_s * (1.0 + tol),
                "step {k}: speed {}",
                v.norm()
            );
            let acc = (v - v_prev).norm() / DT;
            assert!(
                acc <= limits.max_accel_m_s2 * (1.0 + tol),
                "step {k}: accel {acc}"
            );
            v_prev = v;
            s_prev = s;
            if p == to && v == Vector3::zeros() {
                return k + 1;
            }
        }
        panic!("never arrived");
    }

    #[test]
    fn straight_line_moves_respect_limits_and_arrive_exactly() {
        let lim = ControllerLimits::default();
        let mut rng = TestRng::new(3);
        for _ in 0..200 {
            let a = Vector3::new(
                rng.uniform(0.0, 1.2),
                rng.uniform(-1.7, 1.7),
                rng.uniform(0.6, 2.1),
            );
            let b = Vector3::new(
                rng.uniform(0.0, 1.2),
                rng.uniform(-1.7, 1.7),
                rng.uniform(0.6, 2.1),
            );
            check_straight_move(a, b, lim);
        }
        // Tiny moves (shorter than one accel step) and exact trapezoid timing on a 1 m move:
        // 0.25 s ramp up, 0.75 s cruise, 0.25 s ramp down = 1.25 s = 300 steps, +-2 steps.
        check_straight_move(Vector3::zeros(), Vector3::new(1e-5, 0.0, 0.0), lim);
        let steps = check_straight_move(Vector3::zeros(), Vector3::new(1.0, 0.0, 0.0), lim);
        assert!((298..=303).contains(&steps), "1 m took {steps} steps");
    }

    #[test]
    fn changing_targets_every_tenth_step_stay_within_limits() {
        let lim = ControllerLimits::default();
        let mut rng = TestRng::new(5);
        let mut c = CartesianController::new(lim, Vector3::new(0.6, 0.0, 1.5), 0.0);
        let mut v_prev = Vector3::zeros();
        let mut w_prev = 0.0;
        for k in 0..24_000 {
            if k % 10 == 0 {
                let t = Vector3::new(
                    rng.uniform(0.0, 1.2),
                    rng.uniform(-1.7, 1.7),
                    rng.uniform(0.6, 2.1),
                );
                c.set_target(t, rng.uniform(-std::f64::consts::PI, std::f64::consts::PI));
            }
            c.step(DT);
            let v = c.velocity_m_s();
            assert!(v.norm() <= lim.max_speed_m_s * (1.0 + 1e-9));
            assert!((v - v_prev).norm() / DT <= lim.max_accel_m_s2 * (1.0 + 1e-9));
            let w = c.phi_rate_rad_s();
            assert!(w.abs() <= lim.max_phi_rate_rad_s * (1.0 + 1e-9));
            assert!((w - w_prev).abs() / DT <= lim.max_phi_accel_rad_s2 * (1.0 + 1e-9));
            v_prev = v;
            w_prev = w;
        }
        // After the last target: settles exactly.
        for _ in 0..2400 {
            c.step(DT);
        }
        assert!(c.is_settled(0.0, 0.0));
        assert_eq!(c.velocity_m_s(), Vector3::zeros());
        assert_eq!(c.phi_rate_rad_s(), 0.0);
    }

    #[test]
    fn phi_profile_arrives_without_overshoot() {
        let lim = ControllerLimits::default();
        let p = Vector3::new(0.6, 0.0, 1.5);
        let mut c = CartesianController::new(lim, p, -3.0);
        c.set_target(p, 3.0);
        let mut prev = -3.0;
        for _ in 0..10_000 {
            let (_, phi) = c.step(DT);
            assert!(
                phi <= 3.0 && phi >= prev,
                "{phi} {prev} {}",
                c.phi_rate_rad_s()
            );
            prev = phi;
        }
        assert_eq!(c.phi_rad(), 3.0);
    }

    fn drive() -> ArmDrive {
        ArmDrive::new(
            Arm::default_m20id25(),
            ControllerLimits::default(),
            DriveConfig::default(),
        )
    }

    #[test]
    fn drive_tracks_a_one_metre_move_and_respects_joint_speeds() {
        let mut d = drive();
        let start = d.flange_pose().translation.vector;
        let target = start + Vector3::new(0.0, 1.0, -0.3) / (1.09f64).sqrt();
        d.set_target(target, 0.3);
        let max_speed = *d.arm().max_speeds_rad_s();
        let mut worst_tracking: f64 = 0.0;
        for _ in 0..(3.0 / DT) as usize {
            let q_prev = d.q();
            let q = d.step(DT);
            for i in 0..6 {
                assert!(
                    (q[i] - q_prev[i]).abs() <= max_speed[i] * DT * (1.0 + 1e-12),
                    "joint {i}"
                );
            }
            assert!(d.arm().working_range().contains(&q));
            worst_tracking = worst_tracking.max(d.tracking_error().0);
        }
        let (ep, er) = d.tracking_error();
        let final_err = (d.flange_pose().translation.vector - target).norm();
        assert!(final_err < 1e-6, "final error {final_err} m");
        assert!(ep < 1e-6 && er < 1e-6);
        // While moving, the flange stays within a fraction of a millimetre of the setpoint.
        assert!(worst_tracking < 1e-4, "worst tracking {worst_tracking} m");
        assert!((phi_of(&d.flange_pose()) - 0.3).abs() < 1e-6);
        assert!(tool_tilt_rad(&d.flange_pose()) < 1e-6);
    }

    #[test]
    fn joint_speed_limit_holds_for_a_fast_wrist_command() {
        // Ask for phi to flip faster than J6 can turn: the drive must clamp, never exceed.
        let arm = Arm::default_m20id25();
        let limits = ControllerLimits {
            max_phi_rate_rad_s: 100.0,
            max_phi_accel_rad_s2: 1e5,
            ..Default::default()
        };
        let mut d = ArmDrive::new(arm, limits, DriveConfig::default());
        d.set_target(d.controller().position_m(), 3.0);
        let max_speed = *d.arm().max_speeds_rad_s();
        let mut saturated = false;
        for _ in 0..480 {
            let q_prev = d.q();
            let q = d.step(DT);
            for i in 0..6 {
                let step = (q[i] - q_prev[i]).abs();
                assert!(step <= max_speed[i] * DT * (1.0 + 1e-12), "joint {i}");
                saturated |= step >= max_speed[i] * DT * (1.0 - 1e-9);
            }
        }
        assert!(saturated, "the test never reached a speed limit");
        assert!((phi_of(&d.flange_pose()) - 3.0).abs() < 1e-6);
    }

    /// The expert's path (WORKCELL.md "The expert") for every pallet, with the 2.0 m "above"
    /// heights lowered to 5 cm under the reachable maximum where 2.0 m is out of reach: the
    /// drive tracks within 0.5 mm all along, never holds, and lands within 1 um at each
    /// waypoint.
    #[test]
    fn drive_follows_the_expert_path_for_every_pallet() {
        let arm = Arm::default_m20id25();
        let high = |p: Vector3<f64>| {
            let h = arm
                .max_tool_down_height_m(p.x, p.y, 0.0, p.z)
                .expect("grip reachable");
            Vector3::new(p.x, p.y, (h - 0.05).min(2.0))
        };
        for i in 0..20 {
            let mut d = drive();
            let pick = pick_target(i);
            let place = place_target(i);
            let waypoints = [
                high(pick),
                pick + Vector3::new(0.0, 0.0, 0.112),
                pick,
                pick + Vector3::new(0.0, 0.0, 0.112),
                high(pick),
                Vector3::new(1.0, 0.0, 2.03),
                high(place),
                place + Vector3::new(0.0, 0.0, 0.11),
                place,
            ];
            for w in waypoints {
                d.set_target(w, 0.0);
                let mut worst: f64 = 0.0;
                for _ in 0..(4.0 / DT) as usize {
                    d.step(DT);
                    worst = worst.max(d.tracking_error().0);
                    assert!(
                        !d.is_holding(),
                        "pallet {i} waypoint {w:?}: holding at {:?}",
                        d.q()
                    );
                }
                let err = (d.flange_pose().translation.vector - w).norm();
                assert!(err < 1e-6, "pallet {i} waypoint {w:?}: error {err}");
                assert!(worst < 5e-4, "pallet {i} waypoint {w:?}: tracking {worst}");
            }
        }
    }

    /// An unreachable setpoint (2.0 m above the far place, WORKCELL.md's "approach the place")
    /// leaves the arm stretched as close as it gets, finite and within limits, and it recovers
    /// exactly once the target is reachable again.
    #[test]
    fn drive_survives_an_unreachable_target() {
        let mut d = drive();
        let far = place_target(3);
        d.set_target(Vector3::new(far.x, far.y, 2.0), 0.0);
        for _ in 0..(4.0 / DT) as usize {
            let q = d.step(DT);
            assert!(q.iter().all(|v| v.is_finite()) && d.arm().working_range().contains(&q));
        }
        let (ep, _) = d.tracking_error();
        // Max tool-down height there is about 1.716 m. The least-squares compromise, with
        // rotation weighted 10 m/rad, keeps the tool down and gives up about 0.12 m of
        // position (mostly xy, toward the base); the setpoint waits max_lag_m ahead.
        let short = (d.flange_pose().translation.vector - Vector3::new(far.x, far.y, 2.0)).norm();
        assert!(
            short > 0.05 && short < 0.3,
            "flange {short} m from the target"
        );
        assert!(ep <= d.config().max_lag_m * (1.0 + 1e-9), "lag {ep}");
        assert!(
            tool_tilt_rad(&d.flange_pose()) < 1e-3,
            "tilt {}",
            tool_tilt_rad(&d.flange_pose())
        );
        let reachable = far + Vector3::new(0.0, 0.0, 0.3);
        d.set_target(reachable, 0.0);
        for _ in 0..(4.0 / DT) as usize {
            d.step(DT);
        }
        let err = (d.flange_pose().translation.vector - reachable).norm();
        assert!(err < 1e-6, "after recovery: {err} m");
        assert!(tool_tilt_rad(&d.flange_pose()) < 1e-6);
    }

    /// Lowest point of the elbow, forearm and wrist capsules above the flange, tool down
    /// at every grip and place target: the arm must clear the pallet it handles.
    #[test]
    fn link_capsules_stay_above_the_flange_at_grip_poses() {
        let arm = Arm::default_m20id25();
        let opts = IkOptions::default();
        let mut lowest = f64::INFINITY;
        for i in 0..20 {
            for p in [pick_target(i), place_target(i)] {
                let sol = arm.ik_tool_down(&p, 0.0, &opts).unwrap();
                let frames = arm.joint_frames(&sol.q);
                for c in arm
                    .link_capsules()
                    .iter()
                    .filter(|c| c.frame_index >= 2 && c.name != "flange")
                {
                    let f = &frames[c.frame_index];
                    let z = (f * c.a).z.min((f * c.b).z) - c.radius_m - p.z;
                    lowest = lowest.min(z);
                }
            }
        }
        println!("lowest link capsule point above the flange at grip poses: {lowest:.4} m");
        // The wrist housing (radius 0.07 around J5, 0.084 above the flange) is the lowest.
        assert!(lowest > 0.0 && lowest < 0.05, "{lowest}");
    }

    /// A policy commands anything in the normalization workspace (WORKCELL.md: x 0..1.2,
    /// y -1.7..1.7, z 0.6..2.1, phi -pi..pi), much of it unreachable or inside the robot. The
    /// drive must stay finite, within limits and speeds, and report the tilt it ends up with.
    #[test]
    fn drive_survives_random_workspace_targets() {
        for seed in [21, 22, 23] {
            random_workspace_run(seed);
        }
    }

    fn random_workspace_run(seed: u64) {
        let mut d = drive();
        let mut rng = TestRng::new(seed);
        let max_speed = *d.arm().max_speeds_rad_s();
        let mut held_steps = 0;
        let mut worst_tilt: f64 = 0.0;
        let mut tilted_steps = 0;
        let n = 240 * 600;
        for k in 0..n {
            if k % 240 == 0 {
                let t = Vector3::new(
                    rng.uniform(0.0, 1.2),
                    rng.uniform(-1.7, 1.7),
                    rng.uniform(0.6, 2.1),
                );
                d.set_target(t, rng.uniform(-std::f64::consts::PI, std::f64::consts::PI));
            }
            let q_prev = d.q();
            let q = d.step(DT);
            assert!(q.iter().all(|v| v.is_finite()) && d.arm().working_range().contains(&q));
            for i in 0..6 {
                assert!((q[i] - q_prev[i]).abs() <= max_speed[i] * DT * (1.0 + 1e-12));
            }
            held_steps += d.is_holding() as usize;
            let tilt = tool_tilt_rad(&d.flange_pose());
            worst_tilt = worst_tilt.max(tilt);
            if tilt > 0.01 {
                tilted_steps += 1;
            }
        }
        println!(
            "random workspace targets (seed {seed}): worst tilt {worst_tilt:.4} rad, {tilted_steps} of {n} steps \
             tilted > 0.01 rad, {held_steps} steps holding"
        );
        assert!(worst_tilt < 0.2, "worst tilt {worst_tilt}");
        // Wherever that left the arm, every grip target is reached again exactly.
        for i in 0..20 {
            for p in [pick_target(i), place_target(i)] {
                d.set_target(p, 0.0);
                for _ in 0..(5.0 / DT) as usize {
                    d.step(DT);
                }
                let err = (d.flange_pose().translation.vector - p).norm();
                assert!(
                    err < 1e-6,
                    "pallet {i} target {p:?}: error {err} m q {:?} pose {:?}",
                    d.q(),
                    d.flange_pose().translation
                );
                assert!(tool_tilt_rad(&d.flange_pose()) < 1e-6);
            }
        }
    }

    #[test]
    fn reset_to_pose_starts_at_rest_there() {
        let mut d = drive();
        let p = Vector3::new(0.9, 0.4, 1.3);
        d.reset_to_pose(p, 0.7).unwrap();
        assert!((d.flange_pose().translation.vector - p).norm() < 1e-6);
        assert!((phi_of(&d.flange_pose()) - 0.7).abs() < 1e-6);
        assert!(d.controller().is_settled(1e-6, 1e-6));
        d.step(DT);
        assert!((d.flange_pose().translation.vector - p).norm() < 1e-6);
        assert!(d.reset_to_pose(Vector3::new(3.0, 0.0, 1.0), 0.0).is_err());
        assert!(
            (d.flange_pose().translation.vector - p).norm() < 1e-6,
            "unchanged on error"
        );
    }

    #[test]
    fn drive_is_deterministic() {
        let run = || {
            let mut d = drive();
            let mut rng = TestRng::new(9);
            let mut trace = Vec::new();
            for k in 0..2400 {
                if k % 10 == 0 {
                    let t = Vector3::new(
                        rng.uniform(0.3, 0.9),
                        rng.uniform(-1.0, 1.0),
                        rng.uniform(0.9, 1.6),
                    );
                    d.set_target(t, rng.uniform(-1.0, 1.0));
                }
                trace.push(d.step(DT));
            }
            trace
        };
        assert_eq!(run(), run());
    }

    #[test]
    fn ik_options_and_limits_deserialize_with_defaults() {
        let lim: ControllerLimits = toml::from_str("max_speed_m_s = 0.5").unwrap();
        assert_eq!(lim.max_speed_m_s, 0.5);
        assert_eq!(lim.max_accel_m_s2, 4.0);
        assert!(toml::from_str::<ControllerLimits>("max_speed = 0.5").is_err());
        let opts: IkOptions = toml::from_str("max_iterations = 5").unwrap();
        assert_eq!(opts.max_iterations, 5);
        assert!(toml::from_str::<DriveConfig>("ik_iterations = 5").is_err());
    }

    /// Timing of the hot paths; run with
    /// `cargo test --release -- --ignored --nocapture timing`.
    #[test]
    #[ignore]
    fn timing() {
        use std::time::Instant;
        let arm = Arm::default_m20id25();
        let mut rng = TestRng::new(1);
        let qs: Vec<JointVector> = (0..1000)
            .map(|_| {
                std::array::from_fn(|i| {
                    rng.uniform(
                        arm.lower_limits_rad()[i] * 0.9,
                        arm.upper_limits_rad()[i] * 0.9,
                    )
                })
            })
            .collect();
        let n = 200_000;
        let t = Instant::now();
        let mut acc = 0.0;
        for k in 0..n {
            acc += arm.fk(&qs[k % 1000]).translation.x;
        }
        println!(
            "fk: {:.3} us/call ({acc:.1})",
            t.elapsed().as_secs_f64() * 1e6 / n as f64
        );
        let t = Instant::now();
        for k in 0..n {
            acc += arm.fk_jacobian(&qs[k % 1000]).1[(0, 0)];
        }
        println!(
            "fk+jacobian: {:.3} us/call ({acc:.1})",
            t.elapsed().as_secs_f64() * 1e6 / n as f64
        );

        // IK from a warm start 0.3 rad away, and cold from the tool-down seed.
        let opts = IkOptions::default();
        let targets: Vec<_> = qs.iter().map(|q| arm.fk(q)).collect();
        let seeds: Vec<JointVector> = qs
            .iter()
            .map(|q| std::array::from_fn(|i| q[i] + rng.uniform(-0.3, 0.3)))
            .collect();
        let t = Instant::now();
        let mut iters = 0;
        let mut worst = (0.0f64, 0.0f64);
        for k in 0..20_000 {
            let sol = arm.ik(&targets[k % 1000], &seeds[k % 1000], &opts).unwrap();
            iters += sol.iterations;
            worst = (
                worst.0.max(sol.position_error_m),
                worst.1.max(sol.rotation_error_rad),
            );
        }
        println!(
            "ik warm (0.3 rad): {:.3} us/call, {:.2} iterations/call, worst {:.2e} m {:.2e} rad",
            t.elapsed().as_secs_f64() * 1e6 / 20_000.0,
            iters as f64 / 20_000.0,
            worst.0,
            worst.1
        );
        let grips: Vec<_> = (0..20)
            .flat_map(|i| [pick_target(i), place_target(i)])
            .collect();
        let t = Instant::now();
        let mut iters = 0;
        for k in 0..20_000 {
            iters += arm
                .ik_tool_down(&grips[k % 40], 0.0, &opts)
                .unwrap()
                .iterations;
        }
        println!(
            "ik cold tool-down from the seed (40 grip targets): {:.3} us/call, {:.2} iterations/call",
            t.elapsed().as_secs_f64() * 1e6 / 20_000.0,
            iters as f64 / 20_000.0
        );

        println!("home q {:?}, reach {:.4} m", arm.home_q(), arm.reach_m());
        let mut d = ArmDrive::new(arm, ControllerLimits::default(), DriveConfig::default());
        let n = 240 * 200;
        let t = Instant::now();
        for k in 0..n {
            if k % 10 == 0 {
                let g = grips[(k / 600) % 40];
                d.set_target(
                    g + Vector3::new(0.0, 0.0, 0.112 * ((k / 240) % 3) as f64),
                    0.0,
                );
            }
            d.step(DT);
        }
        println!(
            "ArmDrive::step: {:.3} us/call",
            t.elapsed().as_secs_f64() * 1e6 / n as f64
        );
    }
}
