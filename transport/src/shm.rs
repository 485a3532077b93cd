//! iceoryx2 shared memory on one host.
//!
//! Five iceoryx2 services per namespace `ns`, all made by [`open_services`] so that whichever
//! process comes first creates them with the same limits (the creator of a service fixes them):
//!
//! | service | pattern | from → to | QoS |
//! |---|---|---|---|
//! | `pnp/ns/rollouts` | publish-subscribe `[u8]` | actors → learner | no overflow, queue of `queue_chunks` per actor, senders block |
//! | `pnp/ns/rollouts-ready` | event | actors → learner | "a chunk was sent" |
//! | `pnp/ns/rollouts-drained` | event | learner → actors | "a chunk was taken": wakes blocked senders |
//! | `pnp/ns/weights` | publish-subscribe `[u8]` | learner → actors | history 1, overflow on: newest wins |
//! | `pnp/ns/weights-ready` | event | learner → actors | "new weights" |
//!
//! Lossless: iceoryx2's default QoS overwrites the oldest sample when a subscriber's queue is
//! full; here the rollout service has safe overflow off and the publisher's backpressure handler
//! sleeps on the `rollouts-drained` event until the learner takes a chunk (iceoryx2's own retry
//! would poll). Nobody ever busy-polls: the learner sleeps on `rollouts-ready`, actors on
//! `rollouts-drained` and `weights-ready`.
//!
//! The service variant is `ipc_threadsafe` (ports are `Send`, so an end can move to a worker
//! thread); the payload is a plain `[u8]` slice (no user header, so no cross-crate type-name
//! issue), 8-byte aligned. Nodes get an explicit default config (iceoryx2 otherwise reads a
//! config file relative to the working directory) and do not install signal handlers.

use std::sync::Arc;
use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::BackpressureAction;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event as event_factory, publish_subscribe as ps_factory};

use pnp_proto::{RolloutChunk, WeightBlobView};

use crate::{ActorEnd, LearnerEnd, ReceivedWeights, StreamSpec, Transport, TransportError, TransportStats};

type S = ipc_threadsafe::Service;

/// Sends repeated in this process after iceoryx2 reported zero recipients (see `send_with`).
pub static UNDELIVERED_RETRIES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Connections iceoryx2 could not establish or found corrupted in this process (each logged).
pub static DEGRADATIONS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Logs and counts a connection iceoryx2 could not make or found corrupted, instead of its own
/// console warning; the sample still goes to every other connection.
fn degradation(what: &'static str) -> impl Fn(iceoryx2::port::DegradationCause, &iceoryx2::port::DegradationInfo) -> iceoryx2::port::DegradationAction + Send {
    move |cause, info| {
        DEGRADATIONS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let cause = match cause {
            iceoryx2::port::DegradationCause::FailedToEstablishConnection => "could not connect",
            iceoryx2::port::DegradationCause::ConnectionCorrupted => "connection corrupted",
        };
        tracing::warn!(port = what, cause, receiver = %format!("{:x}", info.receiver_port_id), "iceoryx2 connection degraded");
        iceoryx2::port::DegradationAction::Ignore
    }
}

/// Sleeps on `listener` until a notification or `timeout`. A signal that interrupts the wait
/// (the process's SIGCHLD, or a SIGTERM its stop flag will see) is a wake-up like any other:
/// the callers loop and check their deadline.
fn wait(listener: &Listener<S>, timeout: Duration) -> Result<(), TransportError> {
    match listener.timed_wait(|_| {}, timeout) {
        Ok(_) | Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => Ok(()),
        Err(e) => Err(TransportError::shm(format!("wait: {e:?}"))),
    }
}

/// How often the learner removes what processes that died left in shared memory.
const DEAD_NODE_SWEEP: Duration = Duration::from_secs(1);

/// Limits of a namespace's services. Every process of a namespace must use the same values.
#[derive(Debug, Clone)]
pub struct ShmLimits {
    /// Most actors (publishers of `rollouts`) at once.
    pub max_actors: usize,
    /// Chunks one actor can have queued for the learner before it blocks.
    pub queue_chunks: usize,
    /// Initial sample size for chunks (bytes); bigger ones grow the segment.
    pub chunk_bytes_hint: usize,
    /// Initial sample size for weight blobs (bytes).
    pub weight_bytes_hint: usize,
}

impl Default for ShmLimits {
    fn default() -> Self {
        Self { max_actors: 16, queue_chunks: 4, chunk_bytes_hint: 256 << 10, weight_bytes_hint: 1 << 20 }
    }
}

/// The shared-memory transport of one namespace (one run).
#[derive(Debug, Clone)]
pub struct ShmTransport {
    pub namespace: String,
    pub spec: StreamSpec,
    pub limits: ShmLimits,
}

impl ShmTransport {
    pub fn new(namespace: impl Into<String>, spec: StreamSpec) -> Self {
        Self { namespace: namespace.into(), spec, limits: ShmLimits::default() }
    }
}

impl Transport for ShmTransport {
    type Learner = ShmLearner;
    type Actor = ShmActor;
    fn bind_learner(&mut self) -> Result<ShmLearner, TransportError> {
        ShmLearner::new(&self.namespace, self.spec, &self.limits)
    }
    fn connect_actor(&self, actor_id: u32) -> Result<ShmActor, TransportError> {
        ShmActor::new(&self.namespace, actor_id, self.spec, &self.limits)
    }
    fn name(&self) -> &'static str {
        "iceoryx2"
    }
}

struct Services {
    node: Node<S>,
    rollouts: ps_factory::PortFactory<S, [u8], ()>,
    rollouts_ready: event_factory::PortFactory<S>,
    rollouts_drained: event_factory::PortFactory<S>,
    weights: ps_factory::PortFactory<S, [u8], ()>,
    weights_ready: event_factory::PortFactory<S>,
}

fn service_name(ns: &str, what: &str) -> Result<ServiceName, TransportError> {
    ServiceName::new(&format!("pnp/{ns}/{what}")).map_err(TransportError::shm)
}

/// Opens (or creates, with the same limits everywhere) the five services of a namespace.
fn open_services(ns: &str, limits: &ShmLimits) -> Result<Services, TransportError> {
    let node = NodeBuilder::new()
        .config(&Config::default())
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<S>()
        .map_err(|e| TransportError::shm(format!("node: {e:?}")))?;
    let rollouts = node
        .service_builder(&service_name(ns, "rollouts")?)
        .publish_subscribe::<[u8]>()
        .payload_alignment(Alignment::new(8).unwrap())
        .enable_safe_overflow(false)
        .subscriber_max_buffer_size(limits.queue_chunks)
        .subscriber_max_borrowed_samples(2)
        .history_size(0)
        .max_publishers(limits.max_actors)
        .max_subscribers(2)
        .max_nodes(limits.max_actors + 4)
        .open_or_create()
        .map_err(|e| TransportError::shm(format!("service rollouts: {e:?}")))?;
    let event = |what: &str, notifiers: usize, listeners: usize| {
        node.service_builder(&service_name(ns, what)?)
            .event()
            .max_notifiers(notifiers)
            .max_listeners(listeners)
            .max_nodes(limits.max_actors + 4)
            .open_or_create()
            .map_err(|e| TransportError::shm(format!("service {what}: {e:?}")))
    };
    let rollouts_ready = event("rollouts-ready", limits.max_actors + 2, 2)?;
    let rollouts_drained = event("rollouts-drained", 2, limits.max_actors + 2)?;
    let weights_ready = event("weights-ready", 2, limits.max_actors + 2)?;
    let weights = node
        .service_builder(&service_name(ns, "weights")?)
        .publish_subscribe::<[u8]>()
        .payload_alignment(Alignment::new(8).unwrap())
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(1)
        .subscriber_max_borrowed_samples(1)
        .history_size(1)
        .max_publishers(2)
        .max_subscribers(limits.max_actors + 2)
        .max_nodes(limits.max_actors + 4)
        .open_or_create()
        .map_err(|e| TransportError::shm(format!("service weights: {e:?}")))?;
    Ok(Services { node, rollouts, rollouts_ready, rollouts_drained, weights, weights_ready })
}

/// The learner's end over shared memory.
pub struct ShmLearner {
    spec: StreamSpec,
    chunks: Subscriber<S, [u8], ()>,
    ready: Listener<S>,
    drained: Notifier<S>,
    weights: Publisher<S, [u8], ()>,
    weights_ready: Notifier<S>,
    stats: TransportStats,
    last_connection_update: Instant,
    last_dead_node_sweep: Instant,
    _services: Services,
}

// The service factories and the node hold raw handles; the thread-safe variant makes every port
// shareable, and the end is used from one thread at a time (`&mut self`).
unsafe impl Send for ShmLearner {}

impl ShmLearner {
    pub fn new(ns: &str, spec: StreamSpec, limits: &ShmLimits) -> Result<Self, TransportError> {
        let sv = open_services(ns, limits)?;
        let chunks = sv.rollouts.subscriber_builder().create().map_err(|e| TransportError::shm(format!("subscriber: {e:?}")))?;
        let ready = sv.rollouts_ready.listener_builder().create().map_err(|e| TransportError::shm(format!("listener: {e:?}")))?;
        let drained = sv.rollouts_drained.notifier_builder().create().map_err(|e| TransportError::shm(format!("notifier: {e:?}")))?;
        let weights = sv
            .weights
            .publisher_builder()
            .initial_max_slice_len(limits.weight_bytes_hint)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .set_degradation_handler(degradation("weights"))
            .create()
            .map_err(|e| TransportError::shm(format!("weights publisher: {e:?}")))?;
        let weights_ready = sv.weights_ready.notifier_builder().create().map_err(|e| TransportError::shm(format!("notifier: {e:?}")))?;
        Ok(Self { spec, chunks, ready, drained, weights, weights_ready, stats: TransportStats::default(), last_connection_update: Instant::now(), last_dead_node_sweep: Instant::now(), _services: sv })
    }
}

impl LearnerEnd for ShmLearner {
    fn recv_chunk(&mut self, timeout: Duration) -> Result<Option<RolloutChunk>, TransportError> {
        let deadline = Instant::now() + timeout;
        loop {
            // Hands the newest weights (history) to actors that joined since; at most every 50 ms.
            if self.last_connection_update.elapsed() >= Duration::from_millis(50) {
                let _ = self.weights.update_connections();
                self.last_connection_update = Instant::now();
            }
            // A killed actor's node keeps its ports (and the samples they hold) in the services
            // until some process removes them; the learner outlives actors, so it does.
            if self.last_dead_node_sweep.elapsed() >= DEAD_NODE_SWEEP {
                let c = self._services.node.try_cleanup_dead_nodes();
                if c.cleanups > 0 || c.failed_cleanups > 0 {
                    tracing::info!(removed = c.cleanups, failed = c.failed_cleanups, "iceoryx2: resources of dead processes removed");
                }
                self.last_dead_node_sweep = Instant::now();
            }
            if let Some(sample) = self.chunks.receive().map_err(|e| TransportError::shm(format!("receive: {e:?}")))? {
                let bytes = sample.payload();
                let n = bytes.len() as u64;
                let decoded = RolloutChunk::decode(bytes, &self.spec.chunk_expect());
                drop(sample);
                // Wake senders blocked on a full queue (the notification is counted, never lost).
                let _ = self.drained.notify();
                return match decoded {
                    Ok(c) => {
                        self.stats.chunks += 1;
                        self.stats.chunk_bytes += n;
                        Ok(Some(c))
                    }
                    Err(e) => {
                        self.stats.refuse(e.kind());
                        Err(TransportError::Rejected(e))
                    }
                };
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            // Sleeps until an actor signals a send (or the deadline). A notification sent
            // between `receive` and here is pending, so this returns at once: no lost wake-up.
            let slice = (deadline - now).min(Duration::from_millis(100));
            wait(&self.ready, slice)?;
        }
    }

    fn publish_weights(&mut self, blob: &[u8]) -> Result<(), TransportError> {
        WeightBlobView::decode(blob, &self.spec.policy_expect())?;
        // As for chunks (`ShmActor::send_with`), iceoryx2 0.10 can report zero recipients
        // with a subscriber there when a used-chunk list is full, and then has not delivered the
        // sample: an actor waiting for this version would wait forever. Send again (newest wins,
        // so a repeat is harmless), for up to 100 ms; the coordinator also republishes when an
        // actor joins, and an actor left behind registers again.
        let start = Instant::now();
        loop {
            let sample = self.weights.loan_slice_uninit(blob.len()).map_err(|e| TransportError::shm(format!("loan: {e:?}")))?;
            let sample = sample.write_from_slice(blob);
            let sent = sample.send().map_err(|e| TransportError::shm(format!("send: {e:?}")))?;
            let subscribers = self._services.weights.dynamic_config().number_of_subscribers();
            if sent > 0 || subscribers == 0 {
                break;
            }
            if start.elapsed() > Duration::from_millis(100) {
                tracing::warn!(subscribers, bytes = blob.len(), "iceoryx2: weights reached none of the subscribers within 100 ms; the next publication tries again");
                break;
            }
            UNDELIVERED_RETRIES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            std::thread::sleep(Duration::from_millis(1));
        }
        let _ = self.weights_ready.notify();
        self.stats.weights += 1;
        Ok(())
    }

    fn stats(&self) -> TransportStats {
        self.stats.clone()
    }
}

/// An actor's end over shared memory.
pub struct ShmActor {
    spec: StreamSpec,
    chunks: Publisher<S, [u8], ()>,
    ready: Notifier<S>,
    weights: Subscriber<S, [u8], ()>,
    weights_ready: Listener<S>,
    newest: Option<ReceivedWeights>,
    stats: TransportStats,
    /// Sends repeated after iceoryx2 reported zero recipients (see `send_with`).
    pub undelivered_retries: u64,
    _drained: Arc<Listener<S>>,
    services: Services,
}

unsafe impl Send for ShmActor {}

impl ShmActor {
    pub fn new(ns: &str, _actor_id: u32, spec: StreamSpec, limits: &ShmLimits) -> Result<Self, TransportError> {
        let sv = open_services(ns, limits)?;
        let drained = Arc::new(sv.rollouts_drained.listener_builder().create().map_err(|e| TransportError::shm(format!("listener: {e:?}")))?);
        let wait_on = Arc::clone(&drained);
        let send_timeout = spec.send_timeout;
        let chunks = sv
            .rollouts
            .publisher_builder()
            .initial_max_slice_len(limits.chunk_bytes_hint)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(2)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_degradation_handler(degradation("rollouts"))
            // Called while the learner's queue for this actor is full: sleep until it takes a
            // chunk (or 50 ms, to re-check the deadline), then retry; give up after the timeout.
            .set_backpressure_handler(move |info: &iceoryx2::port::BackpressureInfo| {
                if info.elapsed_time >= send_timeout {
                    return BackpressureAction::DiscardDataAndFail;
                }
                let _ = wait_on.timed_wait(|_| {}, Duration::from_millis(50).min(send_timeout - info.elapsed_time));
                BackpressureAction::Retry
            })
            .create()
            .map_err(|e| TransportError::shm(format!("publisher: {e:?}")))?;
        let ready = sv.rollouts_ready.notifier_builder().create().map_err(|e| TransportError::shm(format!("notifier: {e:?}")))?;
        let weights = sv.weights.subscriber_builder().create().map_err(|e| TransportError::shm(format!("weights subscriber: {e:?}")))?;
        let weights_ready = sv.weights_ready.listener_builder().create().map_err(|e| TransportError::shm(format!("listener: {e:?}")))?;
        Ok(Self { spec, chunks, ready, weights, weights_ready, newest: None, stats: TransportStats::default(), undelivered_retries: 0, _drained: drained, services: sv })
    }

    /// Whether a learner is subscribed to this namespace's rollouts now: false on another host
    /// (where opening the services only created empty ones), so the caller falls back to gRPC.
    pub fn learner_present(&self) -> bool {
        self.services.rollouts.dynamic_config().number_of_subscribers() > 0
    }

    /// Waits (sleeping, not spinning) until a learner has subscribed, so that nothing is sent
    /// into the void. Samples published with no subscriber are not kept.
    fn wait_for_learner(&self) -> Result<(), TransportError> {
        let deadline = Instant::now() + self.spec.send_timeout;
        while self.services.rollouts.dynamic_config().number_of_subscribers() == 0 {
            if Instant::now() >= deadline {
                return Err(TransportError::NoReceiver(format!("no learner subscribed within {:?}", self.spec.send_timeout)));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        Ok(())
    }

    fn send_with(&mut self, len: usize, mut fill: impl FnMut(&mut [std::mem::MaybeUninit<u8>]) -> Result<(), TransportError>) -> Result<(), TransportError> {
        let start = Instant::now();
        loop {
            self.wait_for_learner()?;
            let mut sample = self.chunks.loan_slice_uninit(len).map_err(|e| TransportError::shm(format!("loan of {len} bytes: {e:?}")))?;
            fill(sample.payload_mut())?;
            // SAFETY: `fill` wrote every byte (encode_into_uninit / copy of a slice of `len` bytes).
            let sample = unsafe { sample.assume_init() };
            match sample.send() {
                Ok(0) => {
                    // Not delivered although a learner is subscribed: iceoryx2 0.10 reports a full
                    // used-chunk list (samples the learner released but this publisher has not
                    // reclaimed yet) as zero recipients, after its backpressure wait. Nothing was
                    // queued, so sending again is lossless and cannot duplicate (one subscriber).
                    if start.elapsed() >= self.spec.send_timeout {
                        return Err(TransportError::Backpressure { waited: start.elapsed() });
                    }
                    self.undelivered_retries += 1;
                    UNDELIVERED_RETRIES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let _ = self._drained.timed_wait(|_| {}, Duration::from_millis(1));
                    continue;
                }
                Ok(_) => {}
                Err(iceoryx2::port::SendError::UnableToDeliver) => return Err(TransportError::Backpressure { waited: start.elapsed() }),
                Err(e) => return Err(TransportError::shm(format!("send: {e:?}"))),
            }
            let _ = self.ready.notify();
            self.stats.chunks += 1;
            self.stats.chunk_bytes += len as u64;
            return Ok(());
        }
    }

    fn drain_weights(&mut self) -> Result<(), TransportError> {
        while let Some(sample) = self.weights.receive().map_err(|e| TransportError::shm(format!("receive weights: {e:?}")))? {
            match WeightBlobView::decode(sample.payload(), &self.spec.policy_expect()) {
                Ok(v) if self.newest.as_ref().is_none_or(|n| v.version > n.version) => {
                    self.stats.weights += 1;
                    self.newest = Some(ReceivedWeights { version: v.version, blob: bytes::Bytes::copy_from_slice(sample.payload()) });
                }
                Ok(_) => {}
                Err(e) => {
                    self.stats.weights_refused += 1;
                    *self.stats.refused_by_kind.entry(format!("weights_{}", e.kind())).or_default() += 1;
                }
            }
        }
        Ok(())
    }
}

impl ActorEnd for ShmActor {
    fn publish_chunk(&mut self, chunk: &RolloutChunk) -> Result<(), TransportError> {
        // Validated inside encode_into_uninit; a refused chunk's loaned sample goes back unsent.
        self.send_with(chunk.encoded_len(), |out| chunk.encode_into_uninit(out).map(|_| ()).map_err(TransportError::from))
    }

    fn publish_raw(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        self.send_with(bytes.len(), |out| {
            for (d, s) in out.iter_mut().zip(bytes) {
                d.write(*s);
            }
            Ok(())
        })
    }

    fn latest_weights(&mut self, have_version: u64) -> Result<Option<ReceivedWeights>, TransportError> {
        self.drain_weights()?;
        Ok(self.newest.clone().filter(|w| w.version > have_version))
    }

    fn wait_weights(&mut self, have_version: u64, timeout: Duration) -> Result<Option<ReceivedWeights>, TransportError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(w) = self.latest_weights(have_version)? {
                return Ok(Some(w));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            wait(&self.weights_ready, deadline - now)?;
        }
    }

    fn flush(&mut self, _timeout: Duration) -> Result<bool, TransportError> {
        // A successful send has already placed the chunk in the learner's queue.
        Ok(true)
    }

    fn stats(&self) -> TransportStats {
        self.stats.clone()
    }
}
