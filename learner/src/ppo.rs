//! PPO (thesis eqs. 2.4-2.5) on libtorch: the agent (policy, value net, optimizer, counters,
//! random numbers, normalizers) and its update, written to read like CleanRL's
//! `ppo_continuous_action.py` and to compute what Stable-Baselines3's `PPO.train` computes.

use std::time::Instant;

use serde::{Deserialize, Serialize};
use tch::{nn, Device, Kind, Tensor};

use crate::buffer::{explained_variance, RolloutBuffer};
use crate::config::PpoConfig;
use crate::gae::compute_gae;
use crate::normalize::{ObsNormalizer, RewardNormalizer};
use pnp_common::nets::flat;
use pnp_common::optim::Adam;
use pnp_common::rng::LearnerRng;
use pnp_common::nets::{ActorCriticArch, GaussianPolicy, InitRng, ValueNet};

/// One minibatch as tensors. shapes: `obs [B, obs_dim]`, `actions [B, act_dim]`, the rest `[B]`.
pub struct Minibatch {
    pub obs: Tensor,
    pub actions: Tensor,
    pub old_log_prob: Tensor,
    pub advantages: Tensor,
    pub returns: Tensor,
    pub old_values: Tensor,
}

/// The loss terms of one minibatch (scalars). `loss` carries the gradient; the others are for
/// diagnostics (and parity checks).
pub struct LossTerms {
    /// policy_loss + ent_coef * entropy_loss + vf_coef * value_loss
    pub loss: Tensor,
    /// -E[min(r A, clip(r, 1 - eps, 1 + eps) A)] (eq. 2.5, negated to minimize).
    pub policy_loss: Tensor,
    /// E[(R - V)^2], with V clipped around V_old when `clip_coef_vf` is set.
    pub value_loss: Tensor,
    /// -E[entropy].
    pub entropy_loss: Tensor,
    /// E[(r - 1) - log r], the low-variance KL estimator (no gradient).
    pub approx_kl: Tensor,
    /// Fraction of samples with |r - 1| > eps (no gradient).
    pub clip_fraction: Tensor,
}

/// The policy half of the PPO losses (it depends on the policy's parameters only):
/// `(policy_loss, entropy_loss, approx_kl, clip_fraction)`.
pub fn policy_terms(policy: &GaussianPolicy, mb: &Minibatch, cfg: &PpoConfig) -> (Tensor, Tensor, Tensor, Tensor) {
    let (policy_loss, entropy_loss, log_ratio, ratio) = policy_losses(policy, mb, cfg, None);
    let (approx_kl, clip_fraction) = kl_and_clip_fraction(&log_ratio, &ratio, cfg.clip_coef);
    (policy_loss, entropy_loss, approx_kl, clip_fraction)
}

/// Advantages normalized per minibatch (mean 0, unbiased std 1, as `policy_terms` does it),
/// for all the minibatches of one epoch at once: `advantages` holds the epoch's rows in
/// minibatch order, each minibatch `mb_size` long. `None` where that does not apply (no
/// normalization, minibatches of one sample or of unequal size).
fn normalized_advantages(advantages: &Tensor, mb_size: usize, cfg: &PpoConfig) -> Option<Tensor> {
    let n = advantages.size()[0] as usize;
    if !cfg.norm_adv || mb_size <= 1 || n % mb_size != 0 {
        return None;
    }
    let a = advantages.view([(n / mb_size) as i64, mb_size as i64]);
    let mean = a.mean_dim(1, true, Kind::Float);
    let std = a.std_dim(1, true, true);
    Some(((&a - mean) / (std + 1e-8)).view([-1]))
}

/// `(policy_loss, entropy_loss, log_ratio, ratio)` of one minibatch; `advantages` already
/// normalized (from [`normalized_advantages`]) or `None` to normalize `mb.advantages` here.
fn policy_losses(policy: &GaussianPolicy, mb: &Minibatch, cfg: &PpoConfig, advantages: Option<Tensor>) -> (Tensor, Tensor, Tensor, Tensor) {
    let (new_log_prob, entropy) = policy.evaluate_actions(&mb.obs, &mb.actions);

    let advantages = advantages.unwrap_or_else(|| {
        let a = mb.advantages.shallow_clone();
        if cfg.norm_adv && a.size()[0] > 1 {
            // Unbiased std, as torch's `std()` (and Stable-Baselines3) uses.
            (&a - a.mean(Kind::Float)) / (a.std(true) + 1e-8)
        } else {
            a
        }
    });

    // r_t(theta) = pi_theta(a|s) / pi_theta_old(a|s) (eq. 2.4)
    let log_ratio = &new_log_prob - &mb.old_log_prob;
    let ratio = log_ratio.exp();

    // Clipped surrogate (eq. 2.5)
    let pg_loss1 = &advantages * &ratio;
    let pg_loss2 = &advantages * ratio.clamp(1.0 - cfg.clip_coef, 1.0 + cfg.clip_coef);
    let policy_loss = -pg_loss1.min_other(&pg_loss2).mean(Kind::Float);
    let entropy_loss = -entropy.mean(Kind::Float);
    (policy_loss, entropy_loss, log_ratio, ratio)
}

/// `(approx_kl, clip_fraction)`: the means of `(r - 1) - log r` and of `|r - 1| > clip_coef`
/// over the last dimension (no gradient).
fn kl_and_clip_fraction(log_ratio: &Tensor, ratio: &Tensor, clip_coef: f64) -> (Tensor, Tensor) {
    let mean = |t: Tensor| if t.dim() == 1 { t.mean(Kind::Float) } else { t.mean_dim(-1, false, Kind::Float) };
    tch::no_grad(|| {
        let approx_kl = mean((ratio - 1.0) - log_ratio);
        let clip_fraction = mean((ratio - 1.0).abs().gt(clip_coef).to_kind(Kind::Float));
        (approx_kl, clip_fraction)
    })
}

/// The value half: E[(R - V)^2], V clipped around V_old when `clip_coef_vf` is set.
pub fn value_loss(value: &ValueNet, mb: &Minibatch, cfg: &PpoConfig) -> Tensor {
    let new_values = value.forward(&mb.obs);
    let values_pred = match cfg.clip_coef_vf {
        None => new_values,
        Some(c) => &mb.old_values + (&new_values - &mb.old_values).clamp(-c, c),
    };
    (&mb.returns - &values_pred).square().mean(Kind::Float)
}

/// The PPO losses of one minibatch, as Stable-Baselines3's `PPO.train` computes them.
pub fn ppo_losses(policy: &GaussianPolicy, value: &ValueNet, mb: &Minibatch, cfg: &PpoConfig) -> LossTerms {
    let (policy_loss, entropy_loss, approx_kl, clip_fraction) = policy_terms(policy, mb, cfg);
    let value_loss = value_loss(value, mb, cfg);
    let loss = &policy_loss + cfg.ent_coef * &entropy_loss + cfg.vf_coef * &value_loss;
    LossTerms { loss, policy_loss, value_loss, entropy_loss, approx_kl, clip_fraction }
}

/// What one minibatch leaves for the update's diagnostics (detached, on the device).
struct LoggedTerms {
    epoch: usize,
    policy_loss: Tensor,
    value_loss: Tensor,
    entropy_loss: Tensor,
    log_ratio: Tensor,
    ratio: Tensor,
}

impl LoggedTerms {
    fn new(epoch: usize, policy_loss: &Tensor, value_loss: &Tensor, entropy_loss: &Tensor, log_ratio: &Tensor, ratio: &Tensor) -> Self {
        Self {
            epoch,
            policy_loss: policy_loss.detach(),
            value_loss: value_loss.detach(),
            entropy_loss: entropy_loss.detach(),
            log_ratio: log_ratio.detach(),
            ratio: ratio.detach(),
        }
    }

    /// Stable-Baselines3's aggregation, so that the figures compare with its (and the thesis's)
    /// logs: `[policy_loss, value_loss, entropy, approx_kl, clip_fraction]`, the losses, entropy
    /// and clip_fraction averaged over every minibatch evaluated, approx_kl over those of the
    /// last epoch evaluated. NaN without minibatches.
    fn means(log: &[LoggedTerms], clip_coef: f64) -> Vec<f64> {
        let Some(last) = log.last() else {
            return vec![f64::NAN; 5];
        };
        tch::no_grad(|| {
            let stack = |f: &dyn Fn(&LoggedTerms) -> &Tensor| Tensor::stack(&log.iter().map(|t| f(t).shallow_clone()).collect::<Vec<_>>(), 0);
            let (approx_kl, clip_fraction) = if log.iter().all(|t| t.ratio.size() == last.ratio.size()) {
                kl_and_clip_fraction(&stack(&|t| &t.log_ratio), &stack(&|t| &t.ratio), clip_coef)
            } else {
                let each: Vec<(Tensor, Tensor)> = log.iter().map(|t| kl_and_clip_fraction(&t.log_ratio, &t.ratio, clip_coef)).collect();
                (Tensor::stack(&each.iter().map(|e| e.0.shallow_clone()).collect::<Vec<_>>(), 0), Tensor::stack(&each.iter().map(|e| e.1.shallow_clone()).collect::<Vec<_>>(), 0))
            };
            let rows = [stack(&|t| &t.policy_loss), stack(&|t| &t.value_loss), -stack(&|t| &t.entropy_loss), approx_kl, clip_fraction];
            let all = Tensor::stack(&rows, 1).to_kind(Kind::Double).to_device(Device::Cpu);
            let mut m = Vec::<f64>::try_from(all.mean_dim(0, false, Kind::Double)).expect("five means");
            let kl_last: Vec<f64> = log.iter().zip(0..).filter(|(t, _)| t.epoch == last.epoch).map(|(_, i)| all.double_value(&[i, 3])).collect();
            m[3] = kl_last.iter().sum::<f64>() / kl_last.len() as f64;
            m
        })
    }
}

impl Minibatch {
    fn shallow_clone(&self) -> Self {
        Self {
            obs: self.obs.shallow_clone(),
            actions: self.actions.shallow_clone(),
            old_log_prob: self.old_log_prob.shallow_clone(),
            advantages: self.advantages.shallow_clone(),
            returns: self.returns.shallow_clone(),
            old_values: self.old_values.shallow_clone(),
        }
    }
}

/// Diagnostics of one update, aggregated as Stable-Baselines3 logs them: `policy_loss`,
/// `value_loss`, `entropy` and `clip_fraction` are means over every minibatch evaluated (the one
/// that tripped `target_kl`, not applied, included); `approx_kl` is the mean over the minibatches
/// of the last epoch evaluated.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    pub policy_loss: f64,
    pub value_loss: f64,
    /// Mean entropy of the policy (positive; `-entropy_loss`).
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    /// Of the rollout's value predictions against its returns.
    pub explained_variance: f64,
    /// Mean of exp(log_std).
    pub action_std: f64,
    pub learning_rate: f64,
    /// Minibatch samples pushed through a gradient step per second of update time.
    pub samples_per_s: f64,
    pub epochs_done: usize,
    pub minibatches_done: usize,
    /// Whether `target_kl` stopped the update early.
    pub stopped_by_target_kl: bool,
    /// Whether the policy and value halves ran on two threads (`parallel_nets`).
    pub parallel_nets: bool,
    pub update_seconds: f64,
}

/// What the agent has done, for schedules, logs and resume.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counters {
    /// Environment steps collected (all envs).
    pub num_timesteps: u64,
    /// Updates done. (The policy's version on the wire is the cluster learner's, in the
    /// weight blobs and chunks: `RunCtx::policy_version`; PPO keeps no second one.)
    pub num_updates: u64,
}

/// Policy, value net, Adam, random numbers and optional normalizers.
pub struct Ppo {
    pub config: PpoConfig,
    pub arch: ActorCriticArch,
    pub device: Device,
    /// Variables under `pi/` (policy) and `vf/` (value net).
    pub vs: nn::VarStore,
    pub policy: GaussianPolicy,
    pub value: ValueNet,
    pub optimizer: Adam,
    pub rng: LearnerRng,
    pub obs_norm: Option<ObsNormalizer>,
    pub reward_norm: Option<RewardNormalizer>,
    pub counters: Counters,
    /// The training length the learning-rate schedule spans, environment steps.
    pub total_timesteps: u64,
    /// While set, updates fit only the value net (the policy's loss is not back-propagated):
    /// the value warm-up after behaviour cloning. Not saved; the phase sets it per update.
    pub freeze_policy: bool,
}

impl Ppo {
    /// A fresh agent. Weights come from an [`InitRng`] seeded with `seed`; everything drawn
    /// later (action noise, minibatch order) from the agent's own [`LearnerRng`]. libtorch's
    /// global generator is never used, so agents built in parallel threads stay reproducible.
    pub fn new(config: PpoConfig, obs_dim: usize, act_dim: usize, seed: u64, total_timesteps: u64, device: Device) -> anyhow::Result<Self> {
        config.validate().map_err(anyhow::Error::msg)?;
        let arch = config.net.arch(obs_dim, act_dim);
        let vs = nn::VarStore::new(device);
        let mut init = InitRng::seed_from_u64(seed);
        let policy = GaussianPolicy::new(&(vs.root() / "pi"), &arch, &mut init);
        let value = ValueNet::new(&(vs.root() / "vf"), &arch, &mut init);
        let mut optimizer = Adam::new(&vs, 0.9, 0.999, config.adam_eps);
        // The step and the gradient clip as single passes over each parameter's memory: at the
        // thesis's sizes they took 0.3-0.9 ms of libtorch ops per minibatch.
        optimizer.fused_cpu = true;
        let obs_norm = config.normalize_obs.then(|| ObsNormalizer::new(obs_dim));
        let reward_norm = config.normalize_reward.then(|| RewardNormalizer::new(config.num_envs, config.gamma));
        Ok(Self {
            config,
            arch,
            device,
            vs,
            policy,
            value,
            optimizer,
            rng: LearnerRng::seed_from_u64(seed ^ 0x5EED_0FAC),
            obs_norm,
            reward_norm,
            counters: Counters::default(),
            total_timesteps,
            freeze_policy: false,
        })
    }

    pub fn obs_dim(&self) -> usize {
        self.arch.obs_dim as usize
    }

    pub fn act_dim(&self) -> usize {
        self.arch.act_dim as usize
    }

    fn tensor(&self, data: &[f32], rows: usize) -> Tensor {
        flat::rows(data, rows, self.device)
    }

    /// Applies observation normalization (if on) in place, updating its statistics when
    /// `update` is set.
    pub fn normalize_obs(&mut self, obs: &mut [f32], update: bool) {
        if let Some(n) = &mut self.obs_norm {
            if update {
                n.rms.update(obs);
            }
            n.normalize(obs);
        }
    }

    /// Samples actions for a batch of (already normalized) observations:
    /// `(actions [n, act_dim], log_probs [n], values [n])`.
    pub fn act(&mut self, obs: &[f32]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let n = obs.len() / self.obs_dim();
        let noise = self.rng.normals(n * self.act_dim());
        tch::no_grad(|| {
            let o = self.tensor(obs, n);
            let z = self.tensor(&noise, n);
            let (a, lp) = self.policy.sample_with_noise(&o, &z);
            let v = self.value.forward(&o);
            (flat::to_vec(&a), flat::to_vec(&lp), flat::to_vec(&v))
        })
    }

    /// The mean action mu(s), for deterministic evaluation. shape: `[n, act_dim]`.
    pub fn act_deterministic(&self, obs: &[f32]) -> Vec<f32> {
        let n = obs.len() / self.obs_dim();
        tch::no_grad(|| flat::to_vec(&self.policy.mean(&self.tensor(obs, n))))
    }

    /// V(s). shape: `[n]`.
    pub fn predict_values(&self, obs: &[f32]) -> Vec<f32> {
        let n = obs.len() / self.obs_dim();
        if n == 0 {
            return vec![];
        }
        tch::no_grad(|| flat::to_vec(&self.value.forward(&self.tensor(obs, n))))
    }

    /// log pi(a|s) under the current policy. shape: `[n]`.
    pub fn log_prob(&self, obs: &[f32], actions: &[f32]) -> Vec<f32> {
        let n = obs.len() / self.obs_dim();
        tch::no_grad(|| {
            let (lp, _) = self.policy.evaluate_actions(&self.tensor(obs, n), &self.tensor(actions, n));
            flat::to_vec(&lp)
        })
    }

    /// Fills `buf.advantages` and `buf.returns` by GAE; truncated steps bootstrap from V of
    /// their final observation, terminated ones do not.
    pub fn compute_advantages(&self, buf: &mut RolloutBuffer) {
        let od = buf.obs_dim;
        let truncated_idx: Vec<usize> = (0..buf.len()).filter(|&i| buf.truncated[i] && !buf.terminated[i]).collect();
        let final_obs: Vec<f32> = truncated_idx.iter().flat_map(|&i| buf.next_obs[i * od..(i + 1) * od].iter().copied()).collect();
        let final_values = self.predict_values(&final_obs);
        let mut truncation_values = vec![0f32; buf.len()];
        for (k, &i) in truncated_idx.iter().enumerate() {
            truncation_values[i] = final_values[k];
        }
        let last_values = self.predict_values(&buf.last_obs);
        let (adv, ret) = compute_gae(
            buf.num_envs,
            &buf.rewards,
            &buf.values,
            &buf.terminated,
            &buf.truncated,
            &truncation_values,
            &last_values,
            self.config.gamma as f32,
            self.config.gae_lambda as f32,
        );
        buf.advantages = adv;
        buf.returns = ret;
    }

    /// The current learning rate from the schedule.
    pub fn learning_rate(&self) -> f64 {
        let progress = if self.total_timesteps == 0 { 0.0 } else { self.counters.num_timesteps as f64 / self.total_timesteps as f64 };
        self.config.learning_rate.value(progress)
    }

    /// One PPO update on a full rollout whose advantages are computed: `update_epochs` passes
    /// over shuffled minibatches, stopping early per `target_kl`.
    pub fn update(&mut self, buf: &RolloutBuffer) -> UpdateStats {
        keep_freed_memory();
        let start = Instant::now();
        let cfg = self.config.clone();
        let n = buf.len();
        let lr = self.learning_rate();
        let b_obs = self.tensor(&buf.obs, n);
        let b_actions = self.tensor(&buf.actions, n);
        let b_log_probs = Tensor::from_slice(&buf.log_probs).to_device(self.device);
        let b_advantages = Tensor::from_slice(&buf.advantages).to_device(self.device);
        let b_returns = Tensor::from_slice(&buf.returns).to_device(self.device);
        let b_values = Tensor::from_slice(&buf.values).to_device(self.device);
        // The buffer's own size, not the config's num_steps * num_envs: a round of the service
        // holds as many workcells as sent it chunks.
        let mb_size = n / cfg.num_minibatches;

        // What every minibatch evaluated left for the diagnostics, the one that tripped target_kl
        // included (as Stable-Baselines3 logs them). They stay tensors until the end, where
        // approx_kl and clip_fraction are computed for all minibatches at once: one device sync
        // and a handful of ops per update, not five syncs and a dozen ops per minibatch; only
        // the target-KL check needs approx_kl at once.
        let mut terms_log: Vec<LoggedTerms> = Vec::new();
        let mut minibatches_done = 0;
        // Two threads of one libtorch thread each, on CPU with at least two threads allowed.
        let threads_before = tch::get_num_threads();
        let parallel = cfg.parallel_nets && self.device == Device::Cpu && threads_before >= 2;
        if parallel {
            tch::set_num_threads(1);
        }
        // One worker thread per update (a fresh thread per minibatch costs libtorch's
        // per-thread set-up every time).
        let value_worker = parallel.then(|| {
            let (job_tx, job_rx) = std::sync::mpsc::channel::<Minibatch>();
            let (res_tx, res_rx) = std::sync::mpsc::channel::<Tensor>();
            let value_net = self.value.shallow_clone();
            let cfg_v = cfg.clone();
            std::thread::spawn(move || {
                for mb in job_rx {
                    let v = value_loss(&value_net, &mb, &cfg_v);
                    (&v * cfg_v.vf_coef).backward();
                    if res_tx.send(v.detach()).is_err() {
                        break;
                    }
                }
            });
            (job_tx, res_rx)
        });
        let kl_stops = |log_ratio: &Tensor, ratio: &Tensor| {
            cfg.target_kl.is_some_and(|t| kl_and_clip_fraction(log_ratio, ratio, cfg.clip_coef).0.double_value(&[]) > 1.5 * t)
        };
        let mut stopped = false;
        let mut epochs_done = 0;
        'epochs: for epoch in 0..cfg.update_epochs {
            let perm = self.rng.permutation(n);
            // The epoch's rows in minibatch order, gathered once; each minibatch is a slice.
            let idx = Tensor::from_slice(&perm).to_device(self.device);
            let epoch_rows = Minibatch {
                obs: b_obs.index_select(0, &idx),
                actions: b_actions.index_select(0, &idx),
                old_log_prob: b_log_probs.index_select(0, &idx),
                advantages: b_advantages.index_select(0, &idx),
                returns: b_returns.index_select(0, &idx),
                old_values: b_values.index_select(0, &idx),
            };
            let epoch_advantages = normalized_advantages(&epoch_rows.advantages, mb_size, &cfg);
            for (k, chunk) in perm.chunks(mb_size).enumerate() {
                let (start, len) = ((k * mb_size) as i64, chunk.len() as i64);
                let mb = Minibatch {
                    obs: epoch_rows.obs.narrow(0, start, len),
                    actions: epoch_rows.actions.narrow(0, start, len),
                    old_log_prob: epoch_rows.old_log_prob.narrow(0, start, len),
                    advantages: epoch_rows.advantages.narrow(0, start, len),
                    returns: epoch_rows.returns.narrow(0, start, len),
                    old_values: epoch_rows.old_values.narrow(0, start, len),
                };
                let advantages = epoch_advantages.as_ref().map(|a| a.narrow(0, start, len));
                let kl_stop;
                if let Some((jobs, results)) = &value_worker {
                    // The value half on the worker thread, the policy half here, one libtorch
                    // thread each: the same numbers as the sequential computation on one
                    // thread, in about 0.6 of its time on two cores.
                    self.optimizer.zero_grad();
                    jobs.send(mb.shallow_clone()).expect("value-loss worker alive");
                    let (policy_loss, entropy_loss, log_ratio, ratio) = policy_losses(&self.policy, &mb, &cfg, advantages);
                    kl_stop = kl_stops(&log_ratio, &ratio);
                    if !kl_stop && !self.freeze_policy {
                        if cfg.ent_coef == 0.0 {
                            // The same gradients as with 0 * entropy_loss added, two ops fewer.
                            policy_loss.backward();
                        } else {
                            (&policy_loss + cfg.ent_coef * &entropy_loss).backward();
                        }
                    }
                    let value_loss = results.recv().expect("value-loss worker alive");
                    terms_log.push(LoggedTerms::new(epoch, &policy_loss, &value_loss, &entropy_loss, &log_ratio, &ratio));
                } else {
                    let (policy_loss, entropy_loss, log_ratio, ratio) = policy_losses(&self.policy, &mb, &cfg, advantages);
                    let value_loss = value_loss(&self.value, &mb, &cfg);
                    terms_log.push(LoggedTerms::new(epoch, &policy_loss, &value_loss, &entropy_loss, &log_ratio, &ratio));
                    kl_stop = kl_stops(&log_ratio, &ratio);
                    if !kl_stop {
                        self.optimizer.zero_grad();
                        if self.freeze_policy {
                            (&value_loss * cfg.vf_coef).backward();
                        } else {
                            (&policy_loss + cfg.ent_coef * &entropy_loss + cfg.vf_coef * &value_loss).backward();
                        }
                    }
                }
                if kl_stop {
                    stopped = true;
                    break 'epochs;
                }
                self.optimizer.clip_grad_norm(cfg.max_grad_norm);
                self.optimizer.step(lr);
                minibatches_done += 1;
            }
            epochs_done += 1;
        }
        drop(value_worker);
        if parallel {
            tch::set_num_threads(threads_before);
        }
        let means = LoggedTerms::means(&terms_log, cfg.clip_coef);
        let secs = start.elapsed().as_secs_f64();
        self.counters.num_updates += 1;
        UpdateStats {
            policy_loss: means[0],
            value_loss: means[1],
            entropy: means[2],
            approx_kl: means[3],
            clip_fraction: means[4],
            explained_variance: explained_variance(&buf.values, &buf.returns),
            action_std: tch::no_grad(|| self.policy.log_std.exp().mean(Kind::Float).double_value(&[])),
            learning_rate: lr,
            samples_per_s: (minibatches_done * mb_size) as f64 / secs,
            epochs_done,
            minibatches_done,
            stopped_by_target_kl: stopped,
            parallel_nets: parallel,
            update_seconds: secs,
        }
    }
}

/// Keeps memory that libtorch frees inside the process for its next tensors (once per process,
/// glibc only). By default glibc serves blocks above a threshold that starts at 128 KiB with
/// fresh `mmap`s and gives the top of the heap back to the system whenever more than twice that
/// threshold is free there; an update's temporaries ([256, 256] activations and gradients are
/// 256 KiB each) then came back as new pages each minibatch, about 25,000 page faults per
/// thesis-size update. Raising the mmap threshold to 16 MiB and the trim threshold to 64 MiB
/// (what `MALLOC_MMAP_THRESHOLD_` and `MALLOC_TRIM_THRESHOLD_` set, which win where given;
/// `PNP_GLIBC_MALLOC_DEFAULTS=1` keeps glibc's defaults) takes them away; the process then
/// holds on to up to its peak use.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| {
            unsafe extern "C" {
                fn mallopt(param: std::ffi::c_int, value: std::ffi::c_int) -> std::ffi::c_int;
            }
            // glibc's malloc.h
            const M_TRIM_THRESHOLD: std::ffi::c_int = -1;
            const M_MMAP_THRESHOLD: std::ffi::c_int = -3;
            let given = |k: &str| std::env::var_os(k).is_some();
            if !given("MALLOC_MMAP_THRESHOLD_") && !given("MALLOC_TRIM_THRESHOLD_") && !given("PNP_GLIBC_MALLOC_DEFAULTS") {
                // SAFETY: mallopt only sets allocator parameters; it is thread-safe in glibc.
                unsafe {
                    mallopt(M_MMAP_THRESHOLD, 16 << 20);
                    mallopt(M_TRIM_THRESHOLD, 64 << 20);
                }
            }
        });
    }
}