//! Learning-rate schedules over training progress.

use serde::{Deserialize, Serialize};

/// A value as a function of the fraction of training done, `progress` in [0, 1].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Schedule {
    Constant(f64),
    /// From `start` at progress 0 to `end` at progress 1 (Stable-Baselines3's
    /// `linear_schedule`, CleanRL's `anneal_lr` with `end = 0`).
    Linear { start: f64, end: f64 },
}

impl Schedule {
    pub fn value(&self, progress: f64) -> f64 {
        let p = progress.clamp(0.0, 1.0);
        match *self {
            Schedule::Constant(v) => v,
            Schedule::Linear { start, end } => start + (end - start) * p,
        }
    }

    pub fn validate(&self, key: &str) -> Result<(), String> {
        let ok = |v: f64| v >= 0.0 && v.is_finite();
        match *self {
            Schedule::Constant(v) if !ok(v) || v == 0.0 => Err(format!("`{key}` must be positive, got {v}")),
            Schedule::Linear { start, end } if !ok(start) || !ok(end) || start == 0.0 => {
                Err(format!("`{key}` linear schedule needs start > 0 and end >= 0, got {start} -> {end}"))
            }
            _ => Ok(()),
        }
    }
}
