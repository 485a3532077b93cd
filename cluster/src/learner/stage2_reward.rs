//! Stage 2's reward (thesis eq. 3.6), as pure functions of one step's terms:
//!
//! r = clip(w_env r_env + w_k (g_k - mu_k) - w_safety [a safety violation starts]),
//!
//! with g_k the learned reward (eq. 2.23) of the stage k the step is in (pick while k = 0,
//! place once gripped), and the reward-scale calibration that sets w_k and mu_k from the scales
//! measured on stage 2's first rollout (`stage2.airl_share`).
//!
//! Why a calibration: g's scale is whatever the discriminator made it (a log-density ratio,
//! several units per step once it learns), so a fixed w_airl is a different trade-off in every
//! run. Measured, the AIRL term's per-step spread is a set share of the environment term's,
//! and centring g keeps it from paying or charging for time (episodes end on success).

use serde::{Deserialize, Serialize};

use pnp_common::runspec::Stage2;

/// The weights one step's reward is mixed with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Weights {
    pub w_env: f64,
    pub w_pick: f64,
    pub w_place: f64,
    /// Subtracted from g_pick and g_place before weighting (0 without calibration).
    pub mu_pick: f64,
    pub mu_place: f64,
    pub w_safety: f64,
    pub clip: Option<f64>,
}

impl Weights {
    /// The spec's weights, or with a calibration its AIRL weights and centres.
    pub fn new(spec: &Stage2, calibration: Option<&Calibration>) -> Self {
        let (w_pick, w_place, mu_pick, mu_place) = match calibration {
            Some(c) => (c.pick.weight, c.place.weight, c.pick.mean, c.place.mean),
            None => (spec.w_airl_pick, spec.w_airl_place, 0.0, 0.0),
        };
        Self { w_env: spec.w_env, w_pick, w_place, mu_pick, mu_place, w_safety: spec.w_safety, clip: spec.reward_clip }
    }

    /// Eq. 3.6 for one step: `r_env` the environment's reward (eqs. 3.7-3.9), `stage` the step's
    /// stage flag k, `g_pick` and `g_place` both nets' g of the step, `violated` whether a
    /// safety violation starts on it.
    pub fn reward(&self, r_env: f32, stage: u8, g_pick: f32, g_place: f32, violated: bool) -> f32 {
        let airl = if stage == 0 { self.w_pick * (g_pick as f64 - self.mu_pick) } else { self.w_place * (g_place as f64 - self.mu_place) };
        let r = self.w_env * r_env as f64 + airl - if violated { self.w_safety } else { 0.0 };
        match self.clip {
            Some(m) => r.clamp(-m, m) as f32,
            None => r as f32,
        }
    }
}

/// One reward term's scale on the calibration rollout.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TermScale {
    /// Steps the term was measured on.
    pub steps: usize,
    pub mean: f64,
    /// Population standard deviation per step.
    pub std: f64,
    /// The weight it gets.
    pub weight: f64,
}

/// What the calibration measured and set; stored as `stage2/calibration.json`, so that a
/// resumed stage 2 uses the same weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// The AIRL term's per-step standard deviation as a share of the environment term's.
    pub airl_share: f64,
    /// w_env r_env over every step (its weight is the spec's w_env).
    pub env: TermScale,
    /// g_pick over the steps with k = 0, g_place over those with k >= 1.
    pub pick: TermScale,
    pub place: TermScale,
}

fn scale(values: &[f64]) -> (usize, f64, f64) {
    let n = values.len();
    if n == 0 {
        return (0, 0.0, 0.0);
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n as f64;
    (n, mean, var.sqrt())
}

/// Below this spread a term is taken as constant: it gets weight 0 (nothing to scale).
const MIN_STD: f64 = 1e-9;

/// Measures each term on the rollout's steps `(r_env, stage, g_pick, g_place)` and sets w_k so
/// that w_k std(g_k) = `airl_share` std(w_env r_env).
pub fn calibrate(airl_share: f64, w_env: f64, steps: impl IntoIterator<Item = (f32, u8, f32, f32)>) -> Calibration {
    let (mut env, mut pick, mut place) = (Vec::new(), Vec::new(), Vec::new());
    for (r, stage, gp, gl) in steps {
        env.push(w_env * r as f64);
        if stage == 0 {
            pick.push(gp as f64);
        } else {
            place.push(gl as f64);
        }
    }
    let (n, mean, std) = scale(&env);
    let env = TermScale { steps: n, mean, std, weight: w_env };
    let term = |v: &[f64]| {
        let (steps, mean, std) = scale(v);
        let weight = if std > MIN_STD { airl_share * env.std / std } else { 0.0 };
        TermScale { steps, mean, std, weight }
    };
    Calibration { airl_share, env, pick: term(&pick), place: term(&place) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_calibrated_airl_term_has_the_asked_share_of_the_env_terms_spread() {
        // r_env alternates 0 and 2 (std 1); g_pick has std 4 around 10, g_place std 0.5 around -3.
        let steps: Vec<(f32, u8, f32, f32)> = (0..400)
            .map(|i| {
                let s = if i % 2 == 0 { 1.0 } else { -1.0 };
                let stage = if i < 200 { 0 } else { 1 };
                (1.0 + s, stage, 10.0 + 4.0 * s, -3.0 + 0.5 * s)
            })
            .collect();
        let c = calibrate(0.25, 1.0, steps.iter().copied());
        assert_eq!((c.env.steps, c.pick.steps, c.place.steps), (400, 200, 200));
        assert!((c.env.std - 1.0).abs() < 1e-12 && (c.pick.mean - 10.0).abs() < 1e-9 && (c.place.mean + 3.0).abs() < 1e-9, "{c:?}");
        let w = Weights::new(&Stage2 { reward_clip: None, ..Stage2::default() }, Some(&c));
        // The weighted, centred AIRL term of each stage: std 0.25, mean 0.
        for (range, g) in [(0..200, 2usize), (200..400, 3)] {
            let airl: Vec<f64> = steps[range].iter().map(|&(_, k, gp, gl)| w.reward(0.0, k, gp, gl, false) as f64).collect();
            let (_, mean, std) = scale(&airl);
            assert!(mean.abs() < 1e-6 && (std - 0.25).abs() < 1e-6, "term {g}: mean {mean} std {std}");
        }
        // A constant term cannot be scaled: it gets no weight.
        let flat = calibrate(0.25, 1.0, [(1.0, 0, 5.0, 0.0), (0.0, 0, 5.0, 0.0)]);
        assert_eq!((flat.pick.weight, flat.place.steps, flat.place.weight), (0.0, 0, 0.0));
    }

    #[test]
    fn without_calibration_the_spec_weights_mix_as_eq_3_6() {
        let spec = Stage2 { w_env: 2.0, w_airl_pick: 0.5, w_airl_place: 0.25, reward_clip: Some(3.0), w_safety: 1.0, ..Stage2::default() };
        let w = Weights::new(&spec, None);
        assert_eq!(w.reward(1.0, 0, 2.0, 100.0, false), 3.0);
        assert_eq!(w.reward(0.5, 1, 100.0, -4.0, true), -1.0);
        assert_eq!(w.reward(10.0, 2, 0.0, 0.0, false), 3.0, "clipped");
    }
}
