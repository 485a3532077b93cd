//! The learner's transports for one run: the gRPC actor service (always: registration,
//! heartbeats, and chunks from actors on other hosts) and, on one host, iceoryx2. Chunks from
//! both arrive in one queue; weights go out on both.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use pnp_proto::RolloutChunk;
use pnp_transport::grpc::{GrpcLearner, GrpcOptions};
use pnp_transport::shm::{ShmLearner, ShmLimits};
use pnp_transport::{LearnerEnd, StreamSpec, TransportError, TransportStats};

use super::actors::Actors;

pub struct Inbox {
    ends: Vec<Arc<Mutex<Box<dyn LearnerEnd>>>>,
    rx: mpsc::Receiver<RolloutChunk>,
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
    pub refused: Arc<Mutex<TransportStats>>,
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
        let ends: Vec<_> = ends.into_iter().map(|e| Arc::new(Mutex::new(e))).collect();
        let threads = ends
            .iter()
            .map(|end| {
                let (end, tx, stop, refused) = (Arc::clone(end), tx.clone(), Arc::clone(&stop), Arc::clone(&refused));
                std::thread::spawn(move || {
                    while !stop.load(Ordering::Relaxed) {
                        let got = end.lock().unwrap().recv_chunk(Duration::from_millis(20));
                        match got {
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
                })
            })
            .collect();
        Ok(Inbox { ends, rx, stop, threads, refused })
    }

    pub fn recv(&self, timeout: Duration) -> Option<RolloutChunk> {
        self.rx.recv_timeout(timeout).ok()
    }

    pub fn publish_weights(&self, blob: &[u8]) -> anyhow::Result<()> {
        for end in &self.ends {
            end.lock().unwrap().publish_weights(blob)?;
        }
        Ok(())
    }

    /// Chunks refused by kind, over both transports.
    pub fn refused(&self) -> TransportStats {
        let mut s = self.refused.lock().unwrap().clone();
        s.chunks = self.ends.iter().map(|e| e.lock().unwrap().stats().chunks).sum();
        s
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
