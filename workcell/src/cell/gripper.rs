//! The three-finger centric gripper: a palm that rides on the flange, and three fingers at 120
//! degrees, each a dynamic body on a prismatic joint driven by a force-limited motor (kinematic
//! fingers are infinitely stiff and give kilonewton squeezes, STACK.md). The fingers close
//! radially at a finite speed, so an off-centre boss that is free to slide is pushed toward the
//! axis, and a boss outside the pads' reach is missed.
//!
//! The grip rule (WORKCELL.md "Gripper"): it engages when all three pads touch the boss with the
//! flange within tolerance of the grip height; from then on the pallet is held by a fixed joint at
//! the relative pose it has at that moment (a misalignment at grip time is carried into the
//! place). Closing on nothing, or at the wrong height, is a failed grip.

use crate::config::GripperConfig;
use nalgebra::Vector3;

/// What the gripper is doing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GripState {
    Open,
    /// Closing since this simulated time.
    Closing { since_s: f64 },
    /// Holding the active pallet.
    Holding,
    /// Closed without engaging; stays so until the command opens it.
    Failed,
    /// Opening (after a release or a failure).
    Opening,
}

impl GripState {
    /// Fingers driven closed.
    pub fn fingers_closing(self) -> bool {
        matches!(self, GripState::Closing { .. } | GripState::Holding | GripState::Failed)
    }
}

/// Radial unit vector of finger `i` in the palm frame (fingers at 0, 120, 240 degrees).
pub fn finger_direction(i: usize) -> Vector3<f64> {
    let a = i as f64 * 2.0 * std::f64::consts::PI / 3.0;
    Vector3::new(a.cos(), a.sin(), 0.0)
}

/// Height of the pads' centre below the flange.
pub fn pad_centre_below_flange_m(g: &GripperConfig) -> f64 {
    (g.pad_top_below_flange_m + g.pad_bottom_below_flange_m) / 2.0
}

/// Stroke at which finger `i`'s pad face meets a boss of radius `boss_r` whose axis is offset by
/// `offset` (palm frame, xy) from the gripper's axis.
pub fn stroke_touching(g: &GripperConfig, i: usize, offset: Vector3<f64>, boss_r: f64) -> f64 {
    let u = finger_direction(i);
    let along = offset.dot(&u);
    let across = (offset - u * along).norm();
    let reach = (boss_r * boss_r - across * across).max(0.0).sqrt();
    (g.open_radius_m - (along + reach)).clamp(0.0, g.stroke_m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centred_boss_touches_at_the_same_stroke() {
        let g = GripperConfig::default();
        for i in 0..3 {
            let s = stroke_touching(&g, i, Vector3::zeros(), 0.025);
            assert!((s - 0.016).abs() < 1e-12, "{s}");
        }
        // Off-centre toward finger 0: finger 0 touches early.
        let s0 = stroke_touching(&g, 0, Vector3::new(0.005, 0.0, 0.0), 0.025);
        assert!((s0 - 0.011).abs() < 1e-12);
    }
}
