//! `pnp.v1.ControlService` on the learner: start, stop, get, list and watch runs, over the run
//! registry (its own connection), with gRPC health and reflection. Token required when set.

use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use pnp_common::runspec::RunSpec;
use crate::registry::{PhaseStatus, RunRecord, RunStatus, RunStore};
use pnp_proto::v1::control_service_server::{ControlService, ControlServiceServer};
use pnp_proto::v1::{self as pb};
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

use super::progress::Progress;
use super::LearnerOptions;

struct Svc {
    store: Arc<Mutex<RunStore>>,
    token: Option<String>,
    progress: Arc<Progress>,
    wake: Arc<(Mutex<bool>, Condvar)>,
}

pub struct ControlServer {
    rt: tokio::runtime::Runtime,
    addr: SocketAddr,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
}

impl ControlServer {
    pub fn start(opts: &LearnerOptions, progress: Arc<Progress>, wake: Arc<(Mutex<bool>, Condvar)>) -> anyhow::Result<ControlServer> {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).thread_name("pnp-control").enable_all().build()?;
        let store = Arc::new(Mutex::new(RunStore::open(&opts.runs_dir)?));
        let svc = Svc { store, token: opts.token.clone(), progress, wake };
        let listener = std::net::TcpListener::bind(opts.control_listen).map_err(|e| anyhow::anyhow!("control API: bind {}: {e}", opts.control_listen))?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        rt.block_on(async {
            let listener = tokio::net::TcpListener::from_std(listener)?;
            let (reporter, health) = tonic_health::server::health_reporter();
            reporter.set_serving::<ControlServiceServer<Svc>>().await;
            let reflection = tonic_reflection::server::Builder::configure()
                .register_encoded_file_descriptor_set(pnp_proto::FILE_DESCRIPTOR_SET)
                .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
                .build_v1()?;
            let incoming = tokio_stream::wrappers::TcpListenerStream::new(listener);
            let mut builder = tonic::transport::Server::builder();
            if let Some((cert, key)) = &opts.tls {
                builder = builder.tls_config(crate::token::server_tls(cert, key)?)?;
            }
            let fut = builder
                .add_service(health)
                .add_service(reflection)
                .add_service(ControlServiceServer::new(svc))
                .serve_with_incoming_shutdown(incoming, async {
                    let _ = rx.await;
                });
            tokio::spawn(async move {
                if let Err(e) = fut.await {
                    tracing::error!(error = %e, "control server failed");
                }
            });
            Ok::<_, anyhow::Error>(())
        })?;
        Ok(ControlServer { rt, addr, shutdown: Some(tx) })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    pub fn shutdown(mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        self.rt.shutdown_timeout(Duration::from_secs(2));
    }
}

fn check<T>(token: &Option<String>, req: &Request<T>, version: u32) -> Result<(), Status> {
    pnp_proto::guard::check_auth(token, req)?;
    pnp_proto::guard::check_protocol(version)
}

fn status_pb(s: RunStatus) -> pb::RunStatus {
    match s {
        RunStatus::Queued => pb::RunStatus::Pending,
        RunStatus::Running => pb::RunStatus::Running,
        RunStatus::Stopping => pb::RunStatus::Stopping,
        RunStatus::Stopped => pb::RunStatus::Stopped,
        RunStatus::Completed => pb::RunStatus::Completed,
        RunStatus::Failed => pb::RunStatus::Failed,
    }
}

fn phase_status_pb(s: PhaseStatus) -> pb::RunStatus {
    match s {
        PhaseStatus::Pending => pb::RunStatus::Pending,
        PhaseStatus::Running => pb::RunStatus::Running,
        PhaseStatus::Completed => pb::RunStatus::Completed,
        PhaseStatus::Failed => pb::RunStatus::Failed,
        PhaseStatus::Stopped => pb::RunStatus::Stopped,
    }
}

fn internal(e: impl std::fmt::Display) -> Status {
    Status::internal(e.to_string())
}

/// The run as the registry has it, with the running phase's live counters from the newest
/// progress report (the registry records a phase's counters when it ends).
fn run_live(store: &RunStore, progress: &Progress, r: &RunRecord) -> Result<pb::Run, Status> {
    let mut run = run_pb(store, r)?;
    if let Some(p) = progress.latest(&r.id) {
        if let Some(ph) = run.phases.iter_mut().find(|ph| ph.name == p.phase && ph.status == pb::RunStatus::Running as i32) {
            ph.env_steps = p.env_steps;
            ph.updates = p.updates;
            run.policy_version = run.policy_version.max(p.policy_version);
            run.reward_net_version = run.reward_net_version.max(p.reward_net_version);
        }
    }
    Ok(run)
}

fn run_pb(store: &RunStore, r: &RunRecord) -> Result<pb::Run, Status> {
    let phases = store.registry.phases(&r.id).map_err(internal)?;
    let num = |p: &crate::registry::PhaseRecord, k: &str| p.metrics.as_ref().and_then(|m| m.get(k)?.as_u64()).unwrap_or(0);
    let current = phases.iter().find(|p| p.status == PhaseStatus::Running).map(|p| p.phase.as_str().to_string()).unwrap_or_default();
    let layout = pnp_workcell::task::obs::layout(&r.spec.layout_name()).map(|l| l.hash()).unwrap_or_default();
    Ok(pb::Run {
        run_id: r.id.clone(),
        name: r.name.clone(),
        status: status_pb(r.status) as i32,
        current_phase: current,
        phases: phases
            .iter()
            .map(|p| pb::PhaseState {
                name: p.phase.as_str().to_string(),
                status: phase_status_pb(p.status) as i32,
                env_steps: num(p, "env_steps"),
                updates: num(p, "updates"),
                started_unix_ms: p.started_unix_ms.unwrap_or(0),
                finished_unix_ms: p.finished_unix_ms.unwrap_or(0),
            })
            .collect(),
        layout_hash: layout,
        policy_version: phases.iter().map(|p| num(p, "policy_version")).max().unwrap_or(0),
        reward_net_version: phases.iter().map(|p| num(p, "reward_net_version")).max().unwrap_or(0),
        env_steps: phases.iter().map(|p| num(p, "env_steps")).sum(),
        created_unix_ms: r.created_unix_ms,
        updated_unix_ms: r.updated_unix_ms,
        error: r.error.clone().unwrap_or_default(),
        artifacts_dir: store.artifacts.run_dir(&r.id).display().to_string(),
        spec_json: r.spec.to_json(),
    })
}

fn get(store: &RunStore, id: &str) -> Result<RunRecord, Status> {
    store.registry.run(id).map_err(|e| match e {
        crate::registry::RegistryError::UnknownRun(_) => Status::not_found(format!("unknown run `{id}`")),
        e => internal(e),
    })
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl ControlService for Svc {
    async fn start_run(&self, req: Request<pb::StartRunRequest>) -> Result<Response<pb::StartRunResponse>, Status> {
        let r = req.get_ref();
        check(&self.token, &req, r.protocol_version)?;
        let origin = "the StartRun spec";
        let spec = match pb::SpecFormat::try_from(r.format).unwrap_or(pb::SpecFormat::Unspecified) {
            pb::SpecFormat::Json => RunSpec::from_json_str(&r.spec, origin),
            pb::SpecFormat::Toml => RunSpec::from_toml_str(&r.spec, origin),
            pb::SpecFormat::Unspecified if r.spec.trim_start().starts_with('{') => RunSpec::from_json_str(&r.spec, origin),
            pb::SpecFormat::Unspecified => RunSpec::from_toml_str(&r.spec, origin),
        }
        .map_err(|e| Status::invalid_argument(e.to_string()))?;
        let store = self.store.lock().unwrap();
        let run = store.create_run(&spec).map_err(|e| Status::invalid_argument(e.to_string()))?;
        tracing::info!(run = %run.id, "run queued");
        let (lock, cv) = &*self.wake;
        *lock.lock().unwrap() = true;
        cv.notify_all();
        Ok(Response::new(pb::StartRunResponse { run: Some(run_pb(&store, &run)?) }))
    }

    async fn stop_run(&self, req: Request<pb::StopRunRequest>) -> Result<Response<pb::StopRunResponse>, Status> {
        let r = req.get_ref();
        check(&self.token, &req, r.protocol_version)?;
        let store = self.store.lock().unwrap();
        let run = get(&store, &r.run_id)?;
        let run = match run.status {
            RunStatus::Running => store.registry.set_run_status(&run.id, RunStatus::Stopping, None).map_err(internal)?,
            RunStatus::Queued => store.registry.set_run_status(&run.id, RunStatus::Stopped, None).map_err(internal)?,
            _ => run,
        };
        Ok(Response::new(pb::StopRunResponse { run: Some(run_pb(&store, &run)?) }))
    }

    async fn get_run(&self, req: Request<pb::GetRunRequest>) -> Result<Response<pb::Run>, Status> {
        let r = req.get_ref();
        check(&self.token, &req, r.protocol_version)?;
        let store = self.store.lock().unwrap();
        let run = get(&store, &r.run_id)?;
        Ok(Response::new(run_live(&store, &self.progress, &run)?))
    }

    async fn list_runs(&self, req: Request<pb::ListRunsRequest>) -> Result<Response<pb::ListRunsResponse>, Status> {
        let r = req.get_ref();
        check(&self.token, &req, r.protocol_version)?;
        let store = self.store.lock().unwrap();
        let mut runs = store.registry.list_runs().map_err(internal)?;
        runs.sort_by_key(|r| std::cmp::Reverse(r.seq));
        if r.limit > 0 {
            runs.truncate(r.limit as usize);
        }
        let runs = runs.iter().map(|r| run_live(&store, &self.progress, r)).collect::<Result<_, _>>()?;
        Ok(Response::new(pb::ListRunsResponse { runs }))
    }

    type WatchRunStream = BoxStream<pb::RunEvent>;

    async fn watch_run(&self, req: Request<pb::WatchRunRequest>) -> Result<Response<Self::WatchRunStream>, Status> {
        let r = req.get_ref();
        check(&self.token, &req, r.protocol_version)?;
        let id = r.run_id.clone();
        let first = {
            let store = self.store.lock().unwrap();
            run_pb(&store, &get(&store, &id)?)?
        };
        let (tx, rx) = tokio::sync::mpsc::channel(16);
        let store = Arc::clone(&self.store);
        let mut progress = self.progress.subscribe();
        tokio::spawn(async move {
            let now = || std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis() as i64).unwrap_or(0);
            let mut last = first;
            if tx.send(Ok(pb::RunEvent { run_id: id.clone(), time_unix_ms: now(), event: Some(pb::run_event::Event::State(last.clone())) })).await.is_err() {
                return;
            }
            loop {
                let final_ = matches!(pb::RunStatus::try_from(last.status), Ok(pb::RunStatus::Completed | pb::RunStatus::Stopped | pb::RunStatus::Failed));
                if final_ {
                    return;
                }
                tokio::select! {
                    changed = progress.changed() => {
                        if changed.is_err() { return; }
                        let p = progress.borrow_and_update().clone();
                        if let Some((run, p)) = p {
                            if run == id && tx.send(Ok(pb::RunEvent { run_id: id.clone(), time_unix_ms: now(), event: Some(pb::run_event::Event::Progress(p)) })).await.is_err() {
                                return;
                            }
                        }
                    }
                    _ = tokio::time::sleep(Duration::from_millis(500)) => {}
                }
                let state = {
                    let store = store.lock().unwrap();
                    match store.registry.run(&id) {
                        Ok(r) => run_pb(&store, &r).ok(),
                        Err(_) => None,
                    }
                };
                if let Some(s) = state {
                    let changed = s.status != last.status || s.current_phase != last.current_phase;
                    if changed && tx.send(Ok(pb::RunEvent { run_id: id.clone(), time_unix_ms: now(), event: Some(pb::run_event::Event::State(s.clone())) })).await.is_err() {
                        return;
                    }
                    last = s;
                }
            }
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))))
    }
}
