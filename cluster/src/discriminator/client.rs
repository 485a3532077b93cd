//! A blocking client of `pnp.v1.DiscriminatorService` for the learner and tools. It owns a small
//! tokio runtime, so it works from plain threads; do not create, call or drop it from inside
//! another tokio runtime (use `spawn_blocking` there).

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use bytes::Bytes;
use tonic::transport::{Channel, Endpoint};
use tonic::Request;

use super::server::HTTP2_WINDOW_BYTES;
use super::state::Scores;
use super::{phase_to_proto, reward_net_kind};
use pnp_common::DemoPhase;
use pnp_common::runspec;
use pnp_proto::v1::discriminator_service_client::DiscriminatorServiceClient;
use pnp_proto::v1::{self as pb};
use pnp_proto::{LayoutHash, WeightBlobView, WeightExpect, MAX_GRPC_MESSAGE_BYTES, PROTOCOL_VERSION};

/// How long [`DiscClient::connect`] keeps trying.
pub const CONNECT_PATIENCE: Duration = Duration::from_secs(30);

/// The longest any one call may take (a discriminator update at the thesis's sizes takes
/// seconds): past it the call fails with `Cancelled` instead of waiting on a stuck server for
/// ever.
pub const CALL_TIMEOUT: Duration = Duration::from_secs(600);

/// A refused or failed call: the RPC, the gRPC code and the server's message.
#[derive(Debug, Clone, thiserror::Error)]
#[error("discriminator {rpc}: {code:?}: {message}")]
pub struct DiscClientError {
    pub rpc: &'static str,
    pub code: tonic::Code,
    pub message: String,
    /// The discriminator's storage took no more writes (full, read-only, over quota): the
    /// call can be made again once there is room.
    pub storage: Option<pnp_common::atomic_file::StorageFault>,
    /// The server does not hold the phase open (it restarted since `OpenPhase`): open it again.
    pub phase_not_open: bool,
}

impl DiscClientError {
    fn from_status(rpc: &'static str, s: tonic::Status) -> Self {
        let marker = s.metadata().get(super::server::FAULT_HEADER).and_then(|v| v.to_str().ok());
        let storage = marker.and_then(pnp_common::atomic_file::StorageFault::parse);
        let phase_not_open = s.code() == tonic::Code::FailedPrecondition && marker == Some(super::server::PHASE_NOT_OPEN);
        Self { rpc, code: s.code(), message: s.message().to_string(), storage, phase_not_open }
    }
}

/// What OpenPhase answered.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OpenPhaseInfo {
    pub resumed: bool,
    /// Newest reward-net version (0: none trained yet).
    pub reward_net_version: u64,
    pub replay_size: u64,
    pub expert_transitions: u64,
}

/// What PushGeneratorSamples answered.
#[derive(Debug, Clone, PartialEq)]
pub struct PushResult {
    /// Generator reward per accepted step, in push order.
    pub rewards: Vec<f32>,
    /// The reward net the rewards come from.
    pub reward_net_version: u64,
    /// Replay buffer size after the push.
    pub replay_size: u64,
    pub chunks_accepted: u64,
    pub transitions_accepted: u64,
    /// Chunks the server refused (their steps have no rewards).
    pub refused: u64,
    /// The first refusal's error, empty when none.
    pub first_error: String,
}

/// What TrainDiscriminator answered.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainResult {
    /// The reward-net version just trained.
    pub version: u64,
    pub replay_size: u64,
    /// The last update's diagnostics (`disc_loss`, `disc_acc`, ...).
    pub stats: BTreeMap<String, f64>,
}

/// A blocking client of the discriminator service.
pub struct DiscClient {
    rt: tokio::runtime::Runtime,
    client: DiscriminatorServiceClient<Channel>,
    token: Option<String>,
}

impl DiscClient {
    /// Connects to `url` (`http://host:port`), retrying with backoff for up to
    /// [`CONNECT_PATIENCE`] (the service may still be starting).
    pub fn connect(url: &str, token: Option<String>) -> anyhow::Result<DiscClient> {
        Self::connect_tls(url, token, None)
    }

    /// As [`connect`](Self::connect), over TLS when `tls` is given (an `https://` URL; the
    /// server's certificate checked against the CA and the name in `tls`).
    pub fn connect_tls(url: &str, token: Option<String>, tls: Option<tonic::transport::ClientTlsConfig>) -> anyhow::Result<DiscClient> {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).thread_name("pnp-disc-client").enable_all().build()?;
        let mut endpoint = Endpoint::from_shared(url.to_string())
            .map_err(|e| anyhow::anyhow!("discriminator URL `{url}`: {e}"))?
            .initial_stream_window_size(HTTP2_WINDOW_BYTES)
            .initial_connection_window_size(HTTP2_WINDOW_BYTES)
            .tcp_nodelay(true)
            .connect_timeout(Duration::from_secs(5))
            .timeout(CALL_TIMEOUT);
        if let Some(tls) = tls {
            endpoint = endpoint.tls_config(tls).map_err(|e| anyhow::anyhow!("discriminator TLS settings: {e}"))?;
        }
        let deadline = Instant::now() + CONNECT_PATIENCE;
        let mut backoff = Duration::from_millis(50);
        let channel = loop {
            match rt.block_on(endpoint.connect()) {
                Ok(c) => break c,
                Err(e) if Instant::now() + backoff < deadline => {
                    tracing::debug!(%url, error = %e, "discriminator not reachable yet; retrying");
                    std::thread::sleep(backoff);
                    backoff = (backoff * 2).min(Duration::from_secs(2));
                }
                Err(e) => anyhow::bail!("connecting to the discriminator at {url} (tried for {CONNECT_PATIENCE:?}): {e}"),
            }
        };
        let client = DiscriminatorServiceClient::new(channel).max_decoding_message_size(MAX_GRPC_MESSAGE_BYTES).max_encoding_message_size(MAX_GRPC_MESSAGE_BYTES);
        Ok(DiscClient { rt, client, token })
    }

    fn request<T>(&self, msg: T) -> Request<T> {
        let mut req = Request::new(msg);
        if let Some(t) = &self.token
            && let Ok(v) = format!("Bearer {t}").parse()
        {
            req.metadata_mut().insert("authorization", v);
        }
        req
    }

    /// Opens (or reopens) one phase of a run; see `OpenPhase` in `discriminator.proto`.
    #[allow(clippy::too_many_arguments)]
    pub fn open_phase(
        &mut self,
        run_id: &str,
        phase: DemoPhase,
        layout_hash: LayoutHash,
        airl: &runspec::Airl,
        gamma: f64,
        seed: u64,
        demos_file: &[u8],
    ) -> anyhow::Result<OpenPhaseInfo> {
        let msg = pb::OpenPhaseRequest {
            protocol_version: PROTOCOL_VERSION,
            run_id: run_id.to_string(),
            phase: phase_to_proto(phase) as i32,
            layout_hash: layout_hash.to_string(),
            airl_json: serde_json::to_string(airl)?,
            gamma,
            seed,
            demos: Bytes::copy_from_slice(demos_file),
        };
        let req = self.request(msg);
        let mut c = self.client.clone();
        let r = self.rt.block_on(c.open_phase(req)).map_err(|s| DiscClientError::from_status("OpenPhase", s))?.into_inner();
        Ok(OpenPhaseInfo { resumed: r.resumed, reward_net_version: r.reward_net_version, replay_size: r.replay_size, expert_transitions: r.expert_transitions })
    }

    /// Pushes encoded rollout chunks generated by the policy in `policy_blob` (a weight blob of
    /// kind POLICY); the first message carries the run, the phase, the blob, the round and the
    /// first chunk. `round` (0: none) makes a retry of the same round add nothing.
    pub fn push_samples(&mut self, run_id: &str, phase: DemoPhase, policy_blob: &[u8], chunks: &[Vec<u8>], round: u64) -> anyhow::Result<PushResult> {
        let p = phase_to_proto(phase) as i32;
        let mut msgs = Vec::with_capacity(chunks.len().max(1));
        msgs.push(pb::GeneratorChunk {
            protocol_version: PROTOCOL_VERSION,
            phase: p,
            chunk: chunks.first().map(|c| Bytes::copy_from_slice(c)).unwrap_or_default(),
            run_id: run_id.to_string(),
            policy_blob: Bytes::copy_from_slice(policy_blob),
            round,
        });
        for c in chunks.iter().skip(1) {
            msgs.push(pb::GeneratorChunk { protocol_version: PROTOCOL_VERSION, phase: p, chunk: Bytes::copy_from_slice(c), ..Default::default() });
        }
        let req = self.request(tokio_stream::iter(msgs));
        let mut c = self.client.clone();
        let r = self.rt.block_on(c.push_generator_samples(req)).map_err(|s| DiscClientError::from_status("PushGeneratorSamples", s))?.into_inner();
        Ok(PushResult {
            rewards: r.rewards,
            reward_net_version: r.reward_net_version,
            replay_size: r.replay_size,
            chunks_accepted: r.chunks_accepted,
            transitions_accepted: r.transitions_accepted,
            refused: r.chunks_refused,
            first_error: r.first_error,
        })
    }

    /// Trains the phase's discriminator for one round against the generator in `policy_blob`;
    /// `round` (0: none) makes a retry of the same round train nothing.
    pub fn train(&mut self, run_id: &str, phase: DemoPhase, policy_blob: &[u8], round: u64) -> anyhow::Result<TrainResult> {
        let msg = pb::TrainDiscriminatorRequest {
            protocol_version: PROTOCOL_VERSION,
            run_id: run_id.to_string(),
            phase: phase_to_proto(phase) as i32,
            policy_blob: Bytes::copy_from_slice(policy_blob),
            round,
        };
        let req = self.request(msg);
        let mut c = self.client.clone();
        let r = self.rt.block_on(c.train_discriminator(req)).map_err(|s| DiscClientError::from_status("TrainDiscriminator", s))?.into_inner();
        Ok(TrainResult { version: r.reward_net_version, replay_size: r.replay_size, stats: r.stats.into_iter().collect() })
    }

    /// The newest reward net of a phase as `(version, whole weight blob)`, validated (kind,
    /// checksum, the message agreeing with its envelope); `None` before the first is trained.
    pub fn reward_net(&mut self, run_id: &str, phase: DemoPhase) -> anyhow::Result<Option<(u64, Vec<u8>)>> {
        let msg = pb::GetRewardNetRequest { protocol_version: PROTOCOL_VERSION, run_id: run_id.to_string(), phase: phase_to_proto(phase) as i32, layout_hash: String::new() };
        let req = self.request(msg);
        let mut c = self.client.clone();
        let r = match self.rt.block_on(c.get_reward_net(req)) {
            Ok(r) => r.into_inner(),
            Err(s) if s.code() == tonic::Code::NotFound => return Ok(None),
            Err(s) => return Err(DiscClientError::from_status("GetRewardNet", s).into()),
        };
        let layout_hash = LayoutHash::from_hex(&r.layout_hash)?;
        let view = WeightBlobView::decode(&r.blob, &WeightExpect::new(reward_net_kind(phase), layout_hash))
            .map_err(|e| anyhow::anyhow!("GetRewardNet: reward net of phase `{}` refused: {e}", phase.as_str()))?;
        if view.version != r.version {
            anyhow::bail!("GetRewardNet: the blob holds version {}, the message says {}", view.version, r.version);
        }
        Ok(Some((view.version, r.blob.to_vec())))
    }

    /// g, h(s), h(s') and f of each step of an encoded chunk under the current reward net.
    pub fn score(&mut self, run_id: &str, phase: DemoPhase, chunk: &[u8]) -> anyhow::Result<(pb::Versions, Scores)> {
        let msg = pb::ScoreTransitionsRequest { protocol_version: PROTOCOL_VERSION, run_id: run_id.to_string(), phase: phase_to_proto(phase) as i32, chunk: Bytes::copy_from_slice(chunk) };
        let req = self.request(msg);
        let mut c = self.client.clone();
        let r = self.rt.block_on(c.score_transitions(req)).map_err(|s| DiscClientError::from_status("ScoreTransitions", s))?.into_inner();
        Ok((r.versions.unwrap_or_default(), Scores { g: r.g, h: r.h, h_next: r.h_next, f: r.f }))
    }
}
