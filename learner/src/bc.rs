//! Behaviour cloning: the warm start of every learned policy (the `bc` phase).
//!
//! The policy's mean mu(s) is regressed on the demonstrators' actions by mean squared error, pick
//! and place demonstrations together, so one policy does the whole task. The demonstrations are
//! noisy in every action dimension (`pnp_workcell::demos::DemoNoise`), and the noise has zero mean,
//! so the regression recovers the expert's action while the data covers the states around its
//! path. Then `log_std` is set per action dimension: given, or the log of the clone's residual
//! standard deviation (what the clone cannot explain is what PPO should explore). The value net
//! is left for the value warm-up of the next PPO phase ([`crate::Ppo::freeze_policy`]).

use pnp_common::dataset::{DemoDataset, DemoPhase};
use tch::{Kind, Tensor};

use pnp_common::optim::Adam;
use crate::Ppo;

/// What one cloning run does (the run spec's `[bc]` section).
#[derive(Debug, Clone, PartialEq)]
pub struct BcConfig {
    pub gradient_steps: usize,
    pub batch_size: usize,
    /// Adam's step size, decayed linearly to a tenth over the steps.
    pub learning_rate: f64,
    /// Per action dimension; empty: from the residuals, clamped to [-5, 0].
    pub log_std_init: Vec<f64>,
    pub validation_fraction: f64,
}

impl Default for BcConfig {
    fn default() -> Self {
        Self { gradient_steps: 20_000, batch_size: 256, learning_rate: 1e-3, log_std_init: Vec::new(), validation_fraction: 0.05 }
    }
}

/// State-action pairs, row-major.
#[derive(Debug, Clone, Default)]
pub struct BcData {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub obs: Vec<f32>,
    pub acts: Vec<f32>,
}

impl BcData {
    pub fn len(&self) -> usize {
        self.acts.len() / self.act_dim.max(1)
    }
    pub fn is_empty(&self) -> bool {
        self.acts.is_empty()
    }

    /// Adds every transition of `data`. A pick demonstration ends with the expert holding
    /// still once its phase is over (the recorder repeats one action to the horizon); that
    /// tail is not pick behaviour, and it would contradict the place demonstrations, which
    /// carry on from there, so it is left out: the trailing run of identical actions.
    pub fn add(&mut self, data: &DemoDataset) {
        let (od, ad, t) = (data.obs_dim(), data.act_dim(), data.horizon());
        if self.obs_dim == 0 {
            self.obs_dim = od;
            self.act_dim = ad;
        }
        assert_eq!((od, ad), (self.obs_dim, self.act_dim), "datasets of one layout and action size");
        for ep in data.episodes() {
            let keep = match data.meta().phase {
                DemoPhase::Pick => active_steps(ep.acts, ad),
                DemoPhase::Place => t,
            };
            self.obs.extend_from_slice(&ep.obs[..keep * od]);
            self.acts.extend_from_slice(&ep.acts[..keep * ad]);
        }
    }
}

impl BcData {
    /// Adds labelled states (DAgger's: states the learner visited, the expert's actions there).
    pub fn add_rows(&mut self, obs: &[f32], acts: &[f32]) {
        assert_eq!(obs.len() / self.obs_dim.max(1), acts.len() / self.act_dim.max(1), "one action per observation");
        self.obs.extend_from_slice(obs);
        self.acts.extend_from_slice(acts);
    }
}

/// The number of steps before the trailing run of identical actions (the hold), keeping the
/// run's first step (the last real action).
pub fn active_steps(acts: &[f32], ad: usize) -> usize {
    let t = acts.len() / ad;
    let mut k = t;
    while k > 1 && acts[(k - 2) * ad..(k - 1) * ad] == acts[(k - 1) * ad..k * ad] {
        k -= 1;
    }
    k
}

/// What cloning measured.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct BcStats {
    pub transitions: usize,
    pub train_mse: f64,
    /// Per action dimension, on the held-out transitions (the training ones when none is held out).
    pub validation_mse: Vec<f64>,
    pub log_std: Vec<f64>,
}

/// Clones `data` into `ppo`'s policy. `seed` orders the minibatches and the hold-out split.
pub fn clone_policy(ppo: &mut Ppo, data: &BcData, cfg: &BcConfig, seed: u64) -> anyhow::Result<BcStats> {
    anyhow::ensure!(!data.is_empty(), "behaviour cloning: no demonstrations");
    anyhow::ensure!(data.obs_dim == ppo.obs_dim() && data.act_dim == ppo.act_dim(), "behaviour cloning: data of {} x {}, policy of {} x {}", data.obs_dim, data.act_dim, ppo.obs_dim(), ppo.act_dim());
    let n = data.len();
    let dev = ppo.device;
    let obs = Tensor::from_slice(&data.obs).view([n as i64, data.obs_dim as i64]).to_device(dev);
    // The env clips actions to [-1, 1]; the target is what the cell received.
    let acts = Tensor::from_slice(&data.acts).view([n as i64, data.act_dim as i64]).clamp(-1.0, 1.0).to_device(dev);
    let mut rng = pnp_common::rng::LearnerRng::seed_from_u64(seed ^ 0xBC0B_C0BC);
    let perm = rng.permutation(n);
    let n_val = ((n as f64) * cfg.validation_fraction).round() as usize;
    let (val_idx, train_idx) = perm.split_at(n_val.min(n.saturating_sub(1)));
    let train_idx = train_idx.to_vec();
    let mut adam = Adam::new(&ppo.vs, 0.9, 0.999, 1e-8);
    let mut order: Vec<i64> = Vec::new();
    let mut last_loss = f64::NAN;
    for step in 0..cfg.gradient_steps {
        if order.len() < cfg.batch_size {
            // A fresh pass over the training transitions in a new order.
            order = rng.permutation(train_idx.len()).into_iter().map(|i| train_idx[i as usize]).collect();
        }
        let batch: Vec<i64> = order.split_off(order.len() - cfg.batch_size.min(order.len()));
        let idx = Tensor::from_slice(&batch).to_device(dev);
        let mean = ppo.policy.mean(&obs.index_select(0, &idx));
        let loss = (mean - acts.index_select(0, &idx)).square().mean(Kind::Float);
        adam.zero_grad();
        loss.backward();
        let progress = step as f64 / cfg.gradient_steps as f64;
        adam.step(cfg.learning_rate * (1.0 - 0.9 * progress));
        if step + 1 == cfg.gradient_steps {
            last_loss = loss.double_value(&[]);
        }
    }
    let eval_idx: Vec<i64> = if val_idx.is_empty() { train_idx.clone() } else { val_idx.to_vec() };
    let per_dim = tch::no_grad(|| {
        let idx = Tensor::from_slice(&eval_idx).to_device(dev);
        let err = ppo.policy.mean(&obs.index_select(0, &idx)) - acts.index_select(0, &idx);
        Vec::<f64>::try_from(err.square().mean_dim(0, false, Kind::Double).to_device(tch::Device::Cpu)).expect("per-dimension mse")
    });
    let log_std: Vec<f64> = if cfg.log_std_init.is_empty() {
        per_dim.iter().map(|m| (0.5 * m.max(1e-12).ln()).clamp(-5.0, 0.0)).collect()
    } else {
        anyhow::ensure!(cfg.log_std_init.len() == data.act_dim, "bc.log_std_init has {} values, the action has {}", cfg.log_std_init.len(), data.act_dim);
        cfg.log_std_init.clone()
    };
    tch::no_grad(|| {
        let v: Vec<f32> = log_std.iter().map(|x| *x as f32).collect();
        ppo.policy.log_std.copy_(&Tensor::from_slice(&v).to_device(dev));
    });
    Ok(BcStats { transitions: n, train_mse: last_loss, validation_mse: per_dim, log_std })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_hold_tail_is_dropped_and_the_last_real_action_kept() {
        let a = [0.1, 0.2, 0.3, 0.5, 0.5, 0.5];
        assert_eq!(active_steps(&a, 1), 4);
        assert_eq!(active_steps(&[0.1, 0.2], 1), 2);
        assert_eq!(active_steps(&[0.5, 0.5, 0.5], 1), 1);
    }
}
