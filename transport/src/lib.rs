//! Rollout chunks and weight blobs between pnp processes, behind one pair of traits, over two
//! transports that carry the same bytes:
//!
//! - [`shm`]: iceoryx2 zero-copy publish-subscribe on one host, woken by iceoryx2 events (no
//!   busy polling), lossless (no overflow, the sender blocks on a "drained" event while the
//!   learner's queue is full);
//! - [`grpc`]: tonic streams across hosts (`pnp.v1.ActorService`), HTTP/2 flow control as
//!   backpressure, 64 MiB messages, 8 MiB windows, with gRPC health and reflection.
//!
//! Both validate at the boundary with `pnp_proto`'s decoders: a bad chunk is refused with its
//! [`ChunkError`], counted by kind, and the stream goes on.
//!
//! This crate is kept apart from `pnp-common` (which links libtorch) so that a change elsewhere
//! does not re-instantiate the tonic and iceoryx2 generics (docs/decisions/020).

use std::collections::BTreeMap;
use std::time::Duration;

use bytes::Bytes;
pub use pnp_proto::{ChunkError, ChunkExpect, LayoutHash, NetKind, RolloutChunk, WeightError, WeightExpect};

pub mod bench;
pub mod grpc;
pub mod shm;

pub use bench::{bench_transport, BenchTransportOpts};

/// What both ends agree on: the observation layout and shapes, and the size limits.
#[derive(Debug, Clone, Copy)]
pub struct StreamSpec {
    pub layout_hash: LayoutHash,
    pub obs_dim: u16,
    pub act_dim: u16,
    /// Largest chunk taken (bytes). Also sizes the shared-memory samples (they grow on demand).
    pub max_chunk_bytes: usize,
    /// Largest weight blob taken (bytes).
    pub max_weight_bytes: usize,
    /// How long a sender waits under backpressure before giving up with
    /// [`TransportError::Backpressure`] (the chunk is then not delivered, and the caller knows).
    pub send_timeout: Duration,
}

impl StreamSpec {
    pub fn new(layout_hash: LayoutHash, obs_dim: u16, act_dim: u16) -> Self {
        Self {
            layout_hash,
            obs_dim,
            act_dim,
            max_chunk_bytes: pnp_proto::chunk::DEFAULT_MAX_CHUNK_BYTES,
            max_weight_bytes: pnp_proto::weights::DEFAULT_MAX_WEIGHT_BYTES,
            send_timeout: Duration::from_secs(60),
        }
    }

    pub fn chunk_expect(&self) -> ChunkExpect {
        ChunkExpect { layout_hash: self.layout_hash, obs_dim: self.obs_dim, act_dim: self.act_dim, max_bytes: self.max_chunk_bytes }
    }

    pub fn policy_expect(&self) -> WeightExpect {
        WeightExpect { kind: NetKind::Policy, layout_hash: self.layout_hash, max_bytes: self.max_weight_bytes }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// A received chunk failed validation; it was counted and dropped, the stream goes on.
    #[error("chunk refused: {0}")]
    Rejected(#[from] ChunkError),
    /// Weights failed validation (on publishing or on receipt).
    #[error("weight blob refused: {0}")]
    BadWeights(#[from] WeightError),
    /// The receiver did not make room within the send timeout; the chunk was not delivered.
    #[error("backpressure: the receiver took nothing for {waited:?}; chunk not delivered")]
    Backpressure { waited: Duration },
    /// Nobody is there to receive (no learner subscribed, or the stream is gone).
    #[error("no receiver: {0}")]
    NoReceiver(String),
    /// The connection or the shared-memory service failed.
    #[error("{transport} transport: {message}")]
    Failed { transport: &'static str, message: String },
}

impl TransportError {
    pub(crate) fn shm(message: impl std::fmt::Display) -> Self {
        TransportError::Failed { transport: "iceoryx2", message: message.to_string() }
    }
    pub(crate) fn grpc(message: impl std::fmt::Display) -> Self {
        TransportError::Failed { transport: "gRPC", message: message.to_string() }
    }
}

/// Counters of one end.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct TransportStats {
    pub chunks: u64,
    pub chunk_bytes: u64,
    /// Refused chunks (learner end) or chunks the learner refused (actor end, from acks).
    pub chunks_refused: u64,
    /// Refusals by [`ChunkError::kind`] / [`WeightError::kind`].
    pub refused_by_kind: BTreeMap<String, u64>,
    pub weights: u64,
    pub weights_refused: u64,
}

impl TransportStats {
    pub fn refuse(&mut self, kind: &str) {
        self.chunks_refused += 1;
        *self.refused_by_kind.entry(kind.to_string()).or_default() += 1;
    }
}

/// A policy weight blob as received: validated, owned.
#[derive(Debug, Clone)]
pub struct ReceivedWeights {
    pub version: u64,
    /// The whole blob (envelope and payload), as published.
    pub blob: Bytes,
}

impl ReceivedWeights {
    /// The net file inside the envelope (for `pnp_common::nets::decode_net`).
    pub fn payload(&self) -> &[u8] {
        &self.blob[pnp_proto::WEIGHT_HEADER_LEN..]
    }
}

/// The learner's end: chunks in, weights out.
pub trait LearnerEnd: Send {
    /// The next chunk from any actor, decoded and validated; `Ok(None)` when none arrived within
    /// `timeout`; `Err(TransportError::Rejected)` for a chunk that failed validation (counted;
    /// call again for the next one). Blocks on an event or a channel, never spins.
    fn recv_chunk(&mut self, timeout: Duration) -> Result<Option<RolloutChunk>, TransportError>;
    /// Publishes a policy weight blob (`pnp_proto::weights` format) to every actor; validated
    /// first. Newest wins: an actor that is behind skips to it.
    fn publish_weights(&mut self, blob: &[u8]) -> Result<(), TransportError>;
    fn stats(&self) -> TransportStats;
}

/// An actor's end: chunks out, weights in.
pub trait ActorEnd: Send {
    /// Validates, encodes and sends one chunk. Blocks while the learner's queue is full (nothing
    /// is dropped), up to [`StreamSpec::send_timeout`].
    fn publish_chunk(&mut self, chunk: &RolloutChunk) -> Result<(), TransportError>;
    /// Sends bytes as they are, unvalidated: for tools and for tests of the receiver.
    fn publish_raw(&mut self, bytes: &[u8]) -> Result<(), TransportError>;
    /// The newest policy weights received, if newer than `have_version`. Does not block.
    fn latest_weights(&mut self, have_version: u64) -> Result<Option<ReceivedWeights>, TransportError>;
    /// As [`latest_weights`](Self::latest_weights), waiting up to `timeout` for a newer version.
    fn wait_weights(&mut self, have_version: u64, timeout: Duration) -> Result<Option<ReceivedWeights>, TransportError>;
    /// Waits until everything sent has been taken by the learner (gRPC: acknowledged; shared
    /// memory: delivered into the learner's queue), up to `timeout`. True when it has.
    fn flush(&mut self, timeout: Duration) -> Result<bool, TransportError>;
    fn stats(&self) -> TransportStats;
}

/// A transport: how to make the two ends. Implemented by [`shm::ShmTransport`] and
/// [`grpc::GrpcTransport`]; tests and benchmarks run the same code over both.
pub trait Transport {
    type Learner: LearnerEnd + 'static;
    type Actor: ActorEnd + 'static;
    /// Creates the learner's end (shared memory: the services; gRPC: the server, which then
    /// knows its bound address).
    fn bind_learner(&mut self) -> Result<Self::Learner, TransportError>;
    /// Creates an actor's end (after `bind_learner`).
    fn connect_actor(&self, actor_id: u32) -> Result<Self::Actor, TransportError>;
    fn name(&self) -> &'static str;
}

/// Which transport a process uses, from config.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum TransportConfig {
    /// iceoryx2 on this host; services are named `pnp/<namespace>/...`.
    Shm { namespace: String },
    /// gRPC: the learner binds `addr`, actors connect to it.
    Grpc { addr: String },
}
