//! The rollout buffer: fixed shapes `[num_steps, num_envs, ...]`, stored flat in step-major
//! order on the CPU, as an actor fills it.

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
    /// Version of the policy that collected the rollout.
    pub policy_version: u64,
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
            policy_version: 0,
            pos: 0,
        }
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
