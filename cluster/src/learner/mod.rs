//! The learner (`pnp learner`): the coordinator of runs. It serves the control API, takes runs
//! from the registry one at a time (resuming any a crashed learner left running), and drives
//! each phase through the actors and the discriminator service (`phases`). Stop is graceful:
//! the update in hand finishes, a checkpoint is written, the actors are released.

pub(crate) mod actors;
pub mod control;
pub(crate) mod inbox;
mod phases;
mod progress;
mod reward_versions;
mod stage2_reward;
pub mod storage;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use pnp_common::runspec::{Phase, RunSpec};
use pnp_common::DeviceName;
use crate::registry::{PhaseStatus, RunStatus, RunStore};
use pnp_proto::LayoutHash;
use pnp_transport::StreamSpec;

use actors::Actors;
use phases::{PhaseEnd, RunCtx};
use progress::Progress;

/// Seconds of silence after which a learner drops an actor (`pnp learner`'s default).
pub const DEFAULT_HEARTBEAT_TIMEOUT_S: f64 = 5.0;
/// A PPO checkpoint every this many updates (`pnp learner`'s default).
pub const DEFAULT_CHECKPOINT_EVERY: u64 = 10;

#[derive(Debug, Clone)]
pub struct LearnerOptions {
    pub runs_dir: PathBuf,
    pub control_listen: SocketAddr,
    pub actor_listen: SocketAddr,
    pub discriminator_url: String,
    /// iceoryx2 namespace for actors on this host; `None`: gRPC only.
    pub shm_namespace: Option<String>,
    pub token: Option<String>,
    pub metrics_listen: Option<SocketAddr>,
    /// A run spec (preset or path) to start at boot when the registry holds no run yet.
    pub start: Option<String>,
    pub heartbeat_timeout: Duration,
    /// A PPO checkpoint every this many updates.
    pub checkpoint_every: u64,
    /// PEM certificate chain and key: the control API and the actor service serve TLS
    /// (rustls) with them.
    pub tls: Option<(PathBuf, PathBuf)>,
    /// A PEM CA certificate: the learner talks TLS to the discriminator (an `https://`
    /// `discriminator_url`) and trusts this CA.
    pub discriminator_ca: Option<PathBuf>,
    /// Where PPO runs for every run this learner trains; `None`: each run's
    /// `cluster.learner_device`.
    pub device: Option<DeviceName>,
}

/// Prometheus metrics of the learner.
pub struct LearnerMetrics {
    pub m: pnp_telemetry::Metrics,
    pub dropped_chunks: pnp_telemetry::CounterFamily,
    pub stale_labelled: pnp_telemetry::Counter,
    pub chunks_received: pnp_telemetry::Counter,
    pub chunks_used: pnp_telemetry::Counter,
    pub updates: pnp_telemetry::Counter,
    pub policy_version: pnp_telemetry::Gauge,
    pub diag: pnp_telemetry::GaugeFamily,
    pub live_actors: pnp_telemetry::Gauge,
    pub dropped_actors: pnp_telemetry::Gauge,
    pub refused_chunks: pnp_telemetry::GaugeFamily,
}

impl LearnerMetrics {
    fn new() -> Self {
        let m = pnp_telemetry::Metrics::new("learner");
        LearnerMetrics {
            dropped_chunks: m.counter_family(
                "learner_dropped_chunks",
                "chunks taken from the transports and not used, by reason (stale, duplicate_episode, wrong_length, superseded, actor_dropped, over_round, run_stopped)",
                "reason",
            ),
            chunks_received: m.counter("learner_chunks_received", "chunks taken from the transports by a phase (each is then used or dropped with a reason)"),
            chunks_used: m.counter("learner_chunks_used", "chunks that went into a PPO round, a dataset or an evaluation"),
            stale_labelled: m.counter("learner_stale_labelled_transitions", "transitions labelled by a newer reward net than their round's (reward_versions.rs)"),
            updates: m.counter("learner_updates", "PPO updates"),
            policy_version: m.gauge("learner_policy_version", "newest policy version published"),
            diag: m.gauge_family("learner_update", "diagnostics of the last update (PPO, discriminator, speed, policy lag)", "name"),
            live_actors: m.gauge("learner_live_actors", "actors heard from within the heartbeat timeout"),
            dropped_actors: m.gauge("learner_dropped_actors", "actors dropped after a heartbeat timeout, since start"),
            refused_chunks: m.gauge_family("learner_refused_chunks", "chunks refused at the transport boundary, by kind", "kind"),
            m,
        }
    }

    /// Actors alive and dropped, chunks refused at the transports (by kind).
    pub(crate) fn observe_actors(&self, actors: &Actors, inbox: &inbox::Inbox) {
        self.live_actors.set(actors.live() as f64);
        self.dropped_actors.set(actors.dropped() as f64);
        for (kind, n) in inbox.refused().refused_by_kind {
            self.refused_chunks.set(&kind, n as f64);
        }
    }

    pub fn observe_update(&self, diag: &[(String, f64)], version: u64) {
        self.updates.inc();
        self.policy_version.set(version as f64);
        for (k, v) in diag {
            if v.is_finite() {
                self.diag.set(k, *v);
            }
        }
    }
}

/// Runs the learner until `stop` is set.
pub fn run(opts: &LearnerOptions, stop: Arc<AtomicBool>) -> anyhow::Result<()> {
    crate::token::check_bind(&opts.control_listen, &opts.token, "control API")?;
    crate::token::check_bind(&opts.actor_listen, &opts.token, "actor service")?;
    storage::check_writable(&opts.runs_dir)?;
    let owner = format!("{}:{}", hostname(), std::process::id());
    // One learner per runs directory; the lease is held until this function returns.
    let _lease = crate::registry::LearnerLease::acquire(&opts.runs_dir, &owner)?;
    let store = RunStore::open(&opts.runs_dir)?;
    let progress = Arc::new(Progress::default());
    let metrics = Arc::new(LearnerMetrics::new());
    let _metrics_server = match opts.metrics_listen {
        Some(a) => Some(pnp_telemetry::serve(a, metrics.m.clone())?),
        None => None,
    };
    let wake = Arc::new((std::sync::Mutex::new(false), std::sync::Condvar::new()));
    let control = control::ControlServer::start(opts, Arc::clone(&progress), Arc::clone(&wake))?;
    tracing::info!(addr = %control.local_addr(), runs = %opts.runs_dir.display(), "control API listening");
    if let Some(spec) = &opts.start {
        if store.registry.list_runs()?.is_empty() {
            let spec = RunSpec::load(spec)?;
            let run = store.create_run(&spec)?;
            tracing::info!(run = %run.id, "started the boot run");
        }
    }
    let actors = Actors::new(opts.heartbeat_timeout, opts.shm_namespace.clone().unwrap_or_default());
    // Runs a crashed learner left running or stopping are resumed first.
    let mut resume: Vec<String> = store.registry.stale_runs(Duration::ZERO)?.into_iter().map(|r| r.id).collect();
    while !stop.load(Ordering::Relaxed) {
        let next = match resume.pop() {
            Some(id) => Some(id),
            None => store.registry.runs_with_status(&[RunStatus::Queued])?.into_iter().min_by_key(|r| r.seq).map(|r| r.id),
        };
        let Some(id) = next else {
            let (lock, cv) = &*wake;
            let g = lock.lock().unwrap();
            let (mut g, _) = cv.wait_timeout(g, Duration::from_millis(500)).unwrap();
            *g = false;
            continue;
        };
        let run = store.registry.claim_run(&id, &owner)?;
        tracing::info!(run = %run.id, attempt = run.attempts, "running");
        // A crash may have committed artifacts the registry has not recorded yet.
        for name in store.reconcile(&run.id)? {
            tracing::info!(run = %run.id, artifact = %name, "recorded an artifact committed before a crash");
        }
        if let Err(e) = execute(opts, &store, &run.id, &run.spec, &actors, &progress, &metrics, &stop) {
            end_with_error(&store, &opts.runs_dir, &run.id, None, &e);
        }
        actors.clear();
    }
    control.shutdown();
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn execute(opts: &LearnerOptions, store: &RunStore, run_id: &str, spec: &RunSpec, actors: &Arc<Actors>, progress: &Progress, metrics: &LearnerMetrics, stop: &AtomicBool) -> anyhow::Result<()> {
    let layout = pnp_workcell::task::obs::layout(&spec.layout_name()).context("observation layout")?;
    let device = match opts.device {
        Some(d) => d.open().context("pnp learner --device")?,
        None => spec.cluster.learner_device.open().context("the run's cluster.learner_device")?,
    };
    let hash = LayoutHash::from_hex(&layout.hash()).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let mut sspec = StreamSpec::new(hash, layout.dim() as u16, pnp_workcell::task::ACT_DIM as u16);
    sspec.send_timeout = Duration::from_secs(120);
    let tls = match &opts.tls {
        Some((cert, key)) => Some(crate::token::server_tls(cert, key)?),
        None => None,
    };
    let inbox = inbox::Inbox::open(sspec, opts.actor_listen, opts.token.clone(), tls, opts.shm_namespace.as_deref(), Arc::clone(actors))?;
    progress.set_run(run_id);
    let log = pnp_telemetry::RunLog::open(&store.artifacts.run_dir(run_id).join("logs")).ok();
    let stop_asked = || -> bool {
        stop.load(Ordering::Relaxed) || store.registry.run(run_id).map(|r| r.status == RunStatus::Stopping).unwrap_or(false)
    };
    // Policy versions count up across phases, and each claim of the run (a resume after a
    // crash) starts a million above the last: a blob a dead learner left in shared memory never
    // outranks the new learner's.
    let policy_version = store
        .registry
        .phases(run_id)?
        .iter()
        .filter_map(|p| p.metrics.as_ref()?.get("policy_version")?.as_u64())
        .max()
        .unwrap_or(0)
        + 1_000_000 * store.registry.run(run_id)?.attempts as u64;
    let mut ctx = RunCtx {
        store,
        run_id,
        spec,
        layout,
        hash,
        actors,
        inbox: &inbox,
        stop: &stop_asked,
        progress,
        disc_url: &opts.discriminator_url,
        disc_ca: opts.discriminator_ca.as_deref(),
        token: opts.token.clone(),
        policy_version,
        log,
        metrics,
        checkpoint_every: opts.checkpoint_every.max(1),
        device,
    };
    for &phase in &spec.phases {
        let rec = store.registry.phase(run_id, phase)?;
        if rec.status == PhaseStatus::Completed {
            continue;
        }
        if stop_asked() {
            break;
        }
        store.registry.start_phase(run_id, phase)?;
        tracing::info!(run = run_id, phase = phase.as_str(), "phase started");
        let heartbeat = heartbeat_thread(opts.runs_dir.clone(), run_id.to_string());
        let outcome = phases::run_phase(&mut ctx, phase);
        drop(heartbeat);
        metrics.live_actors.set(actors.live() as f64);
        match outcome {
            Ok(PhaseEnd::Completed(m)) => {
                store.registry.complete_phase(run_id, phase, &m)?;
                tracing::info!(run = run_id, phase = phase.as_str(), "phase completed");
            }
            Ok(PhaseEnd::Stopped) => {
                store.registry.stop_phase(run_id, phase, None)?;
                break;
            }
            Err(e) => {
                end_with_error(store, &opts.runs_dir, run_id, Some(phase), &e);
                return Ok(());
            }
        }
    }
    let status = store.registry.run(run_id)?.status;
    let all_done = spec.phases.iter().all(|p| store.registry.phase(run_id, *p).map(|r| r.status == PhaseStatus::Completed).unwrap_or(false));
    if all_done {
        store.registry.set_run_status(run_id, RunStatus::Completed, None)?;
        tracing::info!(run = run_id, "run completed");
    } else if status == RunStatus::Stopping || status == RunStatus::Running && !stop.load(Ordering::Relaxed) {
        store.registry.set_run_status(run_id, if status == RunStatus::Running { RunStatus::Stopping } else { status }, None).ok();
        store.registry.set_run_status(run_id, RunStatus::Stopped, None)?;
        tracing::info!(run = run_id, "run stopped");
    }
    // Process shutdown leaves the run `running`: the next learner resumes it.
    Ok(())
}

/// A run (in `phase`, if it had started one) ended with `e`. Storage that takes no more writes
/// pauses it: `stopped`, with why, to go on from its newest checkpoint once there is room
/// (every write is atomic, so what was saved is intact). Anything else fails it. Both are
/// logged with the reason, which the registry keeps for the terminal.
fn end_with_error(store: &RunStore, runs_dir: &std::path::Path, run_id: &str, phase: Option<Phase>, e: &anyhow::Error) {
    let msg = format!("{e:#}");
    let at = phase.map_or(String::new(), |p| format!("phase {}: ", p.as_str()));
    let Some(fault) = storage::fault_of(e) else {
        tracing::error!(run = run_id, error = %msg, "run failed");
        if let Some(p) = phase {
            let _ = store.registry.fail_phase(run_id, p, &msg);
        }
        if let Err(re) = store.registry.set_run_status(run_id, RunStatus::Failed, Some(&format!("{at}{msg}"))) {
            tracing::error!(run = run_id, error = %re, "could not record the failure");
        }
        return;
    };
    let why = format!("paused: {fault} under {} ({at}{msg}); what was saved is intact, and the run goes on from its newest checkpoint once there is room", runs_dir.display());
    tracing::error!(run = run_id, error = %msg, "{fault}: the run is paused (stopped with its checkpoints)");
    let paused = (|| -> Result<(), crate::registry::RegistryError> {
        if let Some(p) = phase {
            store.registry.stop_phase(run_id, p, None)?;
        }
        if store.registry.run(run_id)?.status == RunStatus::Running {
            store.registry.set_run_status(run_id, RunStatus::Stopping, Some(&why))?;
        }
        store.registry.set_run_status(run_id, RunStatus::Stopped, Some(&why))?;
        Ok(())
    })();
    if let Err(re) = paused {
        // The registry may sit on the same storage. The run then stays `running`, and the
        // learner resumes it when it next starts.
        tracing::error!(run = run_id, error = %re, "could not record the pause; the run stays `running` and is resumed when a learner next starts");
    }
}

/// Keeps the run's registry heartbeat fresh while a phase runs (its own registry connection).
struct Heartbeat {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn heartbeat_thread(root: PathBuf, run_id: String) -> Heartbeat {
    let stop = Arc::new(AtomicBool::new(false));
    let s = Arc::clone(&stop);
    let thread = std::thread::spawn(move || {
        let Ok(store) = RunStore::open(&root) else { return };
        while !s.load(Ordering::Relaxed) {
            let _ = store.registry.heartbeat(&run_id);
            for _ in 0..20 {
                if s.load(Ordering::Relaxed) {
                    return;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    });
    Heartbeat { stop, thread: Some(thread) }
}

fn hostname() -> String {
    std::fs::read_to_string("/etc/hostname").map(|s| s.trim().to_string()).unwrap_or_else(|_| "localhost".into())
}
