//! One phase of one run as the service holds it: the AIRL trainer of that phase, its layout, its
//! numbered checkpoints on disk and the newest reward-net blob. Plain synchronous code that
//! runs torch; the server calls it on tokio's blocking pool under the phase's mutex.
//!
//! Errors are [`Refusal`]s: a code (what gRPC status the server answers with) and a message that
//! names what is wrong. This file decides the code of each refusal; `server.rs` maps codes to
//! gRPC statuses in one place.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};
use tch::{Device, Tensor};

use pnp_common::nets::flat;
use pnp_common::DemoPhase;
use pnp_discriminator::airl::{DiscStats, GeneratorReward};
use pnp_discriminator::trainer::{Airl, AirlConfig};
use pnp_discriminator::transitions::Transitions;
use pnp_common::nets::checkpoint::NetFileError;
use pnp_common::nets::{encode_net, load_actor_critic_bytes, LoadedActorCritic, RewardNetArch, NET_REWARD};
use pnp_common::runspec;
use pnp_common::{DemoDataset, ObsLayout};
use pnp_proto::chunk::StepFlags;
use pnp_proto::{weights, ChunkExpect, LayoutHash, NetKind, RolloutChunk, WeightBlobView, WeightError, WeightExpect};

/// The demonstrations file in a phase's folder.
pub const DEMOS_FILE: &str = "demos.safetensors";
/// Checkpoints kept per phase (the newest ones); older ones are deleted after each write.
pub const CHECKPOINTS_KEPT: usize = 2;
/// The extra checkpoint tensor holding the reward-net version (i64, shape `[1]`), covered by
/// the checkpoint's checksum.
const VERSION_TENSOR: &str = "service/reward_net_version";
/// The learner's round id of the training a checkpoint holds (absent in older checkpoints).
const ROUND_TENSOR: &str = "service/round";

/// What kind of refusal, i.e. which gRPC code the server answers with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RefusalCode {
    /// A malformed request: bad run id, phase, config, demos file, blob or chunk.
    InvalidArgument,
    /// A request that does not fit the state: layout mismatch, phase not open, too few samples,
    /// another config or demonstrations than the checkpoint's, protocol version.
    FailedPrecondition,
    /// Asked for something that does not exist yet (no reward net trained).
    NotFound,
    /// A push larger than the service takes at once.
    ResourceExhausted,
    /// The state directory takes no more writes (full, read-only, over quota): nothing saved
    /// was lost, and the call can be made again once there is room.
    Storage(pnp_common::atomic_file::StorageFault),
    /// The service failed (disk, torch); the message says what and what state is left.
    Internal,
}

/// Why a request was refused: the code and a message naming what is wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refusal {
    pub code: RefusalCode,
    pub message: String,
}

impl Refusal {
    pub fn new(code: RefusalCode, message: impl Into<String>) -> Self {
        Self { code, message: message.into() }
    }
    pub fn invalid(message: impl Into<String>) -> Self {
        Self::new(RefusalCode::InvalidArgument, message)
    }
    pub fn precondition(message: impl Into<String>) -> Self {
        Self::new(RefusalCode::FailedPrecondition, message)
    }
    pub fn not_found(message: impl Into<String>) -> Self {
        Self::new(RefusalCode::NotFound, message)
    }
    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(RefusalCode::Internal, message)
    }
    /// A failed write: [`RefusalCode::Storage`] where the storage refused it, else internal.
    pub fn write(e: &pnp_common::atomic_file::WriteError, message: impl Into<String>) -> Self {
        Self::new(e.storage_fault().map_or(RefusalCode::Internal, RefusalCode::Storage), message)
    }
}

impl fmt::Display for Refusal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:?}: {}", self.code, self.message)
    }
}

impl std::error::Error for Refusal {}

/// The AIRL settings of one phase from the run spec's `[airl]` section: a shaped reward net
/// f = g + gamma (1 - done) h(s') - h(s) with `reward_hidden` for g and `potential_hidden` for
/// h, g state-only unless `use_action`; the generator is trained on f itself
/// ([`GeneratorReward::F`], imitation's and `rounds.rs`'s default). `gamma` is the PPO
/// discount. Errors name the key.
pub fn airl_config_from_spec(spec: &runspec::Airl, obs_dim: usize, act_dim: usize, gamma: f64) -> Result<AirlConfig, String> {
    if spec.n_disc_updates_per_round == 0 {
        return Err("`airl.n_disc_updates_per_round` must be at least 1, got 0".into());
    }
    for (key, widths) in [("airl.reward_hidden", &spec.reward_hidden), ("airl.potential_hidden", &spec.potential_hidden)] {
        if let Some(w) = widths.iter().find(|&&w| w <= 0) {
            return Err(format!("`{key}` widths must be at least 1, got {w} in {widths:?}"));
        }
    }
    if !(gamma.is_finite() && (0.0..=1.0).contains(&gamma)) {
        return Err(format!("`gamma` must be in [0, 1], got {gamma}"));
    }
    let mut reward_net = RewardNetArch::shaped_state_only(obs_dim as i64, act_dim as i64, gamma);
    reward_net.reward_hidden = spec.reward_hidden.clone();
    reward_net.potential_hidden = spec.potential_hidden.clone();
    reward_net.use_action = spec.use_action;
    reward_net.normalize_input = spec.normalize_input;
    let config = AirlConfig {
        demo_batch_size: spec.demo_batch_size,
        n_disc_updates_per_round: spec.n_disc_updates_per_round,
        gen_replay_buffer_capacity: spec.gen_replay_buffer_capacity,
        disc_learning_rate: spec.disc_learning_rate,
        reward_net,
        generator_reward: GeneratorReward::F,
        learn_offset: spec.learn_offset,
    };
    config.validate()?;
    Ok(config)
}

/// A run id as a folder name: 1-128 of `[A-Za-z0-9._-]`, not starting with `.`.
pub fn check_run_id(run_id: &str) -> Result<(), Refusal> {
    let ok = !run_id.is_empty()
        && run_id.len() <= 128
        && !run_id.starts_with('.')
        && run_id.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
    if ok {
        Ok(())
    } else {
        Err(Refusal::invalid(format!("run id `{run_id}` must be 1-128 letters, digits, `.`, `_` or `-`, not starting with `.`")))
    }
}

/// The folder of one phase of one run.
pub fn phase_dir(state_dir: &Path, run_id: &str, phase: DemoPhase) -> PathBuf {
    state_dir.join(run_id).join(phase.as_str())
}

/// `airl-000007.ckpt` for version 7.
pub fn checkpoint_name(version: u64) -> String {
    format!("airl-{version:06}.ckpt")
}

/// The version of a checkpoint file name, `None` for other files.
pub fn parse_checkpoint_name(name: &str) -> Option<u64> {
    let digits = name.strip_prefix("airl-")?.strip_suffix(".ckpt")?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// The checkpoints in a phase folder, oldest first (none when the folder does not exist).
pub fn list_checkpoints(dir: &Path) -> std::io::Result<Vec<(u64, PathBuf)>> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(vec![]),
        Err(e) => return Err(e),
    };
    let mut out = Vec::new();
    for entry in entries {
        let entry = entry?;
        if let Some(v) = entry.file_name().to_str().and_then(parse_checkpoint_name) {
            out.push((v, entry.path()));
        }
    }
    out.sort();
    Ok(out)
}

/// What OpenPhase asks for, after the wire checks (protocol, token, run id, phase, layout-hash
/// syntax).
#[derive(Debug, Clone)]
pub struct OpenRequest {
    pub run_id: String,
    pub phase: DemoPhase,
    pub layout_hash: LayoutHash,
    pub airl: runspec::Airl,
    pub gamma: f64,
    pub seed: u64,
    /// A whole pnp-demos file.
    pub demos: Vec<u8>,
}

/// What OpenPhase answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OpenInfo {
    pub resumed: bool,
    pub reward_net_version: u64,
    pub replay_size: u64,
    pub expert_transitions: u64,
}

/// What a push did.
#[derive(Debug, Clone, PartialEq)]
pub struct PushOutcome {
    /// Generator reward per step of the chunks, in order.
    pub rewards: Vec<f32>,
    pub transitions: u64,
    pub replay_size: u64,
    pub reward_net_version: u64,
}

/// What a discriminator training did.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainOutcome {
    pub reward_net_version: u64,
    pub replay_size: u64,
    /// The last update's diagnostics; `None` when a repeated round was answered from a
    /// checkpoint a restarted service resumed from (the stats were not kept).
    pub stats: Option<DiscStats>,
    pub checkpoint: PathBuf,
}

/// Per step of a chunk, shape `[T]` each: g(s[, a]), h(s), h(s'), f.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Scores {
    pub g: Vec<f32>,
    pub h: Vec<f32>,
    pub h_next: Vec<f32>,
    pub f: Vec<f32>,
}

/// [`DiscStats`] as the name -> value map of `TrainDiscriminatorResponse.stats` (NaN kept).
pub fn disc_stats_map(s: &DiscStats) -> BTreeMap<String, f64> {
    [
        ("disc_loss", s.disc_loss),
        ("disc_acc", s.disc_acc),
        ("disc_acc_expert", s.disc_acc_expert),
        ("disc_acc_gen", s.disc_acc_gen),
        ("disc_entropy", s.disc_entropy),
        ("disc_proportion_expert_pred", s.disc_proportion_expert_pred),
        ("disc_proportion_expert_true", s.disc_proportion_expert_true),
        ("n_expert", s.n_expert),
        ("n_generated", s.n_generated),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

/// The transitions of a chunk as the discriminator sees them
/// ([`Transitions::from_policy_steps`]).
pub fn chunk_transitions(c: &RolloutChunk) -> Transitions {
    let terminated = c.flags.iter().map(|&f| StepFlags(f).has(StepFlags::TERMINATED));
    Transitions::from_policy_steps(c.obs_dim as usize, c.act_dim as usize, &c.obs, &c.actions, &c.next_obs, terminated)
}

/// The expert transitions of a demonstrations file, episode by episode.
pub fn demo_transitions(d: &DemoDataset) -> Transitions {
    let mut t = Transitions::new(d.obs_dim(), d.act_dim());
    for tr in d.transitions() {
        t.push(tr.obs, tr.act, tr.next_obs, tr.done);
    }
    t
}

/// log pi(a|s) of a loaded policy, as `Ppo::log_prob` computes it. shapes: `obs [n*obs_dim],
/// acts [n*act_dim] -> [n]`.
pub fn policy_log_prob(policy: &LoadedActorCritic, obs: &[f32], acts: &[f32]) -> Vec<f32> {
    let n = obs.len() / policy.arch.obs_dim as usize;
    let device = policy.vs.device();
    tch::no_grad(|| {
        let o = flat::rows(obs, n, device);
        let a = flat::rows(acts, n, device);
        let (lp, _) = policy.policy.evaluate_actions(&o, &a);
        Vec::<f32>::try_from(lp.to_device(Device::Cpu).flatten(0, -1)).expect("f32 log-probabilities")
    })
}

fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}



/// One open phase of one run.
pub struct PhaseState {
    pub run_id: String,
    pub phase: DemoPhase,
    /// `<state>/<run_id>/<phase>`.
    pub dir: PathBuf,
    /// The demonstrations' layout (the request's hash matches it).
    pub layout: ObsLayout,
    pub layout_hash: LayoutHash,
    pub act_dim: usize,
    pub airl: Airl,
    /// Trained reward nets so far (0: none).
    pub reward_net_version: u64,
    /// Whether the state came from a checkpoint.
    pub resumed: bool,
    /// The newest reward net as a weight blob (`None` before version 1).
    pub reward_blob: Option<Vec<u8>>,
    demos_sha256: String,
    /// Set when a failed call left the in-memory state behind the last checkpoint; the server
    /// then closes the phase (a reopen resumes from the checkpoint).
    broken: Option<String>,
    /// The last push's round and answer, and the last training's: a call repeating the round
    /// (a retry whose answer was lost) is answered again without being done twice.
    last_push: Option<(u64, PushOutcome)>,
    last_train: Option<(u64, TrainOutcome)>,
}

impl PhaseState {
    /// Opens a phase: checks the demonstrations against the request, then resumes from the
    /// newest usable checkpoint in the phase's folder or starts fresh with `req.seed`.
    pub fn open(state_dir: &Path, req: &OpenRequest, device: Device) -> Result<PhaseState, Refusal> {
        check_run_id(&req.run_id)?;
        let key = req.phase.as_str();
        let demos = DemoDataset::from_bytes(&req.demos, Path::new("(OpenPhase demos)"), None)
            .map_err(|e| Refusal::invalid(format!("phase `{key}`: demonstrations refused: {e}")))?;
        let meta = demos.meta();
        if meta.phase != req.phase {
            return Err(Refusal::invalid(format!("the demonstrations are of phase `{}`, the request opens phase `{key}`", meta.phase)));
        }
        let layout = meta.layout.clone();
        let demos_hash = LayoutHash::from_hex(&layout.hash()).map_err(|e| Refusal::internal(e.to_string()))?;
        if demos_hash != req.layout_hash {
            return Err(Refusal::precondition(format!(
                "observation layout hash mismatch: the request says {}, the demonstrations were recorded with {} (layout `{}`, {} features)",
                req.layout_hash,
                demos_hash,
                layout.name,
                layout.dim()
            )));
        }
        if layout.dim() > u16::MAX as usize || meta.act_dim > u16::MAX as usize {
            return Err(Refusal::invalid(format!("obs_dim {} / act_dim {} exceed what a rollout chunk can carry", layout.dim(), meta.act_dim)));
        }
        let config = airl_config_from_spec(&req.airl, layout.dim(), meta.act_dim, req.gamma).map_err(Refusal::invalid)?;
        let expert = demo_transitions(&demos);
        if expert.len() < config.demo_batch_size {
            return Err(Refusal::invalid(format!(
                "phase `{key}`: the demonstrations hold {} transitions, fewer than `airl.demo_batch_size` = {}",
                expert.len(),
                config.demo_batch_size
            )));
        }
        let dir = phase_dir(state_dir, &req.run_id, req.phase);
        let checkpoints = list_checkpoints(&dir).map_err(|e| Refusal::internal(format!("listing checkpoints in {}: {e}", dir.display())))?;
        let mut trained_round = None;
        let (airl, version, resumed) = if checkpoints.is_empty() {
            let airl = Airl::new(config, vec![(key.to_string(), expert)], req.seed, device).map_err(|e| Refusal::invalid(format!("{e:#}")))?;
            (airl, 0, false)
        } else {
            let (airl, version, round) = resume(&dir, &checkpoints, &layout, key, &expert, device)?;
            trained_round = round;
            if airl.config != config {
                return Err(Refusal::precondition(format!(
                    "phase `{key}` of run `{}`: the checkpoint (reward net v{version}) was trained with AIRL settings {}, the request asks for {}",
                    req.run_id,
                    serde_json::to_string(&airl.config).unwrap_or_default(),
                    serde_json::to_string(&config).unwrap_or_default()
                )));
            }
            (airl, version, true)
        };
        let demos_path = dir.join(DEMOS_FILE);
        if std::fs::read(&demos_path).ok().as_deref() != Some(&req.demos[..]) {
            pnp_common::write_atomic(&demos_path, &req.demos).map_err(|e| Refusal::write(&e, e.to_string()))?;
        }
        let mut state = PhaseState {
            run_id: req.run_id.clone(),
            phase: req.phase,
            dir,
            layout,
            layout_hash: req.layout_hash,
            act_dim: meta.act_dim,
            airl,
            reward_net_version: version,
            resumed,
            reward_blob: None,
            demos_sha256: sha256_hex(&req.demos),
            broken: None,
            last_push: None,
            last_train: None,
        };
        if let Some(round) = trained_round {
            let checkpoint = state.dir.join(checkpoint_name(version));
            state.last_train = Some((round, TrainOutcome { reward_net_version: version, replay_size: state.replay_size(), stats: None, checkpoint }));
        }
        if version > 0 {
            state.reward_blob = Some(state.encode_reward_blob()?);
        }
        Ok(state)
    }

    /// A reopen in the same process: a no-op when the request matches the open state, a
    /// refusal naming the difference otherwise.
    pub fn check_reopen(&self, req: &OpenRequest) -> Result<(), Refusal> {
        let key = self.phase.as_str();
        if req.layout_hash != self.layout_hash {
            return Err(Refusal::precondition(format!(
                "observation layout hash mismatch: phase `{key}` of run `{}` is open with {}, the request says {}",
                self.run_id, self.layout_hash, req.layout_hash
            )));
        }
        let config = airl_config_from_spec(&req.airl, self.layout.dim(), self.act_dim, req.gamma).map_err(Refusal::invalid)?;
        if config != self.airl.config {
            return Err(Refusal::precondition(format!(
                "phase `{key}` of run `{}` is open with AIRL settings {}, the request asks for {}",
                self.run_id,
                serde_json::to_string(&self.airl.config).unwrap_or_default(),
                serde_json::to_string(&config).unwrap_or_default()
            )));
        }
        if sha256_hex(&req.demos) != self.demos_sha256 {
            return Err(Refusal::precondition(format!("phase `{key}` of run `{}` is open with other demonstrations (SHA-256 differs)", self.run_id)));
        }
        Ok(())
    }

    pub fn info(&self) -> OpenInfo {
        let p = self.airl.phase(self.phase.as_str()).expect("the phase's own discriminator");
        OpenInfo {
            resumed: self.resumed,
            reward_net_version: self.reward_net_version,
            replay_size: p.replay.len() as u64,
            expert_transitions: p.expert.len() as u64,
        }
    }

    pub fn replay_size(&self) -> u64 {
        self.airl.phase(self.phase.as_str()).map(|p| p.replay.len() as u64).unwrap_or(0)
    }

    /// Why the state must be dropped, if a failed call left it inconsistent with its checkpoint.
    pub fn broken(&self) -> Option<&str> {
        self.broken.as_deref()
    }

    /// What the phase's chunks must look like.
    pub fn chunk_expect(&self) -> ChunkExpect {
        ChunkExpect::new(self.layout_hash, self.layout.dim() as u16, self.act_dim as u16)
    }

    /// Decodes a policy weight blob (kind POLICY, this phase's layout) and its actor-critic net.
    pub fn load_policy(&self, blob: &[u8]) -> Result<LoadedActorCritic, Refusal> {
        let view = WeightBlobView::decode(blob, &WeightExpect::new(NetKind::Policy, self.layout_hash)).map_err(|e| match e {
            WeightError::LayoutMismatch { .. } => Refusal::precondition(format!("policy blob refused: {e}")),
            _ => Refusal::invalid(format!("policy blob refused ({}): {e}", e.kind())),
        })?;
        let device = self.airl.device;
        let policy = load_actor_critic_bytes(std::path::Path::new("policy weight blob"), view.payload, &self.layout, device).map_err(|e| match e {
            NetFileError::Layout { .. } => Refusal::precondition(format!("policy blob v{}: {e}", view.version)),
            _ => Refusal::invalid(format!("policy blob v{}: {e}", view.version)),
        })?;
        if policy.arch.act_dim as usize != self.act_dim {
            return Err(Refusal::precondition(format!(
                "policy blob v{}: the policy has act_dim {}, phase `{}` has {}",
                view.version,
                policy.arch.act_dim,
                self.phase.as_str(),
                self.act_dim
            )));
        }
        Ok(policy)
    }

    /// Labels each chunk's transitions with the generator reward under the current
    /// discriminator, then adds them to the replay buffer, chunk by chunk.
    /// `round` (0: none): a push repeating the last push's round adds nothing and gets its
    /// answer.
    pub fn push(&mut self, policy: &LoadedActorCritic, chunks: &[RolloutChunk], round: u64) -> Result<PushOutcome, Refusal> {
        if let Some((r, out)) = &self.last_push
            && round != 0
            && *r == round
        {
            tracing::info!(run_id = %self.run_id, phase = self.phase.as_str(), round, "a repeated push: answered again, nothing added");
            return Ok(out.clone());
        }
        let key = self.phase.as_str();
        let lp = |o: &[f32], a: &[f32]| policy_log_prob(policy, o, a);
        let mut rewards = Vec::with_capacity(chunks.iter().map(RolloutChunk::t_steps).sum());
        for (i, c) in chunks.iter().enumerate() {
            let t = chunk_transitions(c);
            let r = self.airl.generator_rewards(key, &t, &lp);
            let stored = r.and_then(|r| self.airl.store_gen(key, &t).map(|()| r));
            match stored {
                Ok(r) => rewards.extend_from_slice(&r),
                Err(e) => {
                    if i > 0 {
                        self.broken = Some(format!("a push failed after storing {i} of its chunks"));
                    }
                    return Err(Refusal::internal(format!("phase `{key}`: labelling chunk {i} failed: {e:#}")));
                }
            }
        }
        let out = PushOutcome { transitions: rewards.len() as u64, rewards, replay_size: self.replay_size(), reward_net_version: self.reward_net_version };
        self.last_push = (round != 0).then(|| (round, out.clone()));
        Ok(out)
    }

    /// `n_disc_updates_per_round` discriminator updates, then a checkpoint of the next version
    /// (written once, atomically; the older ones beyond [`CHECKPOINTS_KEPT`] deleted) and the
    /// next reward-net blob.
    /// `round` (0: none): a call repeating the last training's round (also one a checkpoint
    /// holds, after a restart) trains nothing and gets its answer.
    pub fn train(&mut self, policy: &LoadedActorCritic, round: u64) -> Result<TrainOutcome, Refusal> {
        if let Some((r, out)) = &self.last_train
            && round != 0
            && *r == round
        {
            tracing::info!(run_id = %self.run_id, phase = self.phase.as_str(), round, version = out.reward_net_version, "a repeated training round: answered again, nothing trained");
            return Ok(out.clone());
        }
        let key = self.phase.as_str().to_string();
        let need = self.airl.config.demo_batch_size as u64;
        let have = self.replay_size();
        if have < need {
            return Err(Refusal::precondition(format!(
                "phase `{key}` of run `{}`: the replay buffer holds {have} generator transitions, fewer than `airl.demo_batch_size` = {need}; push samples first",
                self.run_id
            )));
        }
        let lp = |o: &[f32], a: &[f32]| policy_log_prob(policy, o, a);
        let mut stats = DiscStats::default();
        for _ in 0..self.airl.config.n_disc_updates_per_round {
            match self.airl.train_disc(&key, &lp) {
                Ok(s) => stats = s,
                Err(e) => return Err(self.break_with(format!("phase `{key}`: discriminator update failed: {e:#}"))),
            }
        }
        let version = self.reward_net_version + 1;
        let extra = BTreeMap::from([(VERSION_TENSOR.to_string(), Tensor::from_slice(&[version as i64])), (ROUND_TENSOR.to_string(), Tensor::from_slice(&[round as i64]))]);
        let bytes = match self.airl.checkpoint_bytes(&self.layout, extra) {
            Ok(b) => b,
            Err(e) => return Err(self.break_with(format!("phase `{key}`: encoding checkpoint v{version} failed: {e:#}"))),
        };
        let path = self.dir.join(checkpoint_name(version));
        if path.exists() {
            return Err(self.break_with(format!("checkpoint {} already exists; checkpoints are written once", path.display())));
        }
        if let Err(e) = pnp_common::write_atomic(&path, &bytes) {
            let broken = self.break_with(format!("phase `{key}`: {e}"));
            return Err(Refusal { code: Refusal::write(&e, "").code, ..broken });
        }
        self.reward_net_version = version;
        self.resumed = false;
        match self.encode_reward_blob() {
            Ok(blob) => self.reward_blob = Some(blob),
            Err(e) => return Err(self.break_with(e.message)),
        }
        self.prune();
        let out = TrainOutcome { reward_net_version: version, replay_size: self.replay_size(), stats: Some(stats), checkpoint: path };
        self.last_train = (round != 0).then(|| (round, out.clone()));
        Ok(out)
    }

    /// g, h(s), h(s') and f of each step of a chunk under the current reward net.
    pub fn score(&mut self, c: &RolloutChunk) -> Result<Scores, Refusal> {
        let t = chunk_transitions(c);
        let n = t.len();
        if n == 0 {
            return Ok(Scores::default());
        }
        let device = self.airl.device;
        let p = self.airl.phase_mut(self.phase.as_str()).map_err(|e| Refusal::internal(format!("{e:#}")))?;
        let (obs, acts, next_obs) = (flat::rows(&t.obs, n, device), flat::rows(&t.acts, n, device), flat::rows(&t.next_obs, n, device));
        let dones = Tensor::from_slice(&t.dones).to_device(device);
        let net = &mut p.reward_net;
        Ok(tch::no_grad(|| Scores {
            g: flat::to_vec(&net.g(&obs, &acts)),
            h: flat::to_vec(&net.h(&obs)),
            h_next: flat::to_vec(&net.h(&next_obs)),
            f: flat::to_vec(&net.f(&obs, &acts, &next_obs, &dones, false)),
        }))
    }

    /// The reward net of the current version as a weight blob: kind REWARD_PICK/PLACE, the
    /// payload the bytes `Airl::save_reward_net` writes.
    fn encode_reward_blob(&self) -> Result<Vec<u8>, Refusal> {
        let p = self.airl.phase(self.phase.as_str()).map_err(|e| Refusal::internal(format!("{e:#}")))?;
        let payload = encode_net(NET_REWARD, &p.reward_net.arch, &self.layout, &p.vs);
        weights::encode(super::reward_net_kind(self.phase), self.layout_hash, self.reward_net_version, &payload)
            .map_err(|e| Refusal::internal(format!("encoding reward net v{}: {e}", self.reward_net_version)))
    }

    fn break_with(&mut self, why: String) -> Refusal {
        let message = format!(
            "{why}; the phase was closed, reopen it to resume from reward net v{} on disk",
            self.reward_net_version
        );
        self.broken = Some(why);
        Refusal::internal(message)
    }

    fn prune(&self) {
        let Ok(all) = list_checkpoints(&self.dir) else { return };
        let n = all.len().saturating_sub(CHECKPOINTS_KEPT);
        for (_, path) in &all[..n] {
            if let Err(e) = std::fs::remove_file(path) {
                tracing::warn!(path = %path.display(), error = %e, "could not delete an old AIRL checkpoint");
            }
        }
    }
}

/// Loads the newest usable checkpoint: each is tried newest first; one that does not load
/// (damaged, or its stored version disagrees with its name) is reported and the one before it
/// tried. Unusable checkpoints newer than the one used are renamed aside
/// (`*.ckpt.unusable-<ms>`), so the next version's name stays free (checkpoints are written
/// once). None usable: refused, naming every file and its error.
fn resume(dir: &Path, checkpoints: &[(u64, PathBuf)], layout: &ObsLayout, key: &str, expert: &Transitions, device: Device) -> Result<(Airl, u64, Option<u64>), Refusal> {
    let mut failures: Vec<(PathBuf, String)> = Vec::new();
    for (version, path) in checkpoints.iter().rev() {
        let loaded = std::fs::read(path)
            .map_err(|e| format!("reading: {e}"))
            .and_then(|bytes| Airl::load_checkpoint_bytes(path, &bytes, layout, vec![(key.to_string(), expert.clone())], device).map_err(|e| format!("{e:#}")))
            .and_then(|(airl, extra)| {
                let stored = extra.get(VERSION_TENSOR).map(|t| t.int64_value(&[0]));
                let round = extra.get(ROUND_TENSOR).map(|t| t.int64_value(&[0]) as u64).filter(|&r| r != 0);
                match stored {
                    Some(v) if v == *version as i64 => Ok((airl, round)),
                    Some(v) => Err(format!("holds reward net version {v}, its name says {version}")),
                    None => Err(format!("has no `{VERSION_TENSOR}`")),
                }
            });
        match loaded {
            Ok((airl, round)) => {
                for (bad, _) in &failures {
                    let ms = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis()).unwrap_or(0);
                    let aside = bad.with_extension(format!("ckpt.unusable-{ms}"));
                    if let Err(e) = std::fs::rename(bad, &aside) {
                        tracing::warn!(path = %bad.display(), error = %e, "could not move an unusable AIRL checkpoint aside");
                    }
                }
                tracing::info!(path = %path.display(), version, "resumed AIRL phase from checkpoint");
                return Ok((airl, *version, round));
            }
            Err(why) => {
                tracing::warn!(path = %path.display(), error = %why, "AIRL checkpoint unusable; trying the previous one");
                failures.push((path.clone(), why));
            }
        }
    }
    let list: Vec<String> = failures.iter().map(|(p, why)| format!("{}: {why}", p.display())).collect();
    Err(Refusal::precondition(format!(
        "phase `{key}`: no usable checkpoint in {} (refusing to start over next to them): {}",
        dir.display(),
        list.join("; ")
    )))
}
