//! `pnp train`: an embedded single-host cluster. Starts the discriminator, the learner and N
//! actors as child processes of this binary (iceoryx2 between learner and actors, free
//! loopback ports, a fresh token), starts the run through the control API, prints its progress
//! until it ends, and stops the processes gracefully (SIGTERM).
//!
//! Interrupted (SIGTERM, as `timeout` and service managers send, or Ctrl-C), it stops in order:
//! the run first, through the control API, so that it checkpoints and ends `stopped`, then the
//! processes. The children run in their own process group, so a terminal's Ctrl-C reaches only
//! this process, and each gets SIGTERM from the kernel if this process dies (PR_SET_PDEATHSIG),
//! so that not even a `kill -9` of `pnp train` leaves them running.
//!
//! `pnp train --in-process` runs the same roles as threads of this one process
//! ([`start_in_process`]), over the same transports on loopback.

use std::net::{SocketAddr, TcpListener};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use pnp_common::DeviceName;
use pnp_proto::v1 as pb;

use crate::ctl::{self, Ctl};

#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// A preset (`small`, `thesis`) or a run-spec file.
    pub spec: String,
    /// `KEY=VALUE` overrides of the spec (`RunSpec::with_overrides`).
    pub sets: Vec<String>,
    pub runs_dir: PathBuf,
    /// Overrides the spec's `cluster.actors` when set.
    pub actors: Option<usize>,
    /// `iceoryx2` (default) or `grpc` between the learner and the actors.
    pub transport: String,
    pub log_format: String,
    /// One process: discriminator, learner and actors as threads of this process
    /// ([`start_in_process`]) instead of child processes.
    pub in_process: bool,
    /// Go on with this interrupted or stopped run (its own spec) instead of starting one.
    pub resume: Option<String>,
    /// Start a fresh run even where an interrupted run of the same spec could be resumed.
    pub new: bool,
}

/// The cluster's processes; dropping it stops them (SIGTERM, then SIGKILL after 10 s).
pub struct Cluster {
    pub children: Vec<(String, Child)>,
    pub control_url: String,
    pub token: String,
    /// What restarting a child needs: the binary, the log folder and each child's arguments.
    exe: PathBuf,
    logs: PathBuf,
    args: Vec<Vec<String>>,
    /// When each child was restarted, newest last (within [`RESTART_WINDOW`]).
    restarts: Vec<Vec<Instant>>,
}

/// A role that dies is restarted at most this many times within [`RESTART_WINDOW`]: a role
/// that keeps dying at once is given up on, one killed now and then is always brought back.
pub(crate) const MAX_RESTARTS: usize = 5;
pub(crate) const RESTART_WINDOW: Duration = Duration::from_secs(10 * 60);

/// Starts one role of the binary, its output appended to `<logs>/<name>.log`, in its own
/// process group, with SIGTERM from the kernel if this process dies.
fn spawn_role(exe: &Path, logs: &Path, token: &str, name: &str, args: &[String]) -> anyhow::Result<Child> {
    let log = std::fs::OpenOptions::new().create(true).append(true).open(logs.join(format!("{name}.log")))?;
    let mut cmd = Command::new(exe);
    cmd.args(args).env("PNP_TOKEN", token).stdin(Stdio::null()).stdout(log.try_clone()?).stderr(log).process_group(0);
    // SAFETY: prctl is async-signal-safe; the closure allocates nothing.
    unsafe {
        cmd.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    cmd.spawn().with_context(|| format!("starting {name}"))
}

impl Drop for Cluster {
    fn drop(&mut self) {
        for (_, c) in &self.children {
            let _ = Command::new("kill").arg("-TERM").arg(c.id().to_string()).status();
        }
        let t0 = Instant::now();
        for (name, c) in &mut self.children {
            while t0.elapsed() < Duration::from_secs(10) {
                if let Ok(Some(_)) = c.try_wait() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            if let Ok(None) = c.try_wait() {
                tracing::warn!(process = %name, "did not stop after SIGTERM; killing");
                let _ = c.kill();
                let _ = c.wait();
            }
        }
    }
}

fn free_port() -> anyhow::Result<u16> {
    Ok(TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

fn token() -> String {
    use rand::Rng;
    let mut rng = rand::rng();
    (0..32).map(|_| format!("{:x}", rng.random_range(0..16u8))).collect()
}

/// A started cluster, as processes or as threads; dropping it stops it.
trait Running {
    /// The control API's URL and the token.
    fn control(&self) -> (String, String);
    /// Restarts the roles that died; says what it did, one line each. An error when a role
    /// keeps dying.
    fn supervise(&mut self) -> anyhow::Result<Vec<String>> {
        Ok(Vec::new())
    }
}

impl Running for Cluster {
    fn control(&self) -> (String, String) {
        (self.control_url.clone(), self.token.clone())
    }

    fn supervise(&mut self) -> anyhow::Result<Vec<String>> {
        let mut said = Vec::new();
        for i in 0..self.children.len() {
            let status = match self.children[i].1.try_wait() {
                Ok(Some(status)) => status,
                _ => continue,
            };
            let name = self.children[i].0.clone();
            let log = self.logs.join(format!("{name}.log"));
            let recent = &mut self.restarts[i];
            recent.retain(|t| t.elapsed() < RESTART_WINDOW);
            if recent.len() >= MAX_RESTARTS {
                bail!("{name} died {} times within {} minutes ({status}); giving up (its log: {})", MAX_RESTARTS + 1, RESTART_WINDOW.as_secs() / 60, log.display());
            }
            recent.push(Instant::now());
            let child = spawn_role(&self.exe, &self.logs, &self.token, &name, &self.args[i])?;
            self.children[i].1 = child;
            let what = match name.as_str() {
                "learner" => "the run resumes from its newest checkpoint",
                "discriminator" => "it resumes from its checkpoint; the learner retries meanwhile",
                _ => "it registers again and gets the newest weights",
            };
            said.push(format!(
                "{name} exited ({status}); restarted it ({} of at most {MAX_RESTARTS} in {} minutes): {what} (its log: {})",
                self.restarts[i].len(),
                RESTART_WINDOW.as_secs() / 60,
                log.display()
            ));
        }
        Ok(said)
    }
}

/// The cluster's roles as threads of this process: the same discriminator service, learner and
/// actors, over the same gRPC and iceoryx2 (or gRPC) transports as the processes, on loopback.
/// Dropping it stops the actors, then the learner (which checkpoints), then the discriminator.
pub struct InProcess {
    pub control_url: String,
    pub token: String,
    disc: Option<crate::discriminator::DiscServer>,
    learner: Option<(Arc<AtomicBool>, std::thread::JoinHandle<anyhow::Result<()>>)>,
    actors: Vec<(Arc<AtomicBool>, std::thread::JoinHandle<anyhow::Result<()>>)>,
}

impl Running for InProcess {
    fn control(&self) -> (String, String) {
        (self.control_url.clone(), self.token.clone())
    }

    /// Threads are not restarted: a role thread that ends while the job runs (an error it
    /// cannot retry, or a panic) ends the job with what it said, rather than leaving the run
    /// waiting for it.
    fn supervise(&mut self) -> anyhow::Result<Vec<String>> {
        let ended = |t: &Option<(Arc<AtomicBool>, std::thread::JoinHandle<anyhow::Result<()>>)>| t.as_ref().is_some_and(|(_, t)| t.is_finished());
        if ended(&self.learner) {
            let (_, t) = self.learner.take().expect("checked");
            return Err(thread_end(t).context("the learner thread ended while the run went on"));
        }
        if let Some(i) = self.actors.iter().position(|(_, t)| t.is_finished()) {
            let (_, t) = self.actors.remove(i);
            return Err(thread_end(t).context(format!("actor thread {i} ended while the run went on")));
        }
        Ok(Vec::new())
    }
}

/// Why a finished role thread ended: its error, its panic's message, or that it returned.
fn thread_end(t: std::thread::JoinHandle<anyhow::Result<()>>) -> anyhow::Error {
    match t.join() {
        Ok(Ok(())) => anyhow::anyhow!("it returned"),
        Ok(Err(e)) => e,
        Err(panic) => {
            let msg = panic.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| panic.downcast_ref::<String>().cloned()).unwrap_or_else(|| "a panic".into());
            anyhow::anyhow!("it panicked: {msg}")
        }
    }
}

impl Drop for InProcess {
    fn drop(&mut self) {
        let join = |name: &str, (stop, t): (Arc<AtomicBool>, std::thread::JoinHandle<anyhow::Result<()>>)| {
            stop.store(true, Ordering::SeqCst);
            match t.join() {
                Ok(Ok(())) => {}
                Ok(Err(e)) => tracing::warn!(role = name, error = format!("{e:#}"), "ended with an error"),
                Err(_) => tracing::warn!(role = name, "panicked"),
            }
        };
        for a in self.actors.drain(..) {
            join("actor", a);
        }
        if let Some(l) = self.learner.take() {
            join("learner", l);
        }
        if let Some(d) = self.disc.take() {
            d.shutdown();
        }
    }
}

/// Starts the discriminator service, the learner and `actors` actors as threads of this process;
/// returns once the control API answers. libtorch keeps its default threads, as in the learner
/// and discriminator processes (behaviour cloning and the discriminator's training are not
/// bit-identical across thread counts; the actors' batch-of-one inference is, and the PPO update
/// sets one thread itself).
pub fn start_in_process(runs_dir: &Path, actors: usize, transport: &str, disc_device: DeviceName) -> anyhow::Result<InProcess> {
    std::fs::create_dir_all(runs_dir)?;
    let token = token();
    let disc = crate::discriminator::DiscServer::start(crate::discriminator::DiscServerOptions {
        listen: addr("127.0.0.1:0"),
        state_dir: runs_dir.join("discriminator"),
        token: Some(token.clone()),
        device: disc_device.open()?,
        tls: None,
    })?;
    let (control, actor) = (free_port()?, free_port()?);
    let opts = crate::learner::LearnerOptions {
        runs_dir: runs_dir.to_path_buf(),
        control_listen: addr(&format!("127.0.0.1:{control}")),
        actor_listen: addr(&format!("127.0.0.1:{actor}")),
        discriminator_url: format!("http://{}", disc.local_addr()),
        shm_namespace: (transport == "iceoryx2").then(|| format!("pnp-train-{}", std::process::id())),
        token: Some(token.clone()),
        metrics_listen: None,
        start: None,
        heartbeat_timeout: Duration::from_secs_f64(crate::learner::DEFAULT_HEARTBEAT_TIMEOUT_S),
        checkpoint_every: crate::learner::DEFAULT_CHECKPOINT_EVERY,
        tls: None,
        discriminator_ca: None,
        device: None,
    };
    let mut cluster = InProcess { control_url: format!("http://127.0.0.1:{control}"), token: token.clone(), disc: Some(disc), learner: None, actors: Vec::new() };
    let stop = Arc::new(AtomicBool::new(false));
    let s = Arc::clone(&stop);
    let learner = std::thread::Builder::new().name("pnp-learner".into()).spawn(move || crate::learner::run(&opts, s))?;
    cluster.learner = Some((stop, learner));
    let choice = if transport == "iceoryx2" { crate::actor::TransportChoice::Shm } else { crate::actor::TransportChoice::Grpc };
    for i in 0..actors {
        let opts = crate::actor::ActorOptions {
            learner_url: format!("http://127.0.0.1:{actor}"),
            name: format!("embedded/{i}"),
            token: Some(token.clone()),
            transport: choice,
            metrics_listen: None,
            tls_ca: None,
        };
        let stop = Arc::new(AtomicBool::new(false));
        let s = Arc::clone(&stop);
        let t = std::thread::Builder::new().name(format!("pnp-workcell-{i}")).spawn(move || crate::actor::run(&opts, &s))?;
        cluster.actors.push((stop, t));
    }
    let t0 = Instant::now();
    loop {
        if let Ok(c) = Ctl::connect(&cluster.control_url, Some(token.clone())) {
            if c.health().is_ok() {
                break;
            }
        }
        if cluster.learner.as_ref().is_some_and(|(_, t)| t.is_finished()) {
            let (_, t) = cluster.learner.take().expect("checked");
            return Err(thread_end(t).context("the learner ended at start"));
        }
        if t0.elapsed() > Duration::from_secs(60) {
            bail!("the learner's control API did not come up within 60 s");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    Ok(cluster)
}

/// Starts discriminator (on `disc_device`), learner and `actors` actors; returns once the
/// control API answers.
pub fn start_cluster(exe: &Path, runs_dir: &Path, actors: usize, transport: &str, log_format: &str, disc_device: DeviceName) -> anyhow::Result<Cluster> {
    Ok(start_cluster_serving_metrics(exe, runs_dir, actors, transport, log_format, false, disc_device)?.0)
}

/// As [`start_cluster`]; with `metrics`, the learner and each actor also serve Prometheus
/// metrics on a free loopback port, returned as `(role, address)` (learner first).
pub fn start_cluster_serving_metrics(exe: &Path, runs_dir: &Path, actors: usize, transport: &str, log_format: &str, metrics: bool, disc_device: DeviceName) -> anyhow::Result<(Cluster, Vec<(String, String)>)> {
    let mut served = Vec::new();
    let mut metrics_arg = |role: &str| -> anyhow::Result<Vec<String>> {
        if !metrics {
            return Ok(Vec::new());
        }
        let addr = format!("127.0.0.1:{}", free_port()?);
        served.push((role.to_string(), addr.clone()));
        Ok(vec!["--metrics-listen".into(), addr])
    };
    std::fs::create_dir_all(runs_dir)?;
    let logs = runs_dir.join("cluster-logs");
    std::fs::create_dir_all(&logs)?;
    let (control, actor, disc) = (free_port()?, free_port()?, free_port()?);
    let token = token();
    let ns = format!("pnp-train-{}", std::process::id());
    let mut cluster = Cluster {
        children: Vec::new(),
        control_url: format!("http://127.0.0.1:{control}"),
        token: token.clone(),
        exe: exe.to_path_buf(),
        logs: logs.clone(),
        args: Vec::new(),
        restarts: Vec::new(),
    };
    let spawn = |cluster: &mut Cluster, name: &str, args: Vec<String>| -> anyhow::Result<()> {
        // A fresh log per job; a restart appends to it.
        std::fs::File::create(logs.join(format!("{name}.log")))?;
        let child = spawn_role(exe, &logs, &token, name, &args)?;
        cluster.children.push((name.to_string(), child));
        cluster.args.push(args);
        cluster.restarts.push(Vec::new());
        Ok(())
    };
    let lf = log_format.to_string();
    spawn(
        &mut cluster,
        "discriminator",
        vec!["discriminator".into(), "--state".into(), runs_dir.join("discriminator").display().to_string(), "--listen".into(), format!("127.0.0.1:{disc}"), "--device".into(), disc_device.to_string(), "--log-format".into(), lf.clone()],
    )?;
    let mut learner = vec![
        "learner".into(),
        "--runs".into(),
        runs_dir.display().to_string(),
        "--listen".into(),
        format!("127.0.0.1:{control}"),
        "--actor-listen".into(),
        format!("127.0.0.1:{actor}"),
        "--discriminator".into(),
        format!("http://127.0.0.1:{disc}"),
        "--log-format".into(),
        lf.clone(),
    ];
    if transport == "iceoryx2" {
        learner.extend(["--shm-namespace".into(), ns.clone()]);
    }
    learner.extend(metrics_arg("learner")?);
    spawn(&mut cluster, "learner", learner)?;
    let actor_transport = if transport == "iceoryx2" { "iceoryx2" } else { "grpc" };
    for i in 0..actors {
        let extra = metrics_arg(&format!("actor-{i}"))?;
        spawn(
            &mut cluster,
            &format!("actor-{i}"),
            [
                vec![
                "actor".into(),
                "--learner".into(),
                format!("http://127.0.0.1:{actor}"),
                "--name".into(),
                format!("embedded/{i}"),
                "--transport".into(),
                actor_transport.into(),
                "--log-format".into(),
                lf.clone(),
                ],
                extra,
            ]
            .concat(),
        )?;
    }
    let t0 = Instant::now();
    loop {
        if let Ok(c) = Ctl::connect(&cluster.control_url, Some(token.clone())) {
            if c.health().is_ok() {
                break;
            }
        }
        for (name, c) in &mut cluster.children {
            if let Ok(Some(status)) = c.try_wait() {
                let log = logs.join(format!("{name}.log"));
                // Its last words say why (a held runs directory, a port in use, a bad spec).
                let text = std::fs::read_to_string(&log).unwrap_or_default();
                let last = text.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("").trim();
                bail!("{name} exited at start ({status}): {last}\n(its log: {})", log.display());
            }
        }
        if t0.elapsed() > Duration::from_secs(60) {
            bail!("the learner's control API did not come up within 60 s; see {}", logs.display());
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    Ok((cluster, served))
}

/// Which run this job drives: `Some(id)` to go on with an interrupted or stopped one, `None` to
/// start a fresh one. Runs a job left behind (killed: `running`; interrupted: `stopped`) are
/// never taken silently: by default the newest one of the same spec is resumed and the terminal
/// says so; with `--new` a fresh run starts and the interrupted ones are left `stopped`, for a
/// later `--resume`. Works on the registry before any learner starts, after checking that no
/// learner holds the directory.
fn choose_run(opts: &TrainOptions, spec: &pnp_common::runspec::RunSpec) -> anyhow::Result<Option<String>> {
    use crate::registry::{LearnerLease, PhaseStatus, RunStatus, RunStore};
    crate::learner::storage::check_writable(&opts.runs_dir)?;
    // A live learner owns the registry: say so now, before touching it.
    LearnerLease::check(&opts.runs_dir)?;
    let store = RunStore::open(&opts.runs_dir)?;
    let unfinished = store.registry.runs_with_status(&[RunStatus::Running, RunStatus::Stopping, RunStatus::Stopped])?;
    let resume_cmd = |id: &str| format!("pnp train {} --runs {} --resume {id}", opts.spec, opts.runs_dir.display());
    // The resolved spec as the run would store it, to tell "the same job again" from another.
    let same_spec = |r: &crate::registry::RunRecord| serde_json::to_value(&r.spec).ok() == serde_json::to_value(spec).ok();
    let chosen = match (&opts.resume, opts.new) {
        (Some(_), true) => bail!("--resume and --new exclude each other"),
        (Some(id), false) => {
            let Some(r) = unfinished.iter().find(|r| &r.id == id) else {
                let known: Vec<String> = unfinished.iter().map(|r| format!("{} ({})", r.id, r.status)).collect();
                let status = store.registry.run(id).map(|r| r.status.to_string()).unwrap_or_else(|_| "not in this runs directory".into());
                bail!("--resume {id}: that run is {status}; runs that can be resumed here: {}", if known.is_empty() { "none".to_string() } else { known.join(", ") });
            };
            Some(r.clone())
        }
        (None, true) => None,
        (None, false) => unfinished.iter().filter(|r| same_spec(r)).max_by_key(|r| r.seq).cloned(),
    };
    // Runs a killed job left `running` would be taken first by the learner, ahead of this job's
    // run: all but the chosen one are stopped (their checkpoints stay) and named.
    for r in unfinished.iter().filter(|r| r.status.is_active() && chosen.as_ref().is_none_or(|c| c.id != r.id)) {
        for p in store.registry.phases(&r.id)? {
            if p.status == PhaseStatus::Running {
                store.registry.stop_phase(&r.id, p.phase, None)?;
            }
        }
        if r.status == RunStatus::Running {
            store.registry.set_run_status(&r.id, RunStatus::Stopping, None)?;
        }
        store.registry.set_run_status(&r.id, RunStatus::Stopped, None)?;
        println!("run {} was interrupted; left stopped with its checkpoints (go on with it: {})", r.id, resume_cmd(&r.id));
    }
    for r in unfinished.iter().filter(|r| r.status == RunStatus::Stopped && chosen.as_ref().is_none_or(|c| c.id != r.id)) {
        println!("run {} is stopped (go on with it: {})", r.id, resume_cmd(&r.id));
    }
    let Some(r) = chosen else { return Ok(None) };
    let at = store.registry.phases(&r.id)?.into_iter().find(|p| p.status != PhaseStatus::Completed).map_or("-".to_string(), |p| p.phase.as_str().to_string());
    println!("resuming run {} ({}, in phase {at}; it goes on from its checkpoints with its own spec; `--new` starts a fresh run instead)", r.id, r.status);
    if r.status == RunStatus::Stopped {
        store.registry.set_run_status(&r.id, RunStatus::Queued, None)?;
    }
    Ok(Some(r.id.clone()))
}

/// Runs one spec to its end on an embedded cluster; returns the final run.
pub fn train(opts: &TrainOptions) -> anyhow::Result<pb::Run> {
    let mut spec = pnp_common::runspec::RunSpec::load(&opts.spec)?.with_overrides(&opts.sets, &opts.spec)?;
    if let Some(n) = opts.actors {
        spec.cluster.actors = n;
    }
    spec.cluster.transport = match opts.transport.as_str() {
        "iceoryx2" => pnp_common::runspec::TransportKind::Iceoryx2,
        "grpc" => pnp_common::runspec::TransportKind::Grpc,
        t => bail!("unknown transport `{t}`: expected iceoryx2 or grpc"),
    };
    spec.validate().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    // Set on SIGTERM or SIGINT from here on: the run is then stopped in order.
    let interrupted = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(sig, Arc::clone(&interrupted))?;
    }
    // Both devices are checked before any process starts: a GPU this machine lacks is a clear
    // error now, not a discriminator that fails at every restart.
    for (key, d) in [("cluster.learner_device", spec.cluster.learner_device), ("cluster.discriminator_device", spec.cluster.discriminator_device)] {
        d.open().with_context(|| format!("`{key} = \"{d}\"` of spec {}", opts.spec))?;
    }
    let resume = choose_run(opts, &spec)?;
    let (mut cluster, logs): (Box<dyn Running>, String) = if opts.in_process {
        (Box::new(start_in_process(&opts.runs_dir, spec.cluster.actors, &opts.transport, spec.cluster.discriminator_device)?), opts.runs_dir.join("cluster-logs/in-process.log").display().to_string())
    } else {
        let exe = std::env::current_exe()?;
        (Box::new(start_cluster(&exe, &opts.runs_dir, spec.cluster.actors, &opts.transport, &opts.log_format, spec.cluster.discriminator_device)?), opts.runs_dir.join("cluster-logs").display().to_string())
    };
    let (control_url, token) = cluster.control();
    let c = Ctl::connect(&control_url, Some(token.clone()))?;
    let how = if opts.in_process { "in this process" } else { "as processes" };
    let run = match resume {
        Some(id) => {
            let run = c.status(&id)?;
            println!("run {} resumed ({} actor(s) over {}, {how}); logs in {logs}", run.run_id, spec.cluster.actors, opts.transport);
            run
        }
        None => {
            let spec_file = opts.runs_dir.join(format!(".spec-{}.json", std::process::id()));
            std::fs::write(&spec_file, spec.to_json())?;
            let run = c.start(&spec_file.display().to_string());
            let _ = std::fs::remove_file(&spec_file);
            let run = run?;
            println!("run {} started ({} actor(s) over {}, {how}); logs in {logs}", run.run_id, spec.cluster.actors, opts.transport);
            run
        }
    };
    let last = watch_until_done_or_interrupted(&c, cluster.as_mut(), &control_url, &token, &run.run_id, &interrupted);
    drop(cluster);
    let last = last?;
    println!("run {} {}; artifacts in {}", last.run_id, ctl::status_name(last.status), last.artifacts_dir);
    if !interrupted.load(Ordering::SeqCst) && ctl::status_name(last.status) == "stopped" {
        // Stopped by the learner itself: paused, with why (storage that took no more writes).
        bail!(
            "run {} {}. Go on with it: pnp train {} --runs {} --resume {}",
            last.run_id,
            if last.error.is_empty() { "was stopped" } else { &last.error },
            opts.spec,
            opts.runs_dir.display(),
            last.run_id
        );
    }
    if interrupted.load(Ordering::SeqCst) {
        let at = last.phases.iter().find(|p| ctl::status_name(p.status) != "completed").map_or("-", |p| p.name.as_str());
        bail!(
            "interrupted: run {} ended `{}` in phase {at} (its artifacts and checkpoints are under {}); every process of the cluster has stopped. Go on with it: pnp train {} --runs {} --resume {}",
            last.run_id,
            ctl::status_name(last.status),
            last.artifacts_dir,
            opts.spec,
            opts.runs_dir.display(),
            last.run_id
        );
    }
    Ok(last)
}

/// How long a stopped run may take to checkpoint and end before its processes are stopped anyway.
const STOP_GRACE: Duration = Duration::from_secs(60);

/// Prints the run's progress until it ends, restarting roles that die (a restarted learner
/// resumes the run, and the watch reconnects to it); on SIGTERM or SIGINT asks the learner to
/// stop the run (it checkpoints and ends `stopped`) and waits for that, at most [`STOP_GRACE`].
fn watch_until_done_or_interrupted(c: &Ctl, cluster: &mut dyn Running, control_url: &str, token: &str, run_id: &str, interrupted: &AtomicBool) -> anyhow::Result<pb::Run> {
    let watcher = || {
        let (tx, rx) = mpsc::channel();
        let (url, token, id) = (control_url.to_string(), token.to_string(), run_id.to_string());
        std::thread::spawn(move || {
            let r = Ctl::connect(&url, Some(token)).and_then(|w| w.watch(&id, |ev| println!("{}", ctl::describe(ev))));
            let _ = tx.send(r);
        });
        rx
    };
    let mut rx = watcher();
    let mut stop_asked: Option<Instant> = None;
    // When the last role restart happened: a watch that breaks soon after reconnects.
    let mut restarted: Option<Instant> = None;
    loop {
        match rx.recv_timeout(Duration::from_millis(200)) {
            Ok(Ok(run)) => return Ok(run),
            Ok(Err(e)) => {
                // The learner went away under the watch: once it is back (restarted), watch again.
                if stop_asked.is_none() && wait_for_learner(c, cluster, &mut restarted)? {
                    rx = watcher();
                    continue;
                }
                return Err(e.context(format!("watching run {run_id}")));
            }
            Err(mpsc::RecvTimeoutError::Disconnected) => bail!("watching run {run_id}: the watcher ended without an answer"),
            Err(mpsc::RecvTimeoutError::Timeout) => {}
        }
        if stop_asked.is_none() {
            for line in cluster.supervise()? {
                println!("{line}");
                restarted = Some(Instant::now());
            }
        }
        match stop_asked {
            None if interrupted.load(Ordering::SeqCst) => {
                println!("interrupted: stopping run {run_id} (it saves a checkpoint and ends `stopped`), then the cluster's processes");
                if let Err(e) = c.stop(run_id) {
                    eprintln!("stopping run {run_id} through the control API: {e:#}; stopping the processes");
                    return c.status(run_id);
                }
                stop_asked = Some(Instant::now());
            }
            Some(t) if t.elapsed() > STOP_GRACE => {
                eprintln!("run {run_id} did not stop within {} s; stopping the processes", STOP_GRACE.as_secs());
                return c.status(run_id);
            }
            _ => {}
        }
    }
}

/// After a broken watch: supervises for up to 30 s, and says whether a role was restarted in
/// the last two minutes and the control API answers again (then the watch reconnects; a break
/// with no restart behind it is the caller's error).
fn wait_for_learner(c: &Ctl, cluster: &mut dyn Running, restarted: &mut Option<Instant>) -> anyhow::Result<bool> {
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(30) {
        for line in cluster.supervise()? {
            println!("{line}");
            *restarted = Some(Instant::now());
        }
        let recent = restarted.is_some_and(|t| t.elapsed() < Duration::from_secs(120));
        if recent && c.health().is_ok() {
            return Ok(true);
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    Ok(false)
}

/// The address a role binds by default, parsed.
pub fn addr(s: &str) -> SocketAddr {
    s.parse().expect("a valid default address")
}
