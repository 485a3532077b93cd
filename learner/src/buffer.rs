//! The rollout buffer: fixed shapes `[num_steps, num_envs, ...]`, stored flat in step-major
//! order on the CPU, as an actor fills it.

/// One environment's side of a rollout, step by step, as an actor collects and streams it
/// (env-major, where the buffer is step-major). Every slice is `num_steps` long (times its
/// width).
#[derive(Debug, Clone, Copy)]
pub struct EnvSteps<'a> {
    /// shape: `[num_steps, obs_dim]`
    pub obs: &'a [f32],
    /// shape: `[num_steps, obs_dim]`
    pub next_obs: &'a [f32],
    /// shape: `[num_steps, act_dim]`
    pub actions: &'a [f32],
    pub log_probs: &'a [f32],
    pub values: &'a [f32],
    /// The reward PPO optimizes.
    pub rewards: &'a [f32],
    /// The environment's own.
    pub env_rewards: &'a [f32],
    pub terminated: &'a [bool],
    pub truncated: &'a [bool],
}

/// One rollout of `num_steps` steps of `num_envs` environments.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutBuffer {
    pub num_steps: usize,
    pub num_envs: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// The observation the policy acted on. shape: `[num_steps, num_envs, obs_dim]`
    pub obs: Vec<f32>,
    /// The observation the step led to; the real final one where an episode ended (auto-reset
    /// observations are never stored here). shape: `[num_steps, num_envs, obs_dim]`
    pub next_obs: Vec<f32>,
    /// As sampled, before clipping to the action space. shape: `[num_steps, num_envs, act_dim]`
    pub actions: Vec<f32>,
    /// log pi_old(a|s) of the behaviour policy. shape: `[num_steps, num_envs]`
    pub log_probs: Vec<f32>,
    /// V_old(s). shape: `[num_steps, num_envs]`
    pub values: Vec<f32>,
    /// The reward PPO optimizes: the environment's, or a relabeled one (AIRL).
    /// shape: `[num_steps, num_envs]`
    pub rewards: Vec<f32>,
    /// The environment's own reward, kept for diagnostics. shape: `[num_steps, num_envs]`
    pub env_rewards: Vec<f32>,
    /// shape: `[num_steps, num_envs]`
    pub terminated: Vec<bool>,
    /// shape: `[num_steps, num_envs]`
    pub truncated: Vec<bool>,
    /// The observation after the last step (what the next rollout starts from).
    /// shape: `[num_envs, obs_dim]`
    pub last_obs: Vec<f32>,
    /// Filled by GAE. shape: `[num_steps, num_envs]`
    pub advantages: Vec<f32>,
    /// Filled by GAE: `advantages + values`. shape: `[num_steps, num_envs]`
    pub returns: Vec<f32>,
    /// Steps added so far.
    pub pos: usize,
}

impl RolloutBuffer {
    pub fn new(num_steps: usize, num_envs: usize, obs_dim: usize, act_dim: usize) -> Self {
        let n = num_steps * num_envs;
        Self {
            num_steps,
            num_envs,
            obs_dim,
            act_dim,
            obs: vec![0.0; n * obs_dim],
            next_obs: vec![0.0; n * obs_dim],
            actions: vec![0.0; n * act_dim],
            log_probs: vec![0.0; n],
            values: vec![0.0; n],
            rewards: vec![0.0; n],
            env_rewards: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            last_obs: vec![0.0; num_envs * obs_dim],
            advantages: vec![0.0; n],
            returns: vec![0.0; n],
            pos: 0,
        }
    }

    /// The buffer of a rollout gathered per environment (one [`EnvSteps`] per env, in env
    /// order): the step-major transpose, full, with `last_obs` the final `next_obs` of each.
    /// Panics on steps of unequal length or the wrong widths, naming the env and the field.
    pub fn from_env_steps(envs: &[EnvSteps], obs_dim: usize, act_dim: usize) -> Self {
        assert!(!envs.is_empty(), "a rollout needs at least one env");
        let t = envs[0].log_probs.len();
        for (j, s) in envs.iter().enumerate() {
            let widths = [("obs", s.obs.len(), obs_dim), ("next_obs", s.next_obs.len(), obs_dim), ("actions", s.actions.len(), act_dim)];
            for (name, len, w) in widths {
                assert_eq!(len, t * w, "env {j}: {name} is {len} values, expected [num_steps={t}, {w}]");
            }
            let scalars = [("log_probs", s.log_probs.len()), ("values", s.values.len()), ("rewards", s.rewards.len()), ("env_rewards", s.env_rewards.len()), ("terminated", s.terminated.len()), ("truncated", s.truncated.len())];
            for (name, len) in scalars {
                assert_eq!(len, t, "env {j}: {name} is {len} steps, expected {t}");
            }
        }
        let (e, o, a) = (envs.len(), obs_dim, act_dim);
        let mut buf = Self::new(t, e, o, a);
        for (j, s) in envs.iter().enumerate() {
            for i in 0..t {
                let k = i * e + j;
                buf.obs[k * o..(k + 1) * o].copy_from_slice(&s.obs[i * o..(i + 1) * o]);
                buf.next_obs[k * o..(k + 1) * o].copy_from_slice(&s.next_obs[i * o..(i + 1) * o]);
                buf.actions[k * a..(k + 1) * a].copy_from_slice(&s.actions[i * a..(i + 1) * a]);
                buf.log_probs[k] = s.log_probs[i];
                buf.values[k] = s.values[i];
                buf.rewards[k] = s.rewards[i];
                buf.env_rewards[k] = s.env_rewards[i];
                buf.terminated[k] = s.terminated[i];
                buf.truncated[k] = s.truncated[i];
            }
            buf.last_obs[j * o..(j + 1) * o].copy_from_slice(&s.next_obs[(t - 1) * o..]);
        }
        buf.pos = t;
        buf
    }

    pub fn len(&self) -> usize {
        self.num_steps * self.num_envs
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn is_full(&self) -> bool {
        self.pos == self.num_steps
    }

    pub fn reset(&mut self) {
        self.pos = 0;
    }

    /// Stores one step of all envs. shapes as the fields, without the step axis.
    #[allow(clippy::too_many_arguments)]
    pub fn add(
        &mut self,
        obs: &[f32],
        actions: &[f32],
        log_probs: &[f32],
        values: &[f32],
        rewards: &[f32],
        next_obs: &[f32],
        terminated: &[bool],
        truncated: &[bool],
    ) {
        assert!(self.pos < self.num_steps, "rollout buffer is full ({} steps)", self.num_steps);
        let (e, o, a, t) = (self.num_envs, self.obs_dim, self.act_dim, self.pos);
        assert_eq!(obs.len(), e * o, "obs: expected [num_envs={e}, obs_dim={o}]");
        assert_eq!(next_obs.len(), e * o, "next_obs: expected [num_envs={e}, obs_dim={o}]");
        assert_eq!(actions.len(), e * a, "actions: expected [num_envs={e}, act_dim={a}]");
        self.obs[t * e * o..(t + 1) * e * o].copy_from_slice(obs);
        self.next_obs[t * e * o..(t + 1) * e * o].copy_from_slice(next_obs);
        self.actions[t * e * a..(t + 1) * e * a].copy_from_slice(actions);
        self.log_probs[t * e..(t + 1) * e].copy_from_slice(log_probs);
        self.values[t * e..(t + 1) * e].copy_from_slice(values);
        self.rewards[t * e..(t + 1) * e].copy_from_slice(rewards);
        self.env_rewards[t * e..(t + 1) * e].copy_from_slice(rewards);
        self.terminated[t * e..(t + 1) * e].copy_from_slice(terminated);
        self.truncated[t * e..(t + 1) * e].copy_from_slice(truncated);
        self.pos += 1;
    }

    /// Whether the episode ended (either way) at each step. shape: `[num_steps, num_envs]`
    pub fn dones(&self) -> Vec<bool> {
        self.terminated.iter().zip(&self.truncated).map(|(a, b)| *a || *b).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Env `j`'s step `i` holds `10 j + i` in every field, so a misplaced value shows where it
    /// came from.
    fn env(j: usize, t: usize, o: usize, a: usize) -> [Vec<f32>; 6] {
        let v = |w: usize| (0..t).flat_map(|i| vec![(10 * j + i) as f32; w]).collect::<Vec<f32>>();
        [v(o), v(o).iter().map(|x| x + 0.5).collect(), v(a), v(1), v(1), v(1).iter().map(|x| -x).collect()]
    }

    #[test]
    fn env_steps_are_transposed_to_the_buffer_add_builds() {
        let (t, e, o, a) = (3, 2, 4, 2);
        let data: Vec<[Vec<f32>; 6]> = (0..e).map(|j| env(j, t, o, a)).collect();
        let term: Vec<Vec<bool>> = (0..e).map(|j| (0..t).map(|i| i == 1 + j).collect()).collect();
        let trunc: Vec<Vec<bool>> = (0..e).map(|j| (0..t).map(|i| i == 2 && j == 0).collect()).collect();
        let steps: Vec<EnvSteps> = (0..e)
            .map(|j| {
                let d = &data[j];
                EnvSteps { obs: &d[0], next_obs: &d[1], actions: &d[2], log_probs: &d[3], values: &d[4], rewards: &d[5], env_rewards: &d[3], terminated: &term[j], truncated: &trunc[j] }
            })
            .collect();
        let got = RolloutBuffer::from_env_steps(&steps, o, a);

        let mut want = RolloutBuffer::new(t, e, o, a);
        for i in 0..t {
            let cat = |f: usize, w: usize| -> Vec<f32> { (0..e).flat_map(|j| data[j][f][i * w..(i + 1) * w].to_vec()).collect() };
            let flags = |fl: &[Vec<bool>]| -> Vec<bool> { (0..e).map(|j| fl[j][i]).collect() };
            want.add(&cat(0, o), &cat(2, a), &cat(3, 1), &cat(4, 1), &cat(5, 1), &cat(1, o), &flags(&term), &flags(&trunc));
        }
        // `add` keeps the optimized reward as the env's; here they differ on purpose.
        want.env_rewards = (0..t).flat_map(|i| (0..e).map(move |j| (10 * j + i) as f32)).collect();
        want.last_obs = (0..e).flat_map(|j| data[j][1][(t - 1) * o..].to_vec()).collect();
        assert_eq!(got, want);
        assert!(got.is_full());
    }

    #[test]
    #[should_panic(expected = "env 1: actions is 4 values, expected [num_steps=3, 2]")]
    fn env_steps_of_the_wrong_width_are_refused_by_name() {
        let d0 = env(0, 3, 4, 2);
        let d1 = env(1, 3, 4, 2);
        let f = vec![false; 3];
        let ok = EnvSteps { obs: &d0[0], next_obs: &d0[1], actions: &d0[2], log_probs: &d0[3], values: &d0[4], rewards: &d0[5], env_rewards: &d0[3], terminated: &f, truncated: &f };
        let bad = EnvSteps { actions: &d1[2][..4], ..ok };
        RolloutBuffer::from_env_steps(&[ok, bad], 4, 2);
    }
}

/// Stable-Baselines3's `explained_variance`: `1 - Var[y_true - y_pred] / Var[y_true]`
/// (population variances); NaN when `y_true` is constant.
pub fn explained_variance(y_pred: &[f32], y_true: &[f32]) -> f64 {
    let n = y_true.len() as f64;
    let var = |xs: &[f64]| {
        let m = xs.iter().sum::<f64>() / n;
        xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n
    };
    let t: Vec<f64> = y_true.iter().map(|&x| x as f64).collect();
    let diff: Vec<f64> = y_true.iter().zip(y_pred).map(|(t, p)| (*t - *p) as f64).collect();
    let var_y = var(&t);
    if var_y == 0.0 { f64::NAN } else { 1.0 - var(&diff) / var_y }
}
