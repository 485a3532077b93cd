//! The policy's action space: every action entry lives in [-1, 1] (thesis eq. 3.5), and each
//! commanded axis of eq. 3.4 (x, y, z, phi) maps to and from that interval. One home for the map,
//! its inverse and the clip, which the workcell, the learner, the discriminator and the exported
//! graph all use.

/// The workcell's action (eq. 3.4): flange x, y, z, phi and the grip command.
pub const ACT_DIM: usize = 5;

/// Clips each entry to [-1, 1]. The policy's Gaussian is unbounded, the action space is not; the
/// unclipped draw is what a rollout stores (as Stable-Baselines3 does), the clipped one is what
/// the workcell applies and what the reward nets score.
pub fn clip(a: &[f32]) -> Vec<f32> {
    a.iter().map(|x| x.clamp(-1.0, 1.0)).collect()
}

/// [`clip`] of one value, in the workcell's f64 maths.
pub fn clip_unit(x: f64) -> f64 {
    x.clamp(-1.0, 1.0)
}

/// How one commanded axis maps to its normalised action value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AxisMap {
    /// Eq. 3.5: the interval [lo, hi] onto [-1, 1] (absolute commands).
    Range { lo: f64, hi: f64 },
    /// The interval origin +- bound onto [-1, 1] (commands relative to the last target or to a
    /// base plan; this project's delta and residual modes).
    Around { origin: f64, bound: f64 },
}

impl AxisMap {
    /// Eq. 3.5: the normalised value that commands `x`, not clipped (a value outside the map's
    /// interval gives one outside [-1, 1]).
    pub fn normalize(&self, x: f64) -> f64 {
        match *self {
            AxisMap::Range { lo, hi } => 2.0 * (x - lo) / (hi - lo) - 1.0,
            AxisMap::Around { origin, bound } => (x - origin) / bound,
        }
    }

    /// The inverse of eq. 3.5: the command of the normalised value `a` (clip `a` first to stay
    /// in the interval).
    pub fn denormalize(&self, a: f64) -> f64 {
        match *self {
            AxisMap::Range { lo, hi } => lo + (a + 1.0) / 2.0 * (hi - lo),
            AxisMap::Around { origin, bound } => origin + a * bound,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_range_map_sends_its_ends_to_minus_one_and_one_and_back() {
        let m = AxisMap::Range { lo: 0.6, hi: 2.1 };
        assert_eq!(m.normalize(0.6), -1.0);
        assert_eq!(m.normalize(2.1), 1.0);
        assert!((m.normalize(1.35)).abs() < 1e-12, "the middle maps to 0");
        for x in [0.6, 0.9, 1.35, 2.0, 2.1] {
            assert!((m.denormalize(m.normalize(x)) - x).abs() < 1e-12, "{x}");
        }
    }

    #[test]
    fn the_relative_map_is_centred_on_its_origin() {
        let m = AxisMap::Around { origin: 0.5, bound: 0.02 };
        assert_eq!(m.denormalize(0.0), 0.5);
        assert!((m.denormalize(1.0) - 0.52).abs() < 1e-12);
        assert!((m.normalize(0.48) + 1.0).abs() < 1e-9);
    }

    #[test]
    fn clip_bounds_every_entry_and_keeps_the_ones_inside() {
        assert_eq!(clip(&[-3.0, -1.0, 0.25, 1.0, 7.5]), vec![-1.0, -1.0, 0.25, 1.0, 1.0]);
        assert_eq!(clip_unit(-0.5), -0.5);
        assert_eq!(clip_unit(f64::INFINITY), 1.0);
    }
}
