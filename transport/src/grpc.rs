//! gRPC (tonic) between hosts: the learner serves `pnp.v1.ActorService` (with gRPC health and
//! reflection), actors are its clients.
//!
//! - Chunks: one `StreamRollouts` bidirectional stream per actor. The server decodes and
//!   validates each chunk on arrival and awaits room in the learner's bounded queue
//!   (`queue_chunks`) before reading the next message, so a slow learner stalls the stream
//!   through HTTP/2 flow control (8 MiB windows) and nothing is dropped. Every chunk gets a
//!   [`ChunkAck`](pnp_proto::v1::ChunkAck), refused ones with the decoder's error.
//! - Weights: `SubscribeWeights` server stream fed by a `watch` channel: newest wins.
//! - Limits: 64 MiB messages both ways (tonic's default is 4 MiB); `authorization: Bearer`
//!   token checked when configured.
//!
//! Each end owns a small tokio runtime, so the blocking [`LearnerEnd`]/[`ActorEnd`] API works
//! from plain threads. Do not create, call or drop an end from inside another tokio runtime
//! (its methods and its `Drop` block on their own runtime; use `spawn_blocking`).

use pnp_proto::guard::{check_auth, check_protocol};
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use bytes::Bytes;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::transport::{Channel, Endpoint, Server};
use tonic::{Request, Response, Status, Streaming};

use pnp_proto::v1::actor_service_client::ActorServiceClient;
use pnp_proto::v1::actor_service_server::{ActorService, ActorServiceServer};
use pnp_proto::v1::{self as pb};
use pnp_proto::{ChunkError, ChunkHeader, NetKind, RolloutChunk, WeightBlobView, MAX_GRPC_MESSAGE_BYTES, PROTOCOL_VERSION};

use crate::{ActorEnd, LearnerEnd, ReceivedWeights, StreamSpec, Transport, TransportError, TransportStats};

/// HTTP/2 stream and connection windows: 8 MiB (STACK.md: about 2-3 GB/s for 256 KiB messages
/// on loopback with these; the 64 KiB default is far slower).
pub const HTTP2_WINDOW_BYTES: u32 = 8 << 20;

/// Options of the gRPC transport.
#[derive(Debug, Clone)]
pub struct GrpcOptions {
    /// Chunks decoded and waiting for the learner before the server stops reading.
    pub queue_chunks: usize,
    /// Required bearer token (`authorization: Bearer <token>`), if any.
    pub token: Option<String>,
    /// Tokio worker threads of each end's runtime.
    pub worker_threads: usize,
    /// The learner serves TLS (rustls) with this identity.
    pub server_tls: Option<tonic::transport::ServerTlsConfig>,
    /// Actors connect over TLS with these settings (an `https://` URL).
    pub client_tls: Option<tonic::transport::ClientTlsConfig>,
}

impl Default for GrpcOptions {
    fn default() -> Self {
        Self { queue_chunks: 4, token: None, worker_threads: 1, server_tls: None, client_tls: None }
    }
}

/// The gRPC transport: `addr` is where the learner binds (port 0: any) and, after
/// [`bind_learner`](Transport::bind_learner), where it listens.
#[derive(Debug, Clone)]
pub struct GrpcTransport {
    pub addr: SocketAddr,
    pub spec: StreamSpec,
    pub options: GrpcOptions,
}

impl GrpcTransport {
    pub fn new(addr: SocketAddr, spec: StreamSpec) -> Self {
        Self { addr, spec, options: GrpcOptions::default() }
    }
}

impl Transport for GrpcTransport {
    type Learner = GrpcLearner;
    type Actor = GrpcActor;
    fn bind_learner(&mut self) -> Result<GrpcLearner, TransportError> {
        let l = GrpcLearner::bind(self.addr, self.spec, self.options.clone(), Arc::new(SequentialIds::default()))?;
        self.addr = l.local_addr();
        Ok(l)
    }
    fn connect_actor(&self, actor_id: u32) -> Result<GrpcActor, TransportError> {
        GrpcActor::connect(&format!("http://{}", self.addr), actor_id, self.spec, self.options.clone())
    }
    fn name(&self) -> &'static str {
        "grpc"
    }
}

/// Register and Heartbeat belong to the run's logic (the learner), not to the transport: it
/// plugs in here.
pub trait ActorControl: Send + Sync + 'static {
    fn register(&self, req: pb::RegisterRequest) -> Result<pb::RegisterResponse, Status>;
    fn heartbeat(&self, req: pb::HeartbeatRequest) -> Result<pb::HeartbeatResponse, Status>;
    /// Hands out episode indices (see `ActorService.ClaimEpisodes`); none by default.
    fn claim_episodes(&self, _req: pb::ClaimEpisodesRequest) -> Result<pb::ClaimEpisodesResponse, Status> {
        Ok(pb::ClaimEpisodesResponse { episodes: Vec::new(), finished: true })
    }
}

/// A stand-in [`ActorControl`]: ids in order of registration, always keep running.
#[derive(Default)]
pub struct SequentialIds {
    next: AtomicU64,
}

impl ActorControl for SequentialIds {
    fn register(&self, _req: pb::RegisterRequest) -> Result<pb::RegisterResponse, Status> {
        Ok(pb::RegisterResponse { actor_id: self.next.fetch_add(1, Ordering::Relaxed) as u32, heartbeat_interval_ms: 1000, heartbeat_timeout_ms: 10_000, ..Default::default() })
    }
    fn heartbeat(&self, req: pb::HeartbeatRequest) -> Result<pb::HeartbeatResponse, Status> {
        Ok(pb::HeartbeatResponse { keep_running: true, latest_policy_version: req.policy_version, assignment_epoch: req.assignment_epoch })
    }
}

type ChunkItem = Result<(RolloutChunk, usize), ChunkError>;

#[derive(Clone, Default)]
struct WeightsNow(Option<pb::WeightBlob>);

struct Svc {
    spec: StreamSpec,
    token: Option<String>,
    queue: mpsc::Sender<ChunkItem>,
    weights: watch::Receiver<WeightsNow>,
    control: Arc<dyn ActorControl>,
}



type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl ActorService for Svc {
    async fn register(&self, req: Request<pb::RegisterRequest>) -> Result<Response<pb::RegisterResponse>, Status> {
        check_auth(&self.token, &req)?;
        let r = req.into_inner();
        check_protocol(r.protocol_version)?;
        // An empty hash: the actor takes whatever layout the run uses (it checks the assignment).
        if !r.layout_hash.is_empty() && r.layout_hash != self.spec.layout_hash.to_string() {
            return Err(Status::failed_precondition(format!("observation layout hash {}, the run uses {}", r.layout_hash, self.spec.layout_hash)));
        }
        self.control.register(r).map(Response::new)
    }

    async fn heartbeat(&self, req: Request<pb::HeartbeatRequest>) -> Result<Response<pb::HeartbeatResponse>, Status> {
        check_auth(&self.token, &req)?;
        let r = req.into_inner();
        check_protocol(r.protocol_version)?;
        self.control.heartbeat(r).map(Response::new)
    }

    async fn claim_episodes(&self, req: Request<pb::ClaimEpisodesRequest>) -> Result<Response<pb::ClaimEpisodesResponse>, Status> {
        check_auth(&self.token, &req)?;
        let r = req.into_inner();
        check_protocol(r.protocol_version)?;
        self.control.claim_episodes(r).map(Response::new)
    }

    type StreamRolloutsStream = BoxStream<pb::ChunkAck>;

    async fn stream_rollouts(&self, req: Request<Streaming<pb::RolloutChunk>>) -> Result<Response<Self::StreamRolloutsStream>, Status> {
        check_auth(&self.token, &req)?;
        let mut inbound = req.into_inner();
        let queue = self.queue.clone();
        let expect = self.spec.chunk_expect();
        let (ack_tx, ack_rx) = mpsc::channel::<Result<pb::ChunkAck, Status>>(64);
        tokio::spawn(async move {
            while let Some(msg) = inbound.next().await {
                let msg = match msg {
                    Ok(m) => m,
                    Err(status) => {
                        tracing::debug!(%status, "rollout stream ended with an error");
                        break;
                    }
                };
                let sequence = ChunkHeader::read(&msg.chunk).map(|h| h.sequence).unwrap_or(0);
                let n = msg.chunk.len();
                let decoded = RolloutChunk::decode(&msg.chunk, &expect);
                let ack = match &decoded {
                    Ok(_) => pb::ChunkAck { sequence, accepted: true, ..Default::default() },
                    Err(e) => pb::ChunkAck { sequence, accepted: false, error: e.to_string(), error_kind: e.kind().to_string(), ..Default::default() },
                };
                // Backpressure: wait for room in the learner's queue before reading on.
                if queue.send(decoded.map(|c| (c, n))).await.is_err() {
                    break;
                }
                let depth = (queue.max_capacity() - queue.capacity()) as u32;
                if ack_tx.send(Ok(pb::ChunkAck { queue_depth: depth, ..ack })).await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(ack_rx))))
    }

    type SubscribeWeightsStream = BoxStream<pb::WeightBlob>;

    async fn subscribe_weights(&self, req: Request<pb::SubscribeWeightsRequest>) -> Result<Response<Self::SubscribeWeightsStream>, Status> {
        check_auth(&self.token, &req)?;
        let r = req.into_inner();
        check_protocol(r.protocol_version)?;
        let mut have = r.have_version;
        let mut rx = self.weights.clone();
        let (tx, out) = mpsc::channel(1);
        tokio::spawn(async move {
            loop {
                let now = rx.borrow_and_update().clone();
                if let Some(w) = now.0.filter(|w| w.version > have) {
                    have = w.version;
                    if tx.send(Ok(w)).await.is_err() {
                        return;
                    }
                }
                if rx.changed().await.is_err() {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(out))))
    }
}

fn runtime(workers: usize, name: &str) -> Result<tokio::runtime::Runtime, TransportError> {
    tokio::runtime::Builder::new_multi_thread().worker_threads(workers.max(1)).thread_name(name).enable_all().build().map_err(TransportError::grpc)
}

/// The learner's end over gRPC: a tonic server on its own runtime.
pub struct GrpcLearner {
    rt: tokio::runtime::Runtime,
    addr: SocketAddr,
    spec: StreamSpec,
    queue: mpsc::Receiver<ChunkItem>,
    weights: watch::Sender<WeightsNow>,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    server: Option<tokio::task::JoinHandle<()>>,
    stats: TransportStats,
}

impl GrpcLearner {
    /// Binds `addr` (port 0: any free port) and serves ActorService, gRPC health (reporting
    /// SERVING once bound) and reflection of pnp.v1.
    pub fn bind(addr: SocketAddr, spec: StreamSpec, options: GrpcOptions, control: Arc<dyn ActorControl>) -> Result<Self, TransportError> {
        let rt = runtime(options.worker_threads.max(2), "pnp-grpc-learner")?;
        let std_listener = std::net::TcpListener::bind(addr).map_err(|e| TransportError::grpc(format!("bind {addr}: {e}")))?;
        std_listener.set_nonblocking(true).map_err(TransportError::grpc)?;
        let addr = std_listener.local_addr().map_err(TransportError::grpc)?;
        let (queue_tx, queue) = mpsc::channel(options.queue_chunks.max(1));
        let (weights, weights_rx) = watch::channel(WeightsNow::default());
        let svc = Svc { spec, token: options.token.clone(), queue: queue_tx, weights: weights_rx, control };
        let server_tls = options.server_tls.clone();
        let (shutdown_tx, shutdown_rx) = tokio::sync::oneshot::channel::<()>();
        let server = rt.block_on(async move {
            let listener = tokio::net::TcpListener::from_std(std_listener).map_err(TransportError::grpc)?;
            let (health_reporter, health) = tonic_health::server::health_reporter();
            health_reporter.set_serving::<ActorServiceServer<Svc>>().await;
            let reflection = tonic_reflection::server::Builder::configure()
                .register_encoded_file_descriptor_set(pnp_proto::FILE_DESCRIPTOR_SET)
                .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
                .build_v1()
                .map_err(TransportError::grpc)?;
            let actor = ActorServiceServer::new(svc).max_decoding_message_size(MAX_GRPC_MESSAGE_BYTES).max_encoding_message_size(MAX_GRPC_MESSAGE_BYTES);
            // `Server::tcp_nodelay` applies only to sockets tonic accepts itself: set it on each
            // accepted one here (without it, Nagle's algorithm stalls small writes by ~40 ms).
            let incoming = tokio_stream::wrappers::TcpListenerStream::new(listener).map(|s| {
                if let Ok(s) = &s {
                    let _ = s.set_nodelay(true);
                }
                s
            });
            let mut builder = Server::builder();
            if let Some(tls) = server_tls {
                builder = builder.tls_config(tls).map_err(TransportError::grpc)?;
            }
            let fut = builder
                .initial_stream_window_size(HTTP2_WINDOW_BYTES)
                .initial_connection_window_size(HTTP2_WINDOW_BYTES)
                .tcp_nodelay(true)
                .add_service(health)
                .add_service(reflection)
                .add_service(actor)
                .serve_with_incoming_shutdown(incoming, async {
                    let _ = shutdown_rx.await;
                });
            Ok::<_, TransportError>(tokio::spawn(async move {
                if let Err(e) = fut.await {
                    tracing::error!(error = %e, "gRPC server failed");
                }
            }))
        })?;
        Ok(Self { rt, addr, spec, queue, weights, shutdown: Some(shutdown_tx), server: Some(server), stats: TransportStats::default() })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }
}

impl Drop for GrpcLearner {
    fn drop(&mut self) {
        if let Some(s) = self.shutdown.take() {
            let _ = s.send(());
        }
        if let Some(h) = self.server.take() {
            let _ = self.rt.block_on(async { tokio::time::timeout(Duration::from_secs(2), h).await });
        }
    }
}

impl LearnerEnd for GrpcLearner {
    fn recv_chunk(&mut self, timeout: Duration) -> Result<Option<RolloutChunk>, TransportError> {
        let got = self.rt.block_on(async { tokio::time::timeout(timeout, self.queue.recv()).await });
        match got {
            Err(_) => Ok(None),
            Ok(None) => Err(TransportError::NoReceiver("gRPC server stopped".into())),
            Ok(Some(Ok((c, n)))) => {
                self.stats.chunks += 1;
                self.stats.chunk_bytes += n as u64;
                Ok(Some(c))
            }
            Ok(Some(Err(e))) => {
                self.stats.refuse(e.kind());
                Err(TransportError::Rejected(e))
            }
        }
    }

    fn publish_weights(&mut self, blob: &[u8]) -> Result<(), TransportError> {
        let v = WeightBlobView::decode(blob, &self.spec.policy_expect())?;
        let msg = pb::WeightBlob { kind: pb::NetKind::Policy as i32, version: v.version, layout_hash: v.layout_hash.to_string(), blob: Bytes::copy_from_slice(blob) };
        self.weights.send_replace(WeightsNow(Some(msg)));
        self.stats.weights += 1;
        Ok(())
    }

    fn stats(&self) -> TransportStats {
        self.stats.clone()
    }
}

#[derive(Default)]
struct AckState {
    acked: u64,
    stats: TransportStats,
}

/// An actor's end over gRPC.
pub struct GrpcActor {
    rt: tokio::runtime::Runtime,
    spec: StreamSpec,
    out: Option<mpsc::Sender<pb::RolloutChunk>>,
    sent: u64,
    sent_bytes: u64,
    acks: Arc<Mutex<AckState>>,
    ack_notify: Arc<tokio::sync::Notify>,
    weights: watch::Receiver<Option<ReceivedWeights>>,
    weights_stats: Arc<Mutex<TransportStats>>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

fn with_token<T>(msg: T, token: &Option<String>) -> Request<T> {
    let mut req = Request::new(msg);
    if let Some(t) = token
        && let Ok(v) = format!("Bearer {t}").parse()
    {
        req.metadata_mut().insert("authorization", v);
    }
    req
}

impl GrpcActor {
    /// Connects to a learner at `url` (`http://host:port`), opens the rollout stream and
    /// subscribes to policy weights (resubscribing with backoff when the stream drops).
    pub fn connect(url: &str, actor_id: u32, spec: StreamSpec, options: GrpcOptions) -> Result<Self, TransportError> {
        let rt = runtime(options.worker_threads, "pnp-grpc-actor")?;
        let endpoint = Endpoint::from_shared(url.to_string())
            .map_err(TransportError::grpc)?
            .initial_stream_window_size(HTTP2_WINDOW_BYTES)
            .initial_connection_window_size(HTTP2_WINDOW_BYTES)
            .tcp_nodelay(true)
            .connect_timeout(Duration::from_secs(5));
        let endpoint = match &options.client_tls {
            Some(tls) => endpoint.tls_config(tls.clone()).map_err(TransportError::grpc)?,
            None => endpoint,
        };
        let channel: Channel = rt.block_on(endpoint.connect()).map_err(|e| TransportError::grpc(format!("connect {url}: {e}")))?;
        let client = ActorServiceClient::new(channel).max_decoding_message_size(MAX_GRPC_MESSAGE_BYTES).max_encoding_message_size(MAX_GRPC_MESSAGE_BYTES);

        let (out, out_rx) = mpsc::channel::<pb::RolloutChunk>(options.queue_chunks.max(1));
        let acks = Arc::new(Mutex::new(AckState::default()));
        let ack_notify = Arc::new(tokio::sync::Notify::new());
        let mut c = client.clone();
        let token = options.token.clone();
        let mut inbound = rt
            .block_on(async move { c.stream_rollouts(with_token(ReceiverStream::new(out_rx), &token)).await })
            .map_err(|s| TransportError::grpc(format!("StreamRollouts: {s}")))?
            .into_inner();
        let (a, n) = (Arc::clone(&acks), Arc::clone(&ack_notify));
        let ack_task = rt.spawn(async move {
            while let Some(Ok(ack)) = inbound.next().await {
                let mut s = a.lock().unwrap();
                s.acked += 1;
                if !ack.accepted {
                    s.stats.refuse(&ack.error_kind);
                }
                drop(s);
                n.notify_waiters();
            }
        });

        let (wtx, weights) = watch::channel::<Option<ReceivedWeights>>(None);
        let weights_stats = Arc::new(Mutex::new(TransportStats::default()));
        let ws = Arc::clone(&weights_stats);
        let expect = spec.policy_expect();
        let token = options.token.clone();
        let mut c = client;
        let weights_task = rt.spawn(async move {
            let mut backoff = Duration::from_millis(100);
            loop {
                let have = wtx.borrow().as_ref().map_or(0, |w| w.version);
                let req = pb::SubscribeWeightsRequest { protocol_version: PROTOCOL_VERSION, actor_id, have_version: have };
                match c.subscribe_weights(with_token(req, &token)).await {
                    Ok(resp) => {
                        backoff = Duration::from_millis(100);
                        let mut stream = resp.into_inner();
                        while let Some(Ok(msg)) = stream.next().await {
                            match check_weight_message(&msg, &expect) {
                                Ok(version) => {
                                    ws.lock().unwrap().weights += 1;
                                    wtx.send_replace(Some(ReceivedWeights { version, blob: msg.blob }));
                                }
                                Err(e) => {
                                    let mut s = ws.lock().unwrap();
                                    s.weights_refused += 1;
                                    *s.refused_by_kind.entry(format!("weights_{}", e.kind())).or_default() += 1;
                                }
                            }
                        }
                    }
                    Err(status) => tracing::debug!(%status, "SubscribeWeights failed; retrying"),
                }
                if wtx.is_closed() {
                    return;
                }
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(5));
            }
        });
        Ok(Self { rt, spec, out: Some(out), sent: 0, sent_bytes: 0, acks, ack_notify, weights, weights_stats, tasks: vec![ack_task, weights_task] })
    }

    fn send(&mut self, chunk: Bytes) -> Result<(), TransportError> {
        let out = self.out.as_ref().ok_or_else(|| TransportError::NoReceiver("rollout stream closed".into()))?;
        let n = chunk.len() as u64;
        let timeout = self.spec.send_timeout;
        let r = self.rt.block_on(async { tokio::time::timeout(timeout, out.send(pb::RolloutChunk { chunk })).await });
        match r {
            Err(_) => Err(TransportError::Backpressure { waited: timeout }),
            Ok(Err(_)) => Err(TransportError::NoReceiver("the learner closed the rollout stream".into())),
            Ok(Ok(())) => {
                self.sent += 1;
                self.sent_bytes += n;
                Ok(())
            }
        }
    }
}

/// Validates a received weight message: the envelope, and that the message's fields agree with it.
fn check_weight_message(msg: &pb::WeightBlob, expect: &pnp_proto::WeightExpect) -> Result<u64, pnp_proto::WeightError> {
    let v = WeightBlobView::decode(&msg.blob, expect)?;
    if msg.version != v.version {
        return Err(pnp_proto::WeightError::EnvelopeMismatch { field: "version", envelope: v.version, message: msg.version });
    }
    let kind = v.kind as u16 as u64;
    let expected_msg_kind = match v.kind {
        NetKind::Policy => pb::NetKind::Policy,
        NetKind::RewardPick => pb::NetKind::RewardPick,
        NetKind::RewardPlace => pb::NetKind::RewardPlace,
    } as i32;
    if msg.kind != expected_msg_kind {
        return Err(pnp_proto::WeightError::EnvelopeMismatch { field: "kind", envelope: kind, message: msg.kind as u64 });
    }
    Ok(v.version)
}

impl Drop for GrpcActor {
    fn drop(&mut self) {
        self.out = None;
        for t in &self.tasks {
            t.abort();
        }
    }
}

impl ActorEnd for GrpcActor {
    fn publish_chunk(&mut self, chunk: &RolloutChunk) -> Result<(), TransportError> {
        let bytes = chunk.encode()?;
        self.send(Bytes::from(bytes))
    }

    fn publish_raw(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        self.send(Bytes::copy_from_slice(bytes))
    }

    fn latest_weights(&mut self, have_version: u64) -> Result<Option<ReceivedWeights>, TransportError> {
        Ok(self.weights.borrow().clone().filter(|w| w.version > have_version))
    }

    fn wait_weights(&mut self, have_version: u64, timeout: Duration) -> Result<Option<ReceivedWeights>, TransportError> {
        let rx = &mut self.weights;
        let r = self.rt.block_on(async {
            tokio::time::timeout(timeout, async {
                loop {
                    if let Some(w) = rx.borrow_and_update().clone().filter(|w| w.version > have_version) {
                        return Some(w);
                    }
                    if rx.changed().await.is_err() {
                        return None;
                    }
                }
            })
            .await
        });
        Ok(r.ok().flatten())
    }

    fn flush(&mut self, timeout: Duration) -> Result<bool, TransportError> {
        let sent = self.sent;
        let (acks, notify) = (Arc::clone(&self.acks), Arc::clone(&self.ack_notify));
        let r = self.rt.block_on(async {
            tokio::time::timeout(timeout, async {
                loop {
                    let waiter = notify.notified();
                    if acks.lock().unwrap().acked >= sent {
                        return;
                    }
                    waiter.await;
                }
            })
            .await
        });
        Ok(r.is_ok())
    }

    fn stats(&self) -> TransportStats {
        let mut s = self.acks.lock().unwrap().stats.clone();
        s.chunks = self.sent;
        s.chunk_bytes = self.sent_bytes;
        let w = self.weights_stats.lock().unwrap();
        s.weights = w.weights;
        s.weights_refused = w.weights_refused;
        for (k, v) in &w.refused_by_kind {
            *s.refused_by_kind.entry(k.clone()).or_default() += v;
        }
        s
    }
}
