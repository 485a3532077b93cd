//! The learner's transports for one run: the gRPC actor service (always: registration,
//! heartbeats, and chunks from actors on other hosts) and, on one host, iceoryx2. Chunks from
//! both arrive in one queue; weights go out on both.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use pnp_proto::RolloutChunk;
use pnp_transport::grpc::{GrpcLearner, GrpcOptions};
use pnp_transport::shm::{ShmLearner, ShmLimits};
use pnp_transport::{LearnerEnd, StreamSpec, TransportError, TransportStats};

use super::actors::Actors;

/// How often the newest weights go out again while nothing newer comes (see `Inbox::open`).
const REPUBLISH_EVERY: Duration = Duration::from_secs(1);

pub struct Inbox {
    /// Per transport thread: the newest weight blob it has yet to publish.
    outbox: Vec<Arc<Mutex<Option<Arc<Vec<u8>>>>>>,
    rx: mpsc::Receiver<RolloutChunk>,
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
    refused: Arc<Mutex<TransportStats>>,
}

impl Inbox {
    pub fn open(
        spec: StreamSpec,
        actor_listen: std::net::SocketAddr,
        token: Option<String>,
        server_tls: Option<tonic::transport::ServerTlsConfig>,
        shm_namespace: Option<&str>,
        actors: Arc<Actors>,
    ) -> anyhow::Result<Inbox> {
        let mut ends: Vec<Box<dyn LearnerEnd>> = Vec::new();
        let options = GrpcOptions { token, server_tls, ..Default::default() };
        let grpc = GrpcLearner::bind(actor_listen, spec, options, actors)?;
        tracing::info!(addr = %grpc.local_addr(), "actor service listening");
        ends.push(Box::new(grpc));
        if let Some(ns) = shm_namespace {
            ends.push(Box::new(ShmLearner::new(ns, spec, &ShmLimits::default())?));
            tracing::info!(namespace = ns, "iceoryx2 services open");
        }
        let (tx, rx) = mpsc::sync_channel(8);
        let stop = Arc::new(AtomicBool::new(false));
        let refused = Arc::new(Mutex::new(TransportStats::default()));
        let mut outbox = Vec::new();
        let mut threads = Vec::new();
        // Each end belongs to one thread, which alternates between publishing the newest
        // weights handed to it and waiting (20 ms at most) for a chunk: no lock is held while
        // it waits, so publishing never queues behind a receive. The newest weights are
        // published again every REPUBLISH_EVERY: iceoryx2 gives a subscriber that connects
        // after a publication the history only when the publisher next publishes, so an actor
        // that registered, then subscribed just after the phase's first weights went out,
        // waited for them while the learner waited for its chunks (seen once in CI and once
        // here, `tests/airl_learns.rs`, 14 minutes). Actors ignore a version they have.
        for mut end in ends {
            let slot: Arc<Mutex<Option<Arc<Vec<u8>>>>> = Arc::default();
            outbox.push(Arc::clone(&slot));
            let (tx, stop, refused) = (tx.clone(), Arc::clone(&stop), Arc::clone(&refused));
            threads.push(std::thread::spawn(move || {
                let mut last: Option<(Arc<Vec<u8>>, Instant)> = None;
                while !stop.load(Ordering::Relaxed) {
                    let fresh = slot.lock().unwrap().take();
                    let due = match (fresh, &last) {
                        (Some(b), _) => Some(b),
                        (None, Some((b, at))) if at.elapsed() >= REPUBLISH_EVERY => Some(Arc::clone(b)),
                        _ => None,
                    };
                    if let Some(blob) = due {
                        if let Err(e) = end.publish_weights(&blob) {
                            tracing::error!(error = %e, "publishing weights");
                        }
                        last = Some((blob, Instant::now()));
                    }
                    match end.recv_chunk(Duration::from_millis(20)) {
                        Ok(Some(c)) => {
                            if tx.send(c).is_err() {
                                return;
                            }
                        }
                        Ok(None) => {}
                        Err(TransportError::Rejected(e)) => {
                            tracing::warn!(error = %e, "chunk refused");
                            refused.lock().unwrap().refuse(e.kind());
                        }
                        Err(e) => {
                            tracing::error!(error = %e, "transport failed");
                            std::thread::sleep(Duration::from_millis(100));
                        }
                    }
                }
            }));
        }
        Ok(Inbox { outbox, rx, stop, threads, refused })
    }

    pub fn recv(&self, timeout: Duration) -> Option<RolloutChunk> {
        self.rx.recv_timeout(timeout).ok()
    }

    /// Hands a weight blob to every transport (each publishes it within ~20 ms; a newer blob
    /// replaces one not yet published: newest wins). Validated here, so a bad blob is an error
    /// for the caller.
    pub fn publish_weights(&self, blob: &[u8], expect: &pnp_proto::WeightExpect) -> anyhow::Result<()> {
        pnp_proto::WeightBlobView::decode(blob, expect)?;
        let blob = Arc::new(blob.to_vec());
        for slot in &self.outbox {
            *slot.lock().unwrap() = Some(Arc::clone(&blob));
        }
        Ok(())
    }

    /// Chunks refused by kind, over both transports.
    pub fn refused(&self) -> TransportStats {
        self.refused.lock().unwrap().clone()
    }
}

impl Drop for Inbox {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // A thread may be blocked on the full queue: keep draining until all have left.
        while !self.threads.iter().all(|t| t.is_finished()) {
            while self.rx.try_recv().is_ok() {}
            std::thread::sleep(Duration::from_millis(5));
        }
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}
