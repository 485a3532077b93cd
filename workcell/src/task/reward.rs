//! The stage 2 environment reward (thesis eqs. 3.7-3.9):
//!
//! r_env = w_xy(k) (e_xy[t-1] - e_xy[t]) + w_z(k) (e_z[t-1] - e_z[t]) + b(k)   (3.8)
//!         - w_c N_t                                                          (3.9)
//!         + one-off bonuses when the pallet is placed and when it is seated,
//!
//! with e_xy, e_z the planar and vertical errors of the flange against the current setpoint
//! (3.7). Both errors of a step are measured against the same setpoint, so a change of setpoint
//! (at the grip, or when the carry reaches the place in xy) pays no spurious jump.

use crate::config::RewardConfig;
use nalgebra::Vector3;

/// The reward of one step, split into its terms (logged separately, thesis 4.1.2).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RewardTerms {
    pub progress: f64,
    pub contact: f64,
    pub bonus: f64,
    pub total: f64,
}

/// Planar and vertical error of `p` against `setpoint` (eq. 3.7).
pub fn errors(p: &Vector3<f64>, setpoint: &Vector3<f64>) -> (f64, f64) {
    let d = p - setpoint;
    (d.xy().norm(), d.z.abs())
}

/// One step's reward. `stage` is k after the step; `placed_now` and `seated_now` are true on
/// the step where that happened.
pub fn env_reward(
    cfg: &RewardConfig,
    stage: u8,
    prev: &Vector3<f64>,
    now: &Vector3<f64>,
    setpoint: &Vector3<f64>,
    forbidden_force_n: f64,
    placed_now: bool,
    seated_now: bool,
) -> RewardTerms {
    let k = (stage as usize).min(2);
    let (exy0, ez0) = errors(prev, setpoint);
    let (exy1, ez1) = errors(now, setpoint);
    // The curriculum on w_z: its weight depends on whether the xy is reached.
    let w_z = if exy1 <= cfg.xy_near_m { cfg.w_z_near[k] } else { cfg.w_z_far[k] };
    let progress = cfg.w_xy[k] * (exy0 - exy1) + w_z * (ez0 - ez1) + cfg.bonus[k];
    let contact = -cfg.w_contact_per_n * forbidden_force_n;
    let bonus = if placed_now { cfg.placed_bonus } else { 0.0 } + if seated_now { cfg.seated_bonus } else { 0.0 };
    RewardTerms { progress, contact, bonus, total: progress + contact + bonus }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn progress_pays_for_getting_closer_and_contact_costs() {
        let cfg = RewardConfig::default();
        let sp = Vector3::new(0.0, 0.0, 0.0);
        let r = env_reward(&cfg, 0, &Vector3::new(0.1, 0.0, 0.5), &Vector3::new(0.05, 0.0, 0.5), &sp, 0.0, false, false);
        assert!((r.progress - cfg.w_xy[0] * 0.05).abs() < 1e-12);
        let away = env_reward(&cfg, 0, &Vector3::new(0.05, 0.0, 0.5), &Vector3::new(0.1, 0.0, 0.5), &sp, 100.0, false, false);
        assert!(away.progress < 0.0 && away.contact < 0.0);
        assert!((away.contact + cfg.w_contact_per_n * 100.0).abs() < 1e-12);
    }

    #[test]
    fn z_weight_rises_once_xy_is_reached() {
        let cfg = RewardConfig::default();
        let sp = Vector3::zeros();
        let far = env_reward(&cfg, 0, &Vector3::new(0.5, 0.0, 0.2), &Vector3::new(0.5, 0.0, 0.1), &sp, 0.0, false, false);
        let near = env_reward(&cfg, 0, &Vector3::new(0.0, 0.0, 0.2), &Vector3::new(0.0, 0.0, 0.1), &sp, 0.0, false, false);
        assert!(near.progress > far.progress);
    }
}
