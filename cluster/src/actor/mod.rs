//! The rollout actor (`pnp actor`): registers with the learner, takes the assignment it hands
//! out, steps workcells for it, streams chunks, and registers again whenever the assignment
//! changes or the learner goes away (with backoff). A restarted actor registers under the same
//! name, gets the same id and the newest weights, and goes on.

mod policy;
mod session;
mod work;

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use pnp_common::assignment::{Assignment, EvalPolicy, Work};
use pnp_proto::LayoutHash;
use pnp_transport::grpc::{GrpcActor, GrpcOptions};
use pnp_transport::shm::{ShmActor, ShmLimits};
use pnp_transport::{ActorEnd, StreamSpec};
use tonic::Code;

pub use session::Session;

/// Which transport an actor sends chunks over.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TransportChoice {
    /// Shared memory when the learner's iceoryx2 services are here, gRPC otherwise.
    Auto,
    Shm,
    Grpc,
}

impl std::str::FromStr for TransportChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(TransportChoice::Auto),
            "iceoryx2" | "shm" => Ok(TransportChoice::Shm),
            "grpc" => Ok(TransportChoice::Grpc),
            _ => Err(format!("unknown transport `{s}`: expected auto, iceoryx2 or grpc")),
        }
    }
}

#[derive(Debug, Clone)]
pub struct ActorOptions {
    /// The learner's actor service, `http://host:port`.
    pub learner_url: String,
    /// Stable name (a restarted actor with the same name gets the same id).
    pub name: String,
    pub token: Option<String>,
    pub transport: TransportChoice,
    pub metrics_listen: Option<SocketAddr>,
    /// A PEM CA certificate to trust: talk TLS to the learner (an `https://` URL).
    pub tls_ca: Option<std::path::PathBuf>,
}

impl ActorOptions {
    fn client_tls(&self) -> anyhow::Result<Option<tonic::transport::ClientTlsConfig>> {
        self.tls_ca.as_deref().map(|ca| crate::token::client_tls_for(ca, &self.learner_url)).transpose()
    }
}

/// What the actor has done, for metrics.
#[derive(Default)]
pub struct ActorCounters {
    pub env_steps: AtomicU64,
    pub chunks: AtomicU64,
    pub policy_version: AtomicU64,
    pub registrations: AtomicU64,
}

/// Runs until `stop` is set; returns an error only for what retrying cannot fix (a wrong
/// token, another protocol version, a malformed assignment).
pub fn run(opts: &ActorOptions, stop: &AtomicBool) -> anyhow::Result<()> {
    let session = Session::new(&opts.learner_url, opts.token.clone(), opts.client_tls()?)?;
    let counters = Arc::new(ActorCounters::default());
    let _metrics = match opts.metrics_listen {
        Some(addr) => Some(serve_metrics(addr, &counters)?),
        None => None,
    };
    let mut backoff = Duration::from_millis(100);
    let mut shm = ShmHealth::default();
    while !stop.load(Ordering::Relaxed) {
        let reg = match session.register(&opts.name, 0) {
            Ok(r) => r,
            Err(s) if retryable(&s) => {
                tracing::debug!(status = %s.message(), "learner not ready; retrying");
                std::thread::sleep(backoff);
                backoff = (backoff * 2).min(Duration::from_secs(2));
                continue;
            }
            Err(s) => bail!("the learner refused registration: {} ({:?})", s.message(), s.code()),
        };
        backoff = Duration::from_millis(100);
        counters.registrations.fetch_add(1, Ordering::Relaxed);
        let asg: Assignment = serde_json::from_str(&reg.assignment_json).context("the learner's assignment is malformed")?;
        tracing::info!(actor_id = reg.actor_id, run = %asg.run_id, phase = asg.phase.as_str(), mode = asg.work.mode(), epoch = asg.epoch, "assignment");
        let changed = Arc::new(AtomicBool::new(false));
        counters.policy_version.store(0, Ordering::Relaxed);
        let needs_weights = matches!(asg.work, Work::Train { .. } | Work::Eval { policy: EvalPolicy::Learned, .. });
        let hb = heartbeat_thread(session.clone(), &reg, needs_weights, Arc::clone(&changed), Arc::clone(&counters));
        let ctx = work::Ctx { session: &session, reg: &reg, asg: &asg, stop, changed: &changed, counters: &counters };
        let use_shm = shm.usable(&reg.shm_namespace);
        let result = connect(opts, &reg, &asg, use_shm).and_then(|end| work::execute(&ctx, end));
        changed.store(true, Ordering::Relaxed);
        let weights_missing = hb.join().unwrap_or(false);
        if use_shm && !reg.shm_namespace.is_empty() {
            shm.assignment_ended(&reg.shm_namespace, weights_missing, counters.policy_version.load(Ordering::Relaxed) > 0);
        }
        if let Err(e) = result {
            tracing::warn!(error = format!("{e:#}"), "assignment ended with an error; registering again");
            std::thread::sleep(Duration::from_millis(500));
        }
    }
    Ok(())
}

fn retryable(s: &tonic::Status) -> bool {
    matches!(s.code(), Code::Unavailable | Code::Unknown | Code::DeadlineExceeded | Code::Cancelled | Code::Aborted | Code::ResourceExhausted | Code::Internal)
}

/// After this many assignments in a row on one iceoryx2 namespace that ended because the
/// weights never arrived (each with a fresh subscription), the actor takes gRPC instead.
const SHM_WEIGHT_MISSES: u32 = 3;

/// Whether the learner's iceoryx2 services deliver weights to this actor. Seen in an hour's
/// soak (docs/cluster.md): a fresh run's first weights never reached the actor over iceoryx2,
/// through 32 fresh subscriptions in 20 minutes, with no error on either side. The learner's gRPC
/// end is always open, so the actor goes on there, slower but whole, and says so; a new namespace
/// (another `pnp train`, a restarted learner) is tried over iceoryx2 again.
#[derive(Debug, Default)]
struct ShmHealth {
    namespace: String,
    misses: u32,
}

impl ShmHealth {
    fn usable(&self, namespace: &str) -> bool {
        self.namespace != namespace || self.misses < SHM_WEIGHT_MISSES
    }

    fn assignment_ended(&mut self, namespace: &str, weights_missing: bool, got_weights: bool) {
        if self.namespace != namespace {
            *self = ShmHealth { namespace: namespace.to_string(), misses: 0 };
        }
        if weights_missing {
            self.misses += 1;
            if self.misses == SHM_WEIGHT_MISSES {
                tracing::warn!(namespace, misses = self.misses, "{SHM_GIVEN_UP_WARNING}");
            }
        } else if got_weights {
            // An assignment that had its weights and ended for another reason.
            self.misses = 0;
        }
    }
}

/// The actor's warnings when weights do not arrive, as its log writes them (`pnp bench soak`
/// counts them there).
pub const WEIGHTS_MISSING_WARNING: &str = "the newest weights have not arrived; registering again";
pub const SHM_GIVEN_UP_WARNING: &str = "iceoryx2 delivered no weights to fresh subscriptions, again and again; sending over gRPC from now on";

/// Beats every `heartbeat_interval_ms`; sets `changed` when the learner hands out other work,
/// says stop, or has not answered for `heartbeat_timeout_ms`, or (`needs_weights`) when the
/// learner's newest policy has not arrived for four heartbeat timeouts.
/// The thread's result: whether it ended the assignment because the weights never arrived.
fn heartbeat_thread(session: Session, reg: &pnp_proto::v1::RegisterResponse, needs_weights: bool, changed: Arc<AtomicBool>, counters: Arc<ActorCounters>) -> std::thread::JoinHandle<bool> {
    let (id, epoch) = (reg.actor_id, reg.assignment_epoch);
    let interval = Duration::from_millis(reg.heartbeat_interval_ms.max(50) as u64);
    let timeout = Duration::from_millis(reg.heartbeat_timeout_ms.max(200) as u64);
    std::thread::spawn(move || {
        let mut last_ok = Instant::now();
        // Since when the learner has had a newer policy than this actor runs.
        let mut behind_since: Option<Instant> = None;
        while !changed.load(Ordering::Relaxed) {
            let (v, steps) = (counters.policy_version.load(Ordering::Relaxed), counters.env_steps.load(Ordering::Relaxed));
            match session.heartbeat(id, epoch, v, steps) {
                Ok(r) if r.keep_running && r.assignment_epoch == epoch => {
                    last_ok = Instant::now();
                    // Weights that never arrive (a lost publication), also the first ones of an
                    // assignment: registering again makes a fresh subscription and transport,
                    // which gets the newest at once.
                    if needs_weights && r.latest_policy_version > v {
                        let since = *behind_since.get_or_insert_with(Instant::now);
                        if since.elapsed() > 4 * timeout {
                            tracing::warn!(have = v, latest = r.latest_policy_version, "{WEIGHTS_MISSING_WARNING}");
                            changed.store(true, Ordering::Relaxed);
                            return true;
                        }
                    } else {
                        behind_since = None;
                    }
                }
                Ok(_) => changed.store(true, Ordering::Relaxed),
                Err(s) => {
                    tracing::debug!(status = %s.message(), "heartbeat failed");
                    if last_ok.elapsed() > timeout {
                        changed.store(true, Ordering::Relaxed);
                    }
                }
            }
            let t0 = Instant::now();
            while t0.elapsed() < interval && !changed.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(20).min(interval));
            }
        }
        false
    })
}

/// The chunk transport for this assignment: shared memory when the learner offers it, it is
/// reachable (same host or IPC namespace) and `use_shm` (it has not failed to deliver weights,
/// [`ShmHealth`]), gRPC otherwise.
fn connect(opts: &ActorOptions, reg: &pnp_proto::v1::RegisterResponse, asg: &Assignment, use_shm: bool) -> anyhow::Result<Box<dyn ActorEnd>> {
    let layout = pnp_workcell::task::obs::layout(&asg.layout).with_context(|| format!("unknown observation layout `{}`", asg.layout))?;
    if layout.hash() != asg.layout_hash {
        bail!("observation layout `{}` hashes to {} here, the learner has {}: the feature lists differ", asg.layout, layout.hash(), asg.layout_hash);
    }
    let hash = LayoutHash::from_hex(&asg.layout_hash).map_err(|e| anyhow::anyhow!("layout hash: {e:?}"))?;
    let spec = StreamSpec::new(hash, layout.dim() as u16, pnp_workcell::task::ACT_DIM as u16);
    if !use_shm {
        tracing::info!(namespace = %reg.shm_namespace, "sending over gRPC: iceoryx2 did not deliver weights here");
    } else if opts.transport != TransportChoice::Grpc && !reg.shm_namespace.is_empty() {
        match ShmActor::new(&reg.shm_namespace, reg.actor_id, spec, &ShmLimits::default()) {
            Ok(end) if end.learner_present() => {
                tracing::info!(namespace = %reg.shm_namespace, "sending over iceoryx2");
                return Ok(Box::new(end));
            }
            Ok(_) if opts.transport == TransportChoice::Shm => bail!("no learner on iceoryx2 namespace `{}` on this host", reg.shm_namespace),
            Err(e) if opts.transport == TransportChoice::Shm => return Err(e.into()),
            _ => tracing::info!("the learner's shared memory is not here; falling back to gRPC"),
        }
    } else if opts.transport == TransportChoice::Shm {
        bail!("--transport iceoryx2, but the learner offers no shared memory");
    }
    let options = GrpcOptions { token: opts.token.clone(), client_tls: opts.client_tls()?, ..Default::default() };
    Ok(Box::new(GrpcActor::connect(&opts.learner_url, reg.actor_id, spec, options)?))
}

fn serve_metrics(addr: SocketAddr, counters: &Arc<ActorCounters>) -> anyhow::Result<pnp_telemetry::MetricsServer> {
    let m = pnp_telemetry::Metrics::new("actor");
    let c = Arc::clone(counters);
    let (steps, chunks, version, regs) = (
        m.gauge("actor_env_steps", "environment steps since start"),
        m.gauge("actor_chunks", "rollout chunks sent"),
        m.gauge("actor_policy_version", "policy version in use"),
        m.gauge("actor_registrations", "registrations with the learner"),
    );
    // The counters live in the work loop; a small thread mirrors them into the registry.
    std::thread::spawn(move || loop {
        steps.set(c.env_steps.load(Ordering::Relaxed) as f64);
        chunks.set(c.chunks.load(Ordering::Relaxed) as f64);
        version.set(c.policy_version.load(Ordering::Relaxed) as f64);
        regs.set(c.registrations.load(Ordering::Relaxed) as f64);
        std::thread::sleep(Duration::from_millis(500));
    });
    Ok(pnp_telemetry::serve(addr, m)?)
}

#[cfg(test)]
mod tests {
    use super::{ShmHealth, SHM_WEIGHT_MISSES};

    #[test]
    fn iceoryx2_is_given_up_on_one_namespace_after_repeated_weight_misses_only() {
        let mut h = ShmHealth::default();
        assert!(h.usable("ns-1"));
        for _ in 0..SHM_WEIGHT_MISSES - 1 {
            h.assignment_ended("ns-1", true, false);
        }
        assert!(h.usable("ns-1"), "not yet");
        // An assignment that got weights clears the count.
        h.assignment_ended("ns-1", false, true);
        for _ in 0..SHM_WEIGHT_MISSES - 1 {
            h.assignment_ended("ns-1", true, false);
        }
        assert!(h.usable("ns-1"));
        // Weights that came and then stopped coming count too.
        h.assignment_ended("ns-1", true, true);
        assert!(!h.usable("ns-1"), "given up after {SHM_WEIGHT_MISSES} misses in a row");
        // Other work ending (no weights needed) neither counts nor clears.
        h.assignment_ended("ns-1", false, false);
        assert!(!h.usable("ns-1"));
        // Another learner's namespace is tried again.
        assert!(h.usable("ns-2"));
        h.assignment_ended("ns-2", false, true);
        assert!(h.usable("ns-2"));
    }
}
