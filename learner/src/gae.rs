//! Generalized advantage estimation, GAE(gamma, lambda), over a rollout of shape
//! `[num_steps, num_envs]`.
//!
//! delta_t = r_t + gamma * V(s_{t+1}) - V(s_t), A_t = delta_t + gamma * lambda * A_{t+1}, with the
//! recursion cut at every episode end. What V(s_{t+1}) is depends on how step t ended:
//! - the episode went on: the value of the next stored observation (or `last_values` after the
//!   final step);
//! - **terminated** (a real end): 0, nothing more is collected;
//! - **truncated** (a time limit): V of the step's real final observation, `truncation_values`.
//!   Stable-Baselines3 gets the same by adding gamma * V(final obs) to the reward.

/// Advantages and returns (`returns = advantages + values`, the value targets).
/// shapes: every slice is `[num_steps * num_envs]` in step-major order; `last_values [num_envs]`
/// is V of the observation after the last step; `truncation_values[t]` is read only where
/// `truncated[t]`.
#[allow(clippy::too_many_arguments)]
pub fn compute_gae(
    num_envs: usize,
    rewards: &[f32],
    values: &[f32],
    terminated: &[bool],
    truncated: &[bool],
    truncation_values: &[f32],
    last_values: &[f32],
    gamma: f32,
    gae_lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let n = rewards.len();
    assert!(num_envs > 0 && n.is_multiple_of(num_envs), "compute_gae: {n} rewards do not fill whole steps of {num_envs} envs");
    for (name, len) in [("values", values.len()), ("terminated", terminated.len()), ("truncated", truncated.len()), ("truncation_values", truncation_values.len())] {
        assert_eq!(len, n, "compute_gae: `{name}` has {len} entries, rewards have {n}");
    }
    assert_eq!(last_values.len(), num_envs, "compute_gae: `last_values` must have one entry per env");
    let num_steps = n / num_envs;
    let mut advantages = vec![0f32; n];
    for (env, &last_value) in last_values.iter().enumerate() {
        let mut last_gae_lam = 0f32;
        for t in (0..num_steps).rev() {
            let i = t * num_envs + env;
            let next_values = if t + 1 == num_steps { last_value } else { values[i + num_envs] };
            let next_value = if terminated[i] {
                0.0
            } else if truncated[i] {
                truncation_values[i]
            } else {
                next_values
            };
            let next_non_terminal = if terminated[i] || truncated[i] { 0.0 } else { 1.0 };
            let delta = rewards[i] + gamma * next_value - values[i];
            last_gae_lam = delta + gamma * gae_lambda * next_non_terminal * last_gae_lam;
            advantages[i] = last_gae_lam;
        }
    }
    let returns = advantages.iter().zip(values).map(|(a, v)| a + v).collect();
    (advantages, returns)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn terminated_does_not_bootstrap_truncated_does() {
        // One env, two steps; step 0 ends the episode.
        let r = [1.0, 1.0];
        let v = [0.5, 0.5];
        let (a_term, _) = compute_gae(1, &r, &v, &[true, false], &[false, false], &[9.0, 0.0], &[0.0], 0.9, 0.95);
        let (a_trunc, _) = compute_gae(1, &r, &v, &[false, false], &[true, false], &[2.0, 0.0], &[0.0], 0.9, 0.95);
        assert!((a_term[0] - 0.5).abs() < 1e-6);
        assert!((a_trunc[0] - (1.0 + 0.9 * 2.0 - 0.5)).abs() < 1e-6);
    }
}
