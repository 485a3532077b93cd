//! The action filter (thesis ch. 3 (action filter)): smooths the policy's normalised command
//! before it reaches the Cartesian controller, so that a jittery policy does not become a
//! jerky arm.
//!
//! Per step and per dimension x, y, z, phi, in this order:
//! 1. a one-euro filter (Casiez, Roussel, Vogel, "1€ Filter: A Simple Speed-based Low-pass
//!    Filter for Noisy Input in Interactive Systems", CHI 2012): a low-pass whose cutoff rises
//!    with the signal's speed, so slow commands are smoothed hard and fast ones lag little;
//! 2. a deadband: a change of the command smaller than the deadband is ignored;
//! 3. a slew limit: the command moves at most `slew_max` per step;
//! 4. a clip to the workspace [-1, 1];
//! 5. in the grasp phases (the fingers closing on a pallet or opening from it), the commanded x
//!    and y hold at the flange's own position, and the filter's state is set to that command,
//!    so that it does not wind up while frozen nor jump when released (thesis ch. 3: "freeze xy
//!    mode ... for grasping phases"). The caller gives that command in the action's units.
//!
//! The grip command g passes through unchanged: its timing is the policy's decision.

use pnp_common::action::clip_unit;
use serde::{Deserialize, Serialize};

/// The filter's parameters (`motion.filter` of the workcell config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActionFilterConfig {
    /// Off by default so that existing runs and policies see the unfiltered action.
    pub enabled: bool,
    /// Ignores command changes below the policy's noise floor (x, y, z, phi; normalised units).
    pub deadband: [f64; 4],
    /// One-euro f_min (Hz): how hard a slow or still command is smoothed.
    pub min_cutoff_hz: f64,
    /// One-euro beta: how fast the cutoff opens with speed, trading jitter against lag.
    pub beta: f64,
    /// One-euro cutoff (Hz) of the speed estimate, so that the cutoff itself does not jitter.
    pub d_cutoff_hz: f64,
    /// Bounds the command's step-to-step jump, hence the controller's demanded acceleration.
    pub slew_max: [f64; 4],
    /// Keeps a pallet from being dragged sideways while the fingers close on it or open from it.
    pub freeze_xy_while_gripping: bool,
}

impl Default for ActionFilterConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            deadband: [0.002; 4],
            min_cutoff_hz: 1.0,
            beta: 0.5,
            d_cutoff_hz: 1.0,
            slew_max: [0.2; 4],
            freeze_xy_while_gripping: true,
        }
    }
}

/// Number of filtered dimensions: x, y, z, phi. Dimension 4 (g) passes through.
const N: usize = 4;

/// The action filter with its state; one per environment, reset with the episode.
#[derive(Debug, Clone)]
pub struct ActionFilter {
    cfg: ActionFilterConfig,
    /// Control period (s): the one-euro filter's sampling interval.
    dt_s: f64,
    /// One-euro state: the previous smoothed value x_hat.
    x_prev: [f64; N],
    /// One-euro state: the previous smoothed derivative dx_hat.
    dx_prev: [f64; N],
    /// The previous emitted command y (after deadband, slew limit, clip and freeze).
    y_prev: [f64; N],
    /// The last emitted action (all five values), `None` before the first call.
    last: Option<[f32; 5]>,
}

/// Smoothing factor of an exponential low-pass with cutoff `f_c` sampled every `dt`
/// (Casiez et al. 2012): alpha = 1 / (1 + tau / dt), tau = 1 / (2 pi f_c).
fn alpha(f_c: f64, dt: f64) -> f64 {
    let tau = 1.0 / (2.0 * std::f64::consts::PI * f_c);
    1.0 / (1.0 + tau / dt)
}

impl ActionFilter {
    pub fn new(cfg: ActionFilterConfig, dt_s: f64) -> Self {
        assert!(dt_s > 0.0 && dt_s.is_finite(), "action filter: control period must be positive, got {dt_s}");
        Self { cfg, dt_s, x_prev: [0.0; N], dx_prev: [0.0; N], y_prev: [0.0; N], last: None }
    }

    pub fn config(&self) -> &ActionFilterConfig {
        &self.cfg
    }

    /// Forgets the state: the next call passes its input through (clipped).
    pub fn reset(&mut self) {
        self.x_prev = [0.0; N];
        self.dx_prev = [0.0; N];
        self.y_prev = [0.0; N];
        self.last = None;
    }

    /// The last action `apply` returned while enabled; `None` after a reset or when disabled.
    pub fn last_filtered(&self) -> Option<[f32; 5]> {
        self.last
    }

    /// Filters one raw action [x, y, z, phi, g]. `hold_xy` is given in a grasp phase: the x and y
    /// (normalised, as the action) that keep the command at the flange's position.
    pub fn apply(&mut self, raw: &[f32; 5], hold_xy: Option<[f64; 2]>) -> [f32; 5] {
        if !self.cfg.enabled {
            // Disabled: the clipped raw action, no state (the env clips the same way anyway).
            return raw.map(|v| v.clamp(-1.0, 1.0));
        }
        let mut out = *raw;
        // The input is clipped first, as the unfiltered env would saturate it: an
        // out-of-range sample must not wind up the one-euro state beyond the workspace.
        let x: [f64; N] = std::array::from_fn(|i| clip_unit(raw[i] as f64));

        if self.last.is_none() {
            // First call after a reset: pass through and initialise the state.
            self.x_prev = x;
            self.dx_prev = [0.0; N];
            self.y_prev = x;
        } else {
            let dt = self.dt_s;
            let c = &self.cfg;
            for i in 0..N {
                // (a) One-euro filter (Casiez et al. 2012).
                let dx = (x[i] - self.x_prev[i]) / dt;
                let dx_hat = self.dx_prev[i] + alpha(c.d_cutoff_hz, dt) * (dx - self.dx_prev[i]);
                let f_c = c.min_cutoff_hz + c.beta * dx_hat.abs();
                let x_hat = self.x_prev[i] + alpha(f_c, dt) * (x[i] - self.x_prev[i]);
                self.x_prev[i] = x_hat;
                self.dx_prev[i] = dx_hat;

                // (b) Deadband: small changes of the command are ignored.
                let y_prev = self.y_prev[i];
                let mut y = if (x_hat - y_prev).abs() < c.deadband[i] { y_prev } else { x_hat };
                // (c) Slew limit on the change from the previous command.
                y = y_prev + (y - y_prev).clamp(-c.slew_max[i], c.slew_max[i]);
                // (d) Workspace clip.
                y = clip_unit(y);
                self.y_prev[i] = y;
            }
        }
        // (e) In a grasp phase x and y hold at the flange (thesis ch. 3 (action filter)); the
        // state follows, so the filter resumes from there.
        if let Some(h) = hold_xy.filter(|_| self.cfg.freeze_xy_while_gripping) {
            for i in 0..2 {
                let y = clip_unit(h[i]);
                (self.x_prev[i], self.dx_prev[i], self.y_prev[i]) = (y, 0.0, y);
            }
        }
        for i in 0..N {
            out[i] = self.y_prev[i] as f32;
        }
        // g (dim 4) passes through unchanged.
        self.last = Some(out);
        out
    }
}

/// Mean magnitude of the third finite difference of a flange path sampled every `dt_s`
/// (m/s^3): the jerk reported with and without the filter. Fewer than four positions have no
/// third difference and give 0.
pub fn jerk(positions: &[[f64; 3]], dt_s: f64) -> f64 {
    if positions.len() < 4 {
        return 0.0;
    }
    let dt3 = dt_s * dt_s * dt_s;
    let sum: f64 = positions
        .windows(4)
        .map(|w| {
            let j: [f64; 3] = std::array::from_fn(|k| (w[3][k] - 3.0 * w[2][k] + 3.0 * w[1][k] - w[0][k]) / dt3);
            (j[0] * j[0] + j[1] * j[1] + j[2] * j[2]).sqrt()
        })
        .sum();
    sum / (positions.len() - 3) as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const DT: f64 = 10.0 / 240.0;

    fn enabled() -> ActionFilterConfig {
        ActionFilterConfig { enabled: true, ..Default::default() }
    }

    fn variance_of_steps(v: &[f64]) -> f64 {
        let d: Vec<f64> = v.windows(2).map(|w| w[1] - w[0]).collect();
        let m = d.iter().sum::<f64>() / d.len() as f64;
        d.iter().map(|x| (x - m).powi(2)).sum::<f64>() / d.len() as f64
    }

    #[test]
    fn first_call_passes_clipped_raw() {
        let mut f = ActionFilter::new(enabled(), DT);
        assert_eq!(f.last_filtered(), None);
        let out = f.apply(&[0.3, -2.0, 1.5, -0.4, 0.7], None);
        assert_eq!(out, [0.3, -1.0, 1.0, -0.4, 0.7]);
        assert_eq!(f.last_filtered(), Some(out));
        f.reset();
        assert_eq!(f.last_filtered(), None);
        assert_eq!(f.apply(&[-0.5, 0.5, 0.0, 0.1, -1.0], None), [-0.5, 0.5, 0.0, 0.1, -1.0]);
    }

    #[test]
    fn deadband_holds() {
        // A large deadband and a fast filter, so that x_hat follows the input closely.
        let cfg = ActionFilterConfig { deadband: [0.05; 4], min_cutoff_hz: 50.0, ..enabled() };
        let mut f = ActionFilter::new(cfg, DT);
        let first = f.apply(&[0.1, 0.2, 0.3, 0.4, 0.0], None);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..200 {
            let a: [f32; 5] = std::array::from_fn(|i| first[i] + rng.random_range(-0.02f32..0.02));
            let out = f.apply(&a, None);
            assert_eq!(out[..4], first[..4], "a change within the deadband moved the command");
        }
        // A change larger than the deadband does move it.
        let out = f.apply(&[0.5, 0.2, 0.3, 0.4, 0.0], None);
        assert!(out[0] > first[0] + 0.05, "{out:?}");
    }

    #[test]
    fn slew_limit_never_exceeded() {
        let cfg = ActionFilterConfig { slew_max: [0.05, 0.1, 0.02, 0.2], beta: 50.0, min_cutoff_hz: 20.0, ..enabled() };
        let slew = cfg.slew_max;
        let mut f = ActionFilter::new(cfg, DT);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut prev = f.apply(&[0.0; 5], None);
        let mut saturated = [false; 4];
        for t in 0..2000 {
            // Random samples, with full-range steps every 50 steps.
            let a: [f32; 5] = if t % 50 < 5 {
                let s = if (t / 50) % 2 == 0 { 1.0 } else { -1.0 };
                [s, -s, s, -s, 1.0]
            } else {
                std::array::from_fn(|_| rng.random_range(-1.2f32..1.2))
            };
            let out = f.apply(&a, None);
            for i in 0..4 {
                let d = (out[i] as f64 - prev[i] as f64).abs();
                assert!(d <= slew[i] + 1e-6, "step {t} dim {i}: change {d} > {}", slew[i]);
                saturated[i] |= d > slew[i] - 1e-6;
                assert!((-1.0..=1.0).contains(&out[i]));
            }
            prev = out;
        }
        assert_eq!(saturated, [true; 4], "the steps should have driven every dimension into the limit");
    }

    #[test]
    fn xy_held_at_the_flange_in_a_grasp_phase_z_moves() {
        let mut f = ActionFilter::new(enabled(), DT);
        let start = f.apply(&[0.1, 0.2, 0.3, 0.4, 1.0], None);
        let hold = Some([0.15, 0.25]);
        for _ in 0..30 {
            let out = f.apply(&[0.9, -0.9, -0.5, 0.4, 1.0], hold);
            assert_eq!(out[..2], [0.15, 0.25]);
        }
        let out = f.last_filtered().unwrap();
        assert!(out[2] < start[2] - 0.3, "z should follow: {out:?}");
        // Unfrozen: x and y move on from the held command, within the slew limit (no jump from
        // state wound up while frozen).
        let out = f.apply(&[0.9, -0.9, -0.5, 0.4, -1.0], None);
        assert!(out[0] > 0.15 && out[1] < 0.25, "{out:?}");
        assert!((out[0] - 0.15) as f64 <= enabled().slew_max[0] + 1e-6 && (0.25 - out[1]) as f64 <= enabled().slew_max[1] + 1e-6, "{out:?}");
        // Without the freeze, xy move in a grasp phase.
        let mut f = ActionFilter::new(ActionFilterConfig { freeze_xy_while_gripping: false, ..enabled() }, DT);
        f.apply(&[0.1, 0.2, 0.3, 0.4, 1.0], hold);
        let out = f.apply(&[0.9, -0.9, -0.5, 0.4, 1.0], hold);
        assert!(out[0] > 0.1 && out[1] < 0.2);
    }

    #[test]
    fn grip_passes_through() {
        let mut f = ActionFilter::new(enabled(), DT);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for t in 0..100 {
            let g = rng.random_range(-1.0f32..1.0);
            let out = f.apply(&[0.0, 0.0, 0.0, 0.0, g], (t % 7 == 0).then_some([0.0, 0.0]));
            assert_eq!(out[4].to_bits(), g.to_bits());
        }
    }

    #[test]
    fn disabled_is_clipped_passthrough() {
        let mut f = ActionFilter::new(ActionFilterConfig::default(), DT);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for _ in 0..100 {
            let a: [f32; 5] = std::array::from_fn(|_| rng.random_range(-3.0f32..3.0));
            let out = f.apply(&a, Some([0.0, 0.0]));
            for i in 0..5 {
                assert_eq!(out[i].to_bits(), a[i].clamp(-1.0, 1.0).to_bits());
            }
        }
        assert_eq!(f.last_filtered(), None);
    }

    #[test]
    fn constant_input_converges() {
        let target = [0.7f32, -0.3, 0.1, -0.9, 1.0];
        for deadband in [0.0, 0.002] {
            let cfg = ActionFilterConfig { deadband: [deadband; 4], ..enabled() };
            let mut f = ActionFilter::new(cfg, DT);
            f.apply(&[-0.7, 0.6, -0.8, 0.9, -1.0], None);
            let mut out = [0.0; 5];
            for _ in 0..400 {
                out = f.apply(&target, None);
            }
            for i in 0..4 {
                let e = (out[i] - target[i]).abs() as f64;
                assert!(e <= deadband + 1e-5, "deadband {deadband} dim {i}: {} vs {}", out[i], target[i]);
            }
        }
    }

    #[test]
    fn attenuates_high_frequency_noise() {
        let cfg = ActionFilterConfig { deadband: [0.0; 4], ..enabled() };
        let mut f = ActionFilter::new(cfg, DT);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (mut raw, mut filt) = (vec![], vec![]);
        for _ in 0..1000 {
            let x = 0.2 + rng.random_range(-0.1f32..0.1);
            raw.push(x as f64);
            filt.push(f.apply(&[x, 0.0, 0.0, 0.0, 0.0], None)[0] as f64);
        }
        let (vr, vf) = (variance_of_steps(&raw), variance_of_steps(&filt));
        assert!(vf < 0.25 * vr, "filtered step variance {vf} vs raw {vr}");
    }

    #[test]
    fn jerk_of_straight_and_zigzag() {
        let v = [0.3, -0.2, 0.1];
        let straight: Vec<[f64; 3]> = (0..50).map(|t| v.map(|c| c * t as f64 * DT)).collect();
        assert!(jerk(&straight, DT) < 1e-6, "{}", jerk(&straight, DT));
        let zigzag: Vec<[f64; 3]> = (0..50).map(|t| [t as f64 * 0.01, if t % 2 == 0 { 0.01 } else { -0.01 }, 0.0]).collect();
        // Third difference of +-0.01 alternation is 0.08 m per dt^3.
        let j = jerk(&zigzag, DT);
        assert!((j - 0.08 / DT.powi(3)).abs() < 1e-6 * j, "{j}");
        assert!(j > 1e3);
        assert_eq!(jerk(&straight[..3], DT), 0.0);
    }

    /// The filter in the environment: a jumpy action sequence, the commanded normalised x
    /// never moves more than `slew_max` per step.
    #[test]
    fn env_command_respects_slew_limit() {
        let mut cfg = crate::WorkcellConfig::scenario("smooth").unwrap();
        cfg.motion.filter = ActionFilterConfig { slew_max: [0.05; 4], ..enabled() };
        let slew = cfg.motion.filter.slew_max[0];
        let mut env = crate::task::PnpEnv::new(cfg).unwrap();
        env.reset(11, Default::default()).unwrap();
        assert_eq!(env.filter().last_filtered(), None);
        let mut obs = vec![0.0f32; env.obs_dim()];
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut prev: Option<[f32; 5]> = None;
        let mut moved = 0.0f64;
        for t in 0..40 {
            let s = if t % 6 < 3 { 0.9 } else { -0.9 };
            let a = [s + rng.random_range(-0.1f32..0.1), -s, 0.5, 0.0, -1.0];
            env.step(&a, &mut obs).unwrap();
            let cmd = env.filter().last_filtered().expect("enabled filter records its output");
            if let Some(p) = prev {
                let d = (cmd[0] as f64 - p[0] as f64).abs();
                assert!(d <= slew + 1e-6, "step {t}: x moved {d}");
                moved += d;
            }
            prev = Some(cmd);
        }
        assert!(moved > 0.5, "the command should have moved: {moved}");
    }
}
