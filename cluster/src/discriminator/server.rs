//! The tonic server of `pnp.v1.DiscriminatorService` (with gRPC health and reflection).
//!
//! - Every request: `protocol_version` checked (FAILED_PRECONDITION naming both versions), the
//!   bearer token when one is configured (UNAUTHENTICATED otherwise), the run id and the phase.
//! - One [`PhaseState`] per (run id, phase) behind its own mutex: calls on one phase run one at a
//!   time, calls on different phases in parallel. Torch work runs on tokio's blocking pool, never
//!   on a worker thread. A call that fails half-way (a disk error while checkpointing, a panic in
//!   torch) closes the phase; the next OpenPhase resumes it from its newest checkpoint.
//! - PushGeneratorSamples reads the whole stream first (decoding and validating each chunk as
//!   it arrives, the policy blob as soon as the first message is in), then labels and stores
//!   all accepted chunks in one go under the phase's lock: a push that breaks off stores
//!   nothing, and all its rewards come from one discriminator.
//! - Reward nets are published on a `watch` channel per phase: GetRewardNet reads it,
//!   WatchRewardNet streams it (a slow reader skips versions).
//! - Limits: 64 MiB messages both ways, 8 MiB HTTP/2 windows, TCP_NODELAY on every accepted
//!   socket, at most [`MAX_PUSH_BYTES`] of chunks per push.
//!
//! The server owns its tokio runtime; do not start, wait on or shut it down from inside another
//! runtime.

use pnp_proto::guard::{check_auth, check_protocol};
use std::collections::{BTreeMap, HashMap};
use std::net::SocketAddr;
use std::panic::AssertUnwindSafe;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;
use bytes::Bytes;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::transport::Server;
use tonic::{Request, Response, Status, Streaming};

use super::state::{check_run_id, disc_stats_map, OpenRequest, PhaseState, Refusal, RefusalCode};
use super::{net_kind_to_proto, phase_from_proto};
use pnp_common::DemoPhase;
use pnp_common::runspec;
use pnp_proto::v1::discriminator_service_server::{DiscriminatorService, DiscriminatorServiceServer};
use pnp_proto::v1::{self as pb};
use pnp_proto::{ChunkError, LayoutHash, RolloutChunk, MAX_GRPC_MESSAGE_BYTES, PROTOCOL_VERSION};

/// HTTP/2 stream and connection windows: 8 MiB (as the actor service).
pub const HTTP2_WINDOW_BYTES: u32 = 8 << 20;
/// Most chunk bytes one PushGeneratorSamples call may carry (RESOURCE_EXHAUSTED beyond).
pub const MAX_PUSH_BYTES: usize = 512 << 20;

/// Where and how the service runs.
#[derive(Debug, Clone)]
pub struct DiscServerOptions {
    /// Address to bind (port 0: any free port; see [`DiscServer::local_addr`]).
    pub listen: SocketAddr,
    /// The root of the phases' folders (`<state>/<run_id>/<phase>/`); created if missing.
    pub state_dir: PathBuf,
    /// Required bearer token (`authorization: Bearer <token>`), if any.
    pub token: Option<String>,
    /// Where the reward nets live and train.
    pub device: tch::Device,
    /// Serve TLS with this identity (the learner then connects with `https://` and the CA).
    pub tls: Option<tonic::transport::ServerTlsConfig>,
}

/// The service's counters, as plain atomics (see [`DiscServer::stats`] for a snapshot).
#[derive(Debug, Default)]
pub struct DiscCounters {
    pub chunks_accepted: AtomicU64,
    pub transitions_accepted: AtomicU64,
    /// PushGeneratorSamples calls that stored their chunks.
    pub pushes: AtomicU64,
    /// TrainDiscriminator calls that trained and checkpointed.
    pub trainings: AtomicU64,
    /// Discriminator updates (gradient steps) of those trainings.
    pub updates: AtomicU64,
    /// Refused chunks by [`ChunkError::kind`].
    chunks_refused: Mutex<BTreeMap<String, u64>>,
}

impl DiscCounters {
    fn refuse(&self, kind: &str) {
        *self.chunks_refused.lock().unwrap_or_else(|e| e.into_inner()).entry(kind.to_string()).or_default() += 1;
    }

    /// A snapshot.
    pub fn snapshot(&self) -> DiscServerStats {
        DiscServerStats {
            chunks_accepted: self.chunks_accepted.load(Ordering::Relaxed),
            transitions_accepted: self.transitions_accepted.load(Ordering::Relaxed),
            chunks_refused: self.chunks_refused.lock().unwrap_or_else(|e| e.into_inner()).clone(),
            pushes: self.pushes.load(Ordering::Relaxed),
            trainings: self.trainings.load(Ordering::Relaxed),
            updates: self.updates.load(Ordering::Relaxed),
        }
    }
}

/// The counters at one moment.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DiscServerStats {
    pub chunks_accepted: u64,
    pub transitions_accepted: u64,
    /// Refused chunks by error kind (`checksum`, `non_finite`, `layout_hash`, ...).
    pub chunks_refused: BTreeMap<String, u64>,
    pub pushes: u64,
    pub trainings: u64,
    pub updates: u64,
}

impl DiscServerStats {
    pub fn chunks_refused_total(&self) -> u64 {
        self.chunks_refused.values().sum()
    }
}

/// The metadata key that marks a refusal's kind where its code alone is ambiguous.
pub const FAULT_HEADER: &str = "pnp-fault";
/// [`FAULT_HEADER`]'s value on a call for a phase this server does not hold open (it never was,
/// or the server restarted since): the caller opens it again, unlike the other
/// `FailedPrecondition` refusals (a layout mismatch), which no retry mends.
pub const PHASE_NOT_OPEN: &str = "phase-not-open";

/// The one place where refusals become gRPC statuses.
fn status(r: Refusal) -> Status {
    match r.code {
        RefusalCode::InvalidArgument => Status::invalid_argument(r.message),
        RefusalCode::FailedPrecondition => Status::failed_precondition(r.message),
        RefusalCode::NotFound => Status::not_found(r.message),
        RefusalCode::ResourceExhausted => Status::resource_exhausted(r.message),
        RefusalCode::Internal => Status::internal(r.message),
        RefusalCode::Storage(fault) => {
            // gRPC's code for "the entire file system is out of space", marked so that a
            // client tells it from an oversized push.
            let mut s = Status::resource_exhausted(r.message);
            s.metadata_mut().insert(FAULT_HEADER, tonic::metadata::MetadataValue::from_static(fault.as_str()));
            s
        }
    }
}

fn check_phase(v: i32) -> Result<DemoPhase, Status> {
    phase_from_proto(v).ok_or_else(|| Status::invalid_argument(format!("phase {v} is not an AIRL phase (expected AIRL_PHASE_PICK = 1 or AIRL_PHASE_PLACE = 2)")))
}

fn check_layout_hash(hex: &str) -> Result<LayoutHash, Status> {
    LayoutHash::from_hex(hex).map_err(|e| Status::invalid_argument(e.to_string()))
}

type Key = (String, DemoPhase);

/// One phase's slot: its state (None until opened, or after a failed call closed it) and its
/// published reward net.
struct PhaseCell {
    state: Mutex<Option<PhaseState>>,
    open: AtomicBool,
    reward: watch::Sender<Option<pb::WeightBlob>>,
}

impl PhaseCell {
    fn publish(&self, s: &PhaseState) {
        let msg = s.reward_blob.as_ref().map(|blob| pb::WeightBlob {
            kind: net_kind_to_proto(super::reward_net_kind(s.phase)) as i32,
            version: s.reward_net_version,
            layout_hash: s.layout_hash.to_string(),
            blob: Bytes::copy_from_slice(blob),
        });
        self.reward.send_replace(msg);
    }
}

struct Shared {
    state_dir: PathBuf,
    device: tch::Device,
    token: Option<String>,
    phases: Mutex<HashMap<Key, Arc<PhaseCell>>>,
    counters: Arc<DiscCounters>,
    shutdown: watch::Receiver<bool>,
}

impl Shared {
    /// The cell of an opened phase; FAILED_PRECONDITION when OpenPhase has not been called.
    fn cell(&self, run_id: &str, phase: DemoPhase) -> Result<Arc<PhaseCell>, Status> {
        check_run_id(run_id).map_err(status)?;
        let cell = self.phases.lock().unwrap_or_else(|e| e.into_inner()).get(&(run_id.to_string(), phase)).cloned();
        match cell {
            Some(c) if c.open.load(Ordering::Acquire) => Ok(c),
            _ => Err(not_open(run_id, phase)),
        }
    }

    fn cell_or_insert(&self, run_id: &str, phase: DemoPhase) -> Arc<PhaseCell> {
        let mut phases = self.phases.lock().unwrap_or_else(|e| e.into_inner());
        let cell = phases.entry((run_id.to_string(), phase)).or_insert_with(|| {
            Arc::new(PhaseCell { state: Mutex::new(None), open: AtomicBool::new(false), reward: watch::channel(None).0 })
        });
        Arc::clone(cell)
    }
}

fn not_open(run_id: &str, phase: DemoPhase) -> Status {
    let mut s = Status::failed_precondition(format!("phase `{}` of run `{run_id}` is not open: call OpenPhase first", phase.as_str()));
    s.metadata_mut().insert(FAULT_HEADER, tonic::metadata::MetadataValue::from_static(PHASE_NOT_OPEN));
    s
}

/// Runs `f` on the phase's state on the blocking pool, under the phase's lock. A call that
/// leaves the state broken (or panics) closes the phase.
async fn on_phase<T, F>(cell: Arc<PhaseCell>, run_id: &str, phase: DemoPhase, f: F) -> Result<T, Status>
where
    T: Send + 'static,
    F: FnOnce(&mut PhaseState, &PhaseCell) -> Result<T, Refusal> + Send + 'static,
{
    let not_open = not_open(run_id, phase);
    let joined = tokio::task::spawn_blocking(move || {
        let mut guard = cell.state.lock().unwrap_or_else(|e| e.into_inner());
        let Some(state) = guard.as_mut() else { return Err(not_open) };
        let r = std::panic::catch_unwind(AssertUnwindSafe(|| f(state, &cell)));
        let closed_because = match &r {
            Err(_) => Some("a call panicked".to_string()),
            Ok(_) => state.broken().map(str::to_string),
        };
        if let Some(why) = closed_because {
            tracing::error!(run_id = %state.run_id, phase = state.phase.as_str(), why = %why, "closing the AIRL phase; reopen to resume from its checkpoint");
            cell.open.store(false, Ordering::Release);
            *guard = None;
        }
        match r {
            Ok(r) => r.map_err(status),
            Err(_) => Err(Status::internal("the discriminator failed (panic) on this call; the phase was closed, reopen it to resume from its checkpoint")),
        }
    })
    .await;
    joined.map_err(|e| Status::internal(format!("discriminator task failed: {e}")))?
}

struct Svc {
    shared: Arc<Shared>,
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl DiscriminatorService for Svc {
    async fn open_phase(&self, req: Request<pb::OpenPhaseRequest>) -> Result<Response<pb::OpenPhaseResponse>, Status> {
        check_auth(&self.shared.token, &req)?;
        let r = req.into_inner();
        check_protocol(r.protocol_version)?;
        check_run_id(&r.run_id).map_err(status)?;
        let phase = check_phase(r.phase)?;
        let layout_hash = check_layout_hash(&r.layout_hash)?;
        let airl: runspec::Airl = serde_json::from_str(&r.airl_json)
            .map_err(|e| Status::invalid_argument(format!("`airl_json` is not a valid `[airl]` section: {e}")))?;
        let open = OpenRequest { run_id: r.run_id.clone(), phase, layout_hash, airl, gamma: r.gamma, seed: r.seed, demos: r.demos.to_vec() };
        let cell = self.shared.cell_or_insert(&r.run_id, phase);
        let (state_dir, device) = (self.shared.state_dir.clone(), self.shared.device);
        let info = tokio::task::spawn_blocking(move || {
            let mut guard = cell.state.lock().unwrap_or_else(|e| e.into_inner());
            if let Some(s) = guard.as_ref() {
                s.check_reopen(&open)?;
                return Ok(s.info());
            }
            let s = std::panic::catch_unwind(AssertUnwindSafe(|| PhaseState::open(&state_dir, &open, device)))
                .unwrap_or_else(|_| Err(Refusal::internal("opening the phase panicked")))?;
            let info = s.info();
            tracing::info!(run_id = %s.run_id, phase = s.phase.as_str(), resumed = info.resumed, version = info.reward_net_version, replay = info.replay_size, "AIRL phase open");
            cell.publish(&s);
            *guard = Some(s);
            cell.open.store(true, Ordering::Release);
            Ok(info)
        })
        .await
        .map_err(|e| Status::internal(format!("discriminator task failed: {e}")))?
        .map_err(status)?;
        Ok(Response::new(pb::OpenPhaseResponse {
            resumed: info.resumed,
            reward_net_version: info.reward_net_version,
            replay_size: info.replay_size,
            expert_transitions: info.expert_transitions,
        }))
    }

    async fn push_generator_samples(&self, req: Request<Streaming<pb::GeneratorChunk>>) -> Result<Response<pb::PushGeneratorSamplesResponse>, Status> {
        check_auth(&self.shared.token, &req)?;
        let mut inbound = req.into_inner();
        let Some(first) = inbound.message().await? else {
            return Err(Status::invalid_argument("empty PushGeneratorSamples stream: the first message must name the run, the phase and the policy"));
        };
        check_protocol(first.protocol_version)?;
        let run_id = first.run_id.clone();
        let phase = check_phase(first.phase)?;
        let cell = self.shared.cell(&run_id, phase)?;
        let blob = first.policy_blob.clone();
        let (policy, expect) = on_phase(Arc::clone(&cell), &run_id, phase, move |s, _| Ok((s.load_policy(&blob)?, s.chunk_expect()))).await?;

        let counters = &self.shared.counters;
        let mut chunks: Vec<RolloutChunk> = Vec::new();
        let (mut refused, mut first_error, mut bytes_in) = (0u64, String::new(), 0usize);
        let mut take = |index: usize, bytes: &[u8]| {
            match RolloutChunk::decode(bytes, &expect) {
                Ok(c) => chunks.push(c),
                Err(e) => {
                    refused += 1;
                    counters.refuse(e.kind());
                    if first_error.is_empty() {
                        first_error = format!("message {index}: chunk refused ({}): {e}", e.kind());
                    }
                }
            }
        };
        if !first.chunk.is_empty() {
            bytes_in += first.chunk.len();
            take(0, &first.chunk);
        }
        let mut index = 0usize;
        while let Some(msg) = inbound.message().await? {
            index += 1;
            check_protocol(msg.protocol_version)?;
            if (!msg.run_id.is_empty() && msg.run_id != run_id) || (msg.phase != 0 && msg.phase != first.phase) {
                return Err(Status::invalid_argument(format!(
                    "message {index} names run `{}` phase {}, the stream was opened for run `{run_id}` phase `{}`",
                    msg.run_id,
                    msg.phase,
                    phase.as_str()
                )));
            }
            bytes_in += msg.chunk.len();
            if bytes_in > MAX_PUSH_BYTES {
                return Err(Status::resource_exhausted(format!("a push may carry at most {MAX_PUSH_BYTES} bytes of chunks; split it")));
            }
            take(index, &msg.chunk);
        }
        let n_chunks = chunks.len() as u64;
        let round = first.round;
        let out = on_phase(cell, &run_id, phase, move |s, _| {
            if s.chunk_expect() != expect {
                return Err(Refusal::precondition("the phase was reopened with another layout while the push was read"));
            }
            s.push(&policy, &chunks, round)
        })
        .await?;
        counters.pushes.fetch_add(1, Ordering::Relaxed);
        counters.chunks_accepted.fetch_add(n_chunks, Ordering::Relaxed);
        counters.transitions_accepted.fetch_add(out.transitions, Ordering::Relaxed);
        Ok(Response::new(pb::PushGeneratorSamplesResponse {
            chunks_accepted: n_chunks,
            transitions_accepted: out.transitions,
            chunks_refused: refused,
            first_error,
            replay_size: out.replay_size,
            rewards: out.rewards,
            reward_net_version: out.reward_net_version,
        }))
    }

    async fn train_discriminator(&self, req: Request<pb::TrainDiscriminatorRequest>) -> Result<Response<pb::TrainDiscriminatorResponse>, Status> {
        check_auth(&self.shared.token, &req)?;
        let r = req.into_inner();
        check_protocol(r.protocol_version)?;
        let phase = check_phase(r.phase)?;
        let cell = self.shared.cell(&r.run_id, phase)?;
        let (blob, round) = (r.policy_blob, r.round);
        let (out, n_updates) = on_phase(cell, &r.run_id, phase, move |s, cell| {
            let policy = s.load_policy(&blob)?;
            let out = s.train(&policy, round)?;
            cell.publish(s);
            Ok((out, s.airl.config.n_disc_updates_per_round as u64))
        })
        .await?;
        if let Some(st) = &out.stats {
            tracing::info!(run_id = %r.run_id, phase = phase.as_str(), version = out.reward_net_version, disc_loss = st.disc_loss, disc_acc = st.disc_acc, "discriminator trained");
        }
        let counters = &self.shared.counters;
        counters.trainings.fetch_add(1, Ordering::Relaxed);
        counters.updates.fetch_add(n_updates, Ordering::Relaxed);
        Ok(Response::new(pb::TrainDiscriminatorResponse {
            reward_net_version: out.reward_net_version,
            replay_size: out.replay_size,
            stats: out.stats.as_ref().map(disc_stats_map).unwrap_or_default().into_iter().collect(),
        }))
    }

    async fn get_reward_net(&self, req: Request<pb::GetRewardNetRequest>) -> Result<Response<pb::WeightBlob>, Status> {
        check_auth(&self.shared.token, &req)?;
        let r = req.into_inner();
        check_protocol(r.protocol_version)?;
        let phase = check_phase(r.phase)?;
        let want = if r.layout_hash.is_empty() { None } else { Some(check_layout_hash(&r.layout_hash)?) };
        let cell = self.shared.cell(&r.run_id, phase)?;
        let Some(msg) = cell.reward.borrow().clone() else {
            return Err(Status::not_found(format!("phase `{}` of run `{}` has no trained reward net yet (version 0)", phase.as_str(), r.run_id)));
        };
        if let Some(want) = want
            && want.to_string() != msg.layout_hash
        {
            return Err(Status::failed_precondition(format!("observation layout hash mismatch: the request says {want}, the reward net is for {}", msg.layout_hash)));
        }
        Ok(Response::new(msg))
    }

    type WatchRewardNetStream = BoxStream<pb::WeightBlob>;

    async fn watch_reward_net(&self, req: Request<pb::WatchRewardNetRequest>) -> Result<Response<Self::WatchRewardNetStream>, Status> {
        check_auth(&self.shared.token, &req)?;
        let r = req.into_inner();
        check_protocol(r.protocol_version)?;
        let phase = check_phase(r.phase)?;
        let want = if r.layout_hash.is_empty() { None } else { Some(check_layout_hash(&r.layout_hash)?.to_string()) };
        let cell = self.shared.cell(&r.run_id, phase)?;
        let mut rx = cell.reward.subscribe();
        let mut shutdown = self.shared.shutdown.clone();
        let mut have = r.have_version;
        let (tx, out) = mpsc::channel(1);
        tokio::spawn(async move {
            loop {
                let now = rx.borrow_and_update().clone();
                if let Some(w) = now.filter(|w| w.version > have) {
                    have = w.version;
                    let item = match &want {
                        Some(want) if *want != w.layout_hash => {
                            Err(Status::failed_precondition(format!("observation layout hash mismatch: the request says {want}, the reward net is for {}", w.layout_hash)))
                        }
                        _ => Ok(w),
                    };
                    let stop = item.is_err();
                    if tx.send(item).await.is_err() || stop {
                        return;
                    }
                }
                tokio::select! {
                    changed = rx.changed() => if changed.is_err() { return },
                    _ = shutdown.wait_for(|&s| s) => return,
                    _ = tx.closed() => return,
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(out))))
    }

    async fn score_transitions(&self, req: Request<pb::ScoreTransitionsRequest>) -> Result<Response<pb::ScoreTransitionsResponse>, Status> {
        check_auth(&self.shared.token, &req)?;
        let r = req.into_inner();
        check_protocol(r.protocol_version)?;
        let phase = check_phase(r.phase)?;
        let cell = self.shared.cell(&r.run_id, phase)?;
        let chunk = r.chunk;
        let resp = on_phase(cell, &r.run_id, phase, move |s, _| {
            let c = RolloutChunk::decode(&chunk, &s.chunk_expect()).map_err(|e| match e {
                ChunkError::LayoutMismatch { .. } => Refusal::precondition(format!("chunk refused: {e}")),
                _ => Refusal::invalid(format!("chunk refused ({}): {e}", e.kind())),
            })?;
            let sc = s.score(&c)?;
            Ok(pb::ScoreTransitionsResponse {
                versions: Some(pb::Versions {
                    protocol_version: PROTOCOL_VERSION,
                    layout_hash: s.layout_hash.to_string(),
                    policy_version: c.meta.policy_version,
                    reward_net_version: s.reward_net_version,
                }),
                g: sc.g,
                h: sc.h,
                h_next: sc.h_next,
                f: sc.f,
            })
        })
        .await?;
        Ok(Response::new(resp))
    }
}

/// Stops a running [`DiscServer`] from any thread (for example a signal handler's).
#[derive(Clone)]
pub struct DiscShutdown(Arc<watch::Sender<bool>>);

impl DiscShutdown {
    pub fn shutdown(&self) {
        self.0.send_replace(true);
    }
}

/// The discriminator service, serving on its own tokio runtime.
pub struct DiscServer {
    rt: Option<tokio::runtime::Runtime>,
    addr: SocketAddr,
    shared: Arc<Shared>,
    stop: DiscShutdown,
    server: Option<tokio::task::JoinHandle<()>>,
}

impl DiscServer {
    /// Binds `opts.listen` and serves DiscriminatorService, gRPC health (SERVING once bound)
    /// and reflection of pnp.v1 and health.
    pub fn start(opts: DiscServerOptions) -> anyhow::Result<DiscServer> {
        std::fs::create_dir_all(&opts.state_dir).with_context(|| format!("creating the discriminator state folder {}", opts.state_dir.display()))?;
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).thread_name("pnp-disc").enable_all().build().context("starting the discriminator's tokio runtime")?;
        let std_listener = std::net::TcpListener::bind(opts.listen).with_context(|| format!("binding the discriminator service to {}", opts.listen))?;
        std_listener.set_nonblocking(true)?;
        let addr = std_listener.local_addr()?;
        let (stop_tx, stop_rx) = watch::channel(false);
        let shared = Arc::new(Shared {
            state_dir: opts.state_dir,
            device: opts.device,
            token: opts.token,
            phases: Mutex::new(HashMap::new()),
            counters: Arc::new(DiscCounters::default()),
            shutdown: stop_rx.clone(),
        });
        let svc = Svc { shared: Arc::clone(&shared) };
        let server = rt.block_on(async move {
            let listener = tokio::net::TcpListener::from_std(std_listener)?;
            let (health_reporter, health) = tonic_health::server::health_reporter();
            health_reporter.set_serving::<DiscriminatorServiceServer<Svc>>().await;
            let reflection = tonic_reflection::server::Builder::configure()
                .register_encoded_file_descriptor_set(pnp_proto::FILE_DESCRIPTOR_SET)
                .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
                .build_v1()?;
            let disc = DiscriminatorServiceServer::new(svc).max_decoding_message_size(MAX_GRPC_MESSAGE_BYTES).max_encoding_message_size(MAX_GRPC_MESSAGE_BYTES);
            // `Server::tcp_nodelay` applies only to sockets tonic accepts itself: set it on each
            // accepted one here.
            let incoming = tokio_stream::wrappers::TcpListenerStream::new(listener).map(|s| {
                if let Ok(s) = &s {
                    let _ = s.set_nodelay(true);
                }
                s
            });
            let mut stop = stop_rx;
            let mut builder = Server::builder();
            if let Some(tls) = opts.tls {
                builder = builder.tls_config(tls)?;
            }
            let fut = builder
                .initial_stream_window_size(HTTP2_WINDOW_BYTES)
                .initial_connection_window_size(HTTP2_WINDOW_BYTES)
                .tcp_nodelay(true)
                .add_service(health)
                .add_service(reflection)
                .add_service(disc)
                .serve_with_incoming_shutdown(incoming, async move {
                    let _ = stop.wait_for(|&s| s).await;
                });
            Ok::<_, anyhow::Error>(tokio::spawn(async move {
                if let Err(e) = fut.await {
                    tracing::error!(error = %e, "discriminator gRPC server failed");
                }
            }))
        })?;
        tracing::info!(%addr, "discriminator service listening");
        Ok(DiscServer { rt: Some(rt), addr, shared, stop: DiscShutdown(Arc::new(stop_tx)), server: Some(server) })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// A handle that stops the server from another thread.
    pub fn shutdown_handle(&self) -> DiscShutdown {
        self.stop.clone()
    }

    /// The counters now.
    pub fn stats(&self) -> DiscServerStats {
        self.shared.counters.snapshot()
    }

    /// The live counters (for a metrics exporter).
    pub fn counters(&self) -> Arc<DiscCounters> {
        Arc::clone(&self.shared.counters)
    }

    /// Blocks until the server stops (a [`DiscShutdown`] or a fatal server error), then waits
    /// for the calls in flight.
    pub fn wait(mut self) {
        if let (Some(rt), Some(h)) = (self.rt.as_ref(), self.server.take()) {
            let _ = rt.block_on(h);
        }
        self.finish();
    }

    /// Stops accepting calls, lets the ones in flight finish (up to 10 s for the network side;
    /// torch work already running is always waited for, so its checkpoint is complete).
    pub fn shutdown(mut self) {
        self.finish();
    }

    fn finish(&mut self) {
        self.stop.shutdown();
        if let (Some(rt), Some(h)) = (self.rt.as_ref(), self.server.take()) {
            let _ = rt.block_on(async { tokio::time::timeout(Duration::from_secs(10), h).await });
        }
        // Dropping the runtime waits for blocking tasks (torch work) to return.
        drop(self.rt.take());
    }
}

impl Drop for DiscServer {
    fn drop(&mut self) {
        self.finish();
    }
}
