//! The AIRL trainer: one discriminator per task phase (pick, place), each with its reward net,
//! its Adam, its expert demonstrations and its generator replay buffer; balanced batches of
//! `demo_batch_size` expert and as many generator transitions; and the round loop that
//! alternates generator (PPO) and discriminator updates, as imitation's `AdversarialTrainer`.

use std::collections::BTreeMap;

use anyhow::{anyhow, bail};
use serde::{Deserialize, Serialize};
use tch::{nn, Device, Tensor};

use crate::airl::{compute_train_stats, disc_loss, generator_reward, logits_expert_is_high, DiscStats, GeneratorReward};
use crate::transitions::{ReplayBuffer, Transitions};
use pnp_common::nets::flat;
use pnp_common::nets::{InitRng, RewardNet, RewardNetArch};
use pnp_common::optim::Adam;
use pnp_common::rng::LearnerRng;

/// AIRL settings under imitation's names (thesis 4.1.1 values in the doc of each).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AirlConfig {
    /// Expert transitions per discriminator batch; as many generator ones join them (thesis:
    /// 256).
    pub demo_batch_size: usize,
    /// Discriminator updates after each generator round (thesis: 1).
    pub n_disc_updates_per_round: usize,
    /// Newest generator transitions kept for discriminator batches (thesis: 50,000).
    pub gen_replay_buffer_capacity: usize,
    /// Adam step size of the discriminator (imitation's default: torch's 1e-3).
    pub disc_learning_rate: f64,
    pub reward_net: RewardNetArch,
    pub generator_reward: GeneratorReward,
    /// A learned constant b in the discriminator's logit, f + b - log pi (eq. 2.21 with
    /// exp(f + b) for exp(f)), set at the first update so that the batch's mean logit is zero.
    /// Why: AIRL's f approximates log pi_E, which for a narrow continuous policy is a
    /// log-density of several nats, while f starts near zero; until f has climbed there, -log pi
    /// alone decides every label and the discriminator sits in a corner. b carries that constant
    /// so f only has to learn what separates expert from generator. b is in neither the learned
    /// reward g nor the generator's reward f (a constant per step would pay for long episodes).
    /// Off (imitation's discriminator): false.
    #[serde(default)]
    pub learn_offset: bool,
}

impl AirlConfig {
    /// The thesis's discriminator settings for a reward net.
    pub fn thesis(reward_net: RewardNetArch) -> Self {
        Self {
            demo_batch_size: 256,
            n_disc_updates_per_round: 1,
            gen_replay_buffer_capacity: 50_000,
            disc_learning_rate: 1e-3,
            reward_net,
            generator_reward: GeneratorReward::F,
            learn_offset: false,
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.demo_batch_size == 0 {
            return Err("`airl.demo_batch_size` must be at least 1, got 0".into());
        }
        if self.gen_replay_buffer_capacity < self.demo_batch_size {
            return Err(format!(
                "`airl.gen_replay_buffer_capacity` ({}) must hold at least one batch (`demo_batch_size` = {})",
                self.gen_replay_buffer_capacity, self.demo_batch_size
            ));
        }
        if !(self.disc_learning_rate.is_finite() && self.disc_learning_rate > 0.0) {
            return Err(format!("`airl.disc_learning_rate` must be positive, got {}", self.disc_learning_rate));
        }
        Ok(())
    }
}

/// One phase's discriminator and data.
pub struct PhaseDiscriminator {
    pub vs: nn::VarStore,
    pub reward_net: RewardNet,
    pub optimizer: Adam,
    pub replay: ReplayBuffer,
    pub expert: Transitions,
    /// The current shuffled pass over the expert data, and how far into it we are.
    pub expert_order: Vec<usize>,
    pub expert_cursor: usize,
    pub disc_steps: u64,
    /// The logit offset b and its own Adam (with `learn_offset`), apart from the reward net so
    /// that the net's file and optimizer are those of imitation's discriminator.
    pub offset: Option<LogitOffset>,
}

/// The learned logit offset b of [`AirlConfig::learn_offset`].
pub struct LogitOffset {
    pub vs: nn::VarStore,
    pub b: Tensor,
    pub optimizer: Adam,
}

impl LogitOffset {
    fn new(device: Device) -> Self {
        let vs = nn::VarStore::new(device);
        let b = vs.root().zeros("b", &[1]);
        let optimizer = Adam::new(&vs, 0.9, 0.999, 1e-8);
        Self { vs, b, optimizer }
    }

    pub fn value(&self) -> f64 {
        self.b.double_value(&[0])
    }
}

/// What one discriminator update saw and did.
pub struct DiscUpdate {
    pub stats: DiscStats,
    /// shape: `[2 * demo_batch_size]`, expert rows first.
    pub logits_expert_is_high: Tensor,
}

/// A log-probability function of the generator policy: `(obs [n*obs_dim], acts [n*act_dim]) ->
/// log pi(a|s) [n]`.
pub type LogProbFn<'a> = &'a dyn Fn(&[f32], &[f32]) -> Vec<f32>;

/// All phases' discriminators.
pub struct Airl {
    pub config: AirlConfig,
    pub phases: BTreeMap<String, PhaseDiscriminator>,
    pub rng: LearnerRng,
    pub device: Device,
}


impl Airl {
    /// One discriminator per `(phase key, expert demonstrations)`.
    pub fn new(config: AirlConfig, demos: Vec<(String, Transitions)>, seed: u64, device: Device) -> anyhow::Result<Self> {
        config.validate().map_err(anyhow::Error::msg)?;
        let mut init = InitRng::seed_from_u64(seed);
        let mut phases = BTreeMap::new();
        for (key, expert) in demos {
            expert.validate(&format!("expert demonstrations of phase `{key}`")).map_err(anyhow::Error::msg)?;
            if expert.obs_dim as i64 != config.reward_net.obs_dim || expert.act_dim as i64 != config.reward_net.act_dim {
                bail!(
                    "phase `{key}`: demonstrations have obs_dim {} and act_dim {}, the reward net takes {} and {}",
                    expert.obs_dim, expert.act_dim, config.reward_net.obs_dim, config.reward_net.act_dim
                );
            }
            if expert.len() < config.demo_batch_size {
                bail!("phase `{key}`: {} expert transitions, fewer than `airl.demo_batch_size` = {}", expert.len(), config.demo_batch_size);
            }
            let vs = nn::VarStore::new(device);
            let reward_net = RewardNet::new(&(vs.root() / "reward"), config.reward_net.clone(), &mut init);
            // torch.optim.Adam defaults, as imitation's `disc_opt_cls`.
            let optimizer = Adam::new(&vs, 0.9, 0.999, 1e-8);
            let replay = ReplayBuffer::new(config.gen_replay_buffer_capacity, expert.obs_dim, expert.act_dim);
            let offset = config.learn_offset.then(|| LogitOffset::new(device));
            phases.insert(
                key,
                PhaseDiscriminator { vs, reward_net, optimizer, replay, expert, expert_order: vec![], expert_cursor: 0, disc_steps: 0, offset },
            );
        }
        if phases.is_empty() {
            bail!("AIRL needs at least one phase with demonstrations");
        }
        Ok(Self { config, phases, rng: LearnerRng::seed_from_u64(seed ^ 0xD15C), device })
    }

    pub fn phase_keys(&self) -> Vec<String> {
        self.phases.keys().cloned().collect()
    }

    pub fn phase_mut(&mut self, key: &str) -> anyhow::Result<&mut PhaseDiscriminator> {
        let known = self.phase_keys();
        self.phases.get_mut(key).ok_or_else(|| anyhow!("no discriminator for phase `{key}` (phases: {known:?})"))
    }

    pub fn phase(&self, key: &str) -> anyhow::Result<&PhaseDiscriminator> {
        self.phases.get(key).ok_or_else(|| anyhow!("no discriminator for phase `{key}` (phases: {:?})", self.phase_keys()))
    }

    /// Adds generator transitions to a phase's replay buffer.
    pub fn store_gen(&mut self, phase: &str, t: &Transitions) -> anyhow::Result<()> {
        t.validate(&format!("generator transitions of phase `{phase}`")).map_err(anyhow::Error::msg)?;
        self.phase_mut(phase)?.replay.store(t);
        Ok(())
    }

    /// The next `demo_batch_size` expert transitions: shuffled passes, the last partial batch of
    /// each pass dropped (imitation's data loader with `shuffle`, `drop_last`).
    fn next_expert_batch(&mut self, phase: &str) -> anyhow::Result<Transitions> {
        let b = self.config.demo_batch_size;
        let mut rng = self.rng.clone();
        let p = self.phase_mut(phase)?;
        if p.expert_order.is_empty() || p.expert_cursor + b > p.expert_order.len() {
            p.expert_order = rng.permutation(p.expert.len()).into_iter().map(|i| i as usize).collect();
            p.expert_cursor = 0;
        }
        let batch = p.expert.select(&p.expert_order[p.expert_cursor..p.expert_cursor + b]);
        p.expert_cursor += b;
        self.rng = rng;
        Ok(batch)
    }

    /// One discriminator update of `phase` on the next expert batch and as many generator
    /// transitions sampled from the replay buffer (imitation's `train_disc()`).
    pub fn train_disc(&mut self, phase: &str, log_prob: LogProbFn) -> anyhow::Result<DiscStats> {
        let expert = self.next_expert_batch(phase)?;
        let b = self.config.demo_batch_size;
        let mut rng = self.rng.clone();
        let generator = {
            let p = self.phase(phase)?;
            if p.replay.is_empty() {
                bail!("phase `{phase}`: no generator samples yet; store a rollout before training the discriminator");
            }
            p.replay.sample(b, &mut rng)
        };
        self.rng = rng;
        Ok(self.train_disc_on(phase, &expert, &generator, log_prob)?.stats)
    }

    /// One discriminator update on given samples (imitation's `train_disc(expert_samples=...,
    /// gen_samples=...)`): logits of the concatenated batch (expert first), BCE against
    /// `labels_expert_is_one`, one Adam step.
    pub fn train_disc_on(&mut self, phase: &str, expert: &Transitions, generator: &Transitions, log_prob: LogProbFn) -> anyhow::Result<DiscUpdate> {
        if expert.len() != generator.len() {
            bail!("phase `{phase}`: discriminator batches must be balanced, got {} expert and {} generator transitions", expert.len(), generator.len());
        }
        let n = expert.len();
        let device = self.device;
        let lr = self.config.disc_learning_rate;
        let cat = |a: &[f32], b: &[f32]| [a, b].concat();
        let obs = cat(&expert.obs, &generator.obs);
        let acts = cat(&expert.acts, &generator.acts);
        let next_obs = cat(&expert.next_obs, &generator.next_obs);
        let dones = cat(&expert.dones, &generator.dones);
        let labels: Vec<f32> = (0..2 * n).map(|i| if i < n { 1.0 } else { 0.0 }).collect();
        let log_policy_act_prob = log_prob(&obs, &acts);
        let p = self.phase_mut(phase)?;
        let obs_t = flat::rows(&obs, 2 * n, device);
        let acts_t = flat::rows(&acts, 2 * n, device);
        let next_obs_t = flat::rows(&next_obs, 2 * n, device);
        let dones_t = Tensor::from_slice(&dones).to_device(device);
        let labels_t = Tensor::from_slice(&labels).to_device(device);
        let lp_t = Tensor::from_slice(&log_policy_act_prob).to_device(device);
        p.optimizer.zero_grad();
        let mut logits = logits_expert_is_high(&mut p.reward_net, &obs_t, &acts_t, &next_obs_t, &dones_t, &lp_t, true);
        if let Some(o) = &mut p.offset {
            if p.disc_steps == 0 {
                // Start where the mean logit of the first batch is zero (D = 1/2 on average).
                let mean = logits.detach().mean(tch::Kind::Float);
                tch::no_grad(|| o.b.copy_(&(-mean).view([1])));
            }
            o.optimizer.zero_grad();
            logits = logits + &o.b;
        }
        let loss = disc_loss(&logits, &labels_t);
        loss.backward();
        p.optimizer.step(lr);
        if let Some(o) = &mut p.offset {
            o.optimizer.step(lr);
        }
        p.disc_steps += 1;
        let stats = compute_train_stats(&logits, &labels_t, &loss);
        Ok(DiscUpdate { stats, logits_expert_is_high: logits.detach() })
    }

    /// The generator's training reward for transitions of `phase` (see [`GeneratorReward`]).
    /// shape: `[t.len()]`.
    pub fn generator_rewards(&mut self, phase: &str, t: &Transitions, log_prob: LogProbFn) -> anyhow::Result<Vec<f32>> {
        let n = t.len();
        if n == 0 {
            return Ok(vec![]);
        }
        let device = self.device;
        let mode = self.config.generator_reward;
        let lp = match mode {
            GeneratorReward::F => vec![0.0; n],
            GeneratorReward::LogitD => log_prob(&t.obs, &t.acts),
        };
        let p = self.phase_mut(phase)?;
        // Fu et al.'s reward is the discriminator's logit, offset included; f alone has none.
        let lp = match (&p.offset, mode) {
            (Some(o), GeneratorReward::LogitD) => lp.iter().map(|&x| x - o.value() as f32).collect(),
            _ => lp,
        };
        let r = generator_reward(
            &mut p.reward_net,
            mode,
            &flat::rows(&t.obs, n, device),
            &flat::rows(&t.acts, n, device),
            &flat::rows(&t.next_obs, n, device),
            &Tensor::from_slice(&t.dones).to_device(device),
            &Tensor::from_slice(&lp).to_device(device),
        );
        Ok(Vec::<f32>::try_from(r.to_device(Device::Cpu)).expect("f32 rewards"))
    }

    /// The learned reward g(s[, a]) (eq. 2.23) of `phase`. shape: `[n]`.
    pub fn learned_reward(&self, phase: &str, obs: &[f32], acts: &[f32]) -> anyhow::Result<Vec<f32>> {
        let p = self.phase(phase)?;
        let n = obs.len() / p.expert.obs_dim;
        let acts = if acts.is_empty() { vec![0.0; n * p.expert.act_dim] } else { acts.to_vec() };
        let g = tch::no_grad(|| p.reward_net.g(&flat::rows(obs, n, self.device), &flat::rows(&acts, n, self.device)));
        Ok(Vec::<f32>::try_from(g.to_device(Device::Cpu)).expect("f32 rewards"))
    }
}

/// Splits a rollout's rows by phase and relabels each with its own phase's generator reward:
/// the stage-conditioned selection of thesis 4.1.2. `phase_of` maps an observation to its
/// phase key. shape: `[t.len()]`.
pub fn relabel_by_phase(airl: &mut Airl, t: &Transitions, phase_of: &dyn Fn(&[f32]) -> String, log_prob: LogProbFn) -> anyhow::Result<Vec<f32>> {
    let mut rows: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for i in 0..t.len() {
        rows.entry(phase_of(&t.obs[i * t.obs_dim..(i + 1) * t.obs_dim])).or_default().push(i);
    }
    let mut out = vec![0f32; t.len()];
    for (phase, idx) in rows {
        let r = airl.generator_rewards(&phase, &t.select(&idx), log_prob)?;
        for (k, &i) in idx.iter().enumerate() {
            out[i] = r[k];
        }
    }
    Ok(out)
}
