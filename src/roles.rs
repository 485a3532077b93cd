//! The service roles and the cluster commands of the CLI: `pnp learner | discriminator | actor |
//! ctl | train`. Each role runs until SIGTERM or SIGINT, then stops gracefully.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use pnp_cluster::{ctl, embedded, token};

#[derive(Args)]
pub struct Common {
    /// File holding the bearer token (else `PNP_TOKEN`; none: loopback only).
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Where to serve Prometheus `/metrics` (none: not served).
    #[arg(long)]
    pub metrics_listen: Option<SocketAddr>,
    /// `human` or `json` logs on stderr (`RUST_LOG` filters; default info).
    #[arg(long, default_value = "human")]
    pub log_format: String,
}

#[derive(Args)]
pub struct LearnerArgs {
    /// The run registry and artifact store.
    #[arg(long, default_value = "runs")]
    pub runs: PathBuf,
    /// Control API address.
    #[arg(long, default_value = pnp_cluster::DEFAULT_CONTROL_ADDR)]
    pub listen: SocketAddr,
    /// Actor service address.
    #[arg(long, default_value = pnp_cluster::DEFAULT_ACTOR_ADDR)]
    pub actor_listen: SocketAddr,
    /// The discriminator service.
    #[arg(long, default_value = "http://127.0.0.1:50053")]
    pub discriminator: String,
    /// iceoryx2 namespace for actors on this host (omit: gRPC only).
    #[arg(long)]
    pub shm_namespace: Option<String>,
    /// A run spec to start at boot when the registry has no run yet (preset or file).
    #[arg(long)]
    pub start: Option<String>,
    /// Seconds of silence after which an actor is dropped.
    #[arg(long, default_value_t = pnp_cluster::learner::DEFAULT_HEARTBEAT_TIMEOUT_S)]
    pub heartbeat_timeout_s: f64,
    /// A PPO checkpoint every this many updates (and at each phase's end and on stop).
    #[arg(long, default_value_t = pnp_cluster::learner::DEFAULT_CHECKPOINT_EVERY)]
    pub checkpoint_every: u64,
    /// PEM certificate chain: the control API and the actor service serve TLS (with --tls-key).
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA certificate to trust: talk TLS to the discriminator (use an https:// address in
    /// --discriminator).
    #[arg(long)]
    pub discriminator_ca: Option<PathBuf>,
    /// Where PPO and behaviour cloning run for every run this learner trains (`cpu`, `cuda`,
    /// `cuda:N`); without it, each run's `cluster.learner_device`. Actors stay on CPU.
    #[arg(long)]
    pub device: Option<pnp_common::DeviceName>,
    #[command(flatten)]
    pub common: Common,
}

#[derive(Args)]
pub struct DiscArgs {
    /// Checkpoints, replay buffers and demonstrations per run and phase.
    #[arg(long, default_value = "runs/discriminator")]
    pub state: PathBuf,
    #[arg(long, default_value = pnp_cluster::DEFAULT_DISCRIMINATOR_ADDR)]
    pub listen: SocketAddr,
    /// Where the discriminator trains: `cpu`, `cuda` or `cuda:N`.
    #[arg(long, default_value = "cpu")]
    pub device: pnp_common::DeviceName,
    /// PEM certificate chain: serve TLS (with --tls-key).
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    #[command(flatten)]
    pub common: Common,
}

#[derive(Args)]
pub struct ActorArgs {
    /// The learner's actor service.
    #[arg(long, default_value = "http://127.0.0.1:50052")]
    pub learner: String,
    /// Stable name (default: the host name); a restarted actor with the same name rejoins as itself.
    #[arg(long)]
    pub name: Option<String>,
    /// `auto` (shared memory when the learner is on this host), `iceoryx2` or `grpc`.
    #[arg(long, default_value = "auto")]
    pub transport: String,
    /// PEM CA certificate to trust: talk TLS to the learner (use an https:// address).
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    #[command(flatten)]
    pub common: Common,
}

#[derive(Args)]
pub struct CtlArgs {
    /// The learner's control API.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub addr: String,
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// PEM CA certificate to trust: talk TLS (use an https:// address).
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    #[command(subcommand)]
    pub what: CtlWhat,
}

#[derive(Subcommand)]
pub enum CtlWhat {
    /// Start a run: a preset (`small`, `thesis`) or a spec file (.toml / .json).
    Start {
        spec: String,
        /// Follow it until it ends.
        #[arg(long)]
        watch: bool,
        /// Override one setting of the spec, `KEY=VALUE` with a dotted key
        /// (`--set ppo.learning_rate=1e-4 --set seeds.base=3`); checked as strictly as a spec
        /// file, an unknown key refused with its path (docs/runs.md).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
    },
    /// Graceful stop: the update in hand finishes, a checkpoint is written.
    Stop { run: String },
    /// One run's state (JSON).
    Status { run: String },
    /// All runs, newest first.
    List,
    /// Stream a run's progress until it ends.
    Watch { run: String },
    /// The server's gRPC health (exit 0 when serving).
    Health,
}

#[derive(Args)]
pub struct TrainArgs {
    /// A preset (`default`, `small`, `thesis`) or a run-spec file.
    #[arg(default_value = "default")]
    pub spec: String,
    #[arg(long, default_value = "runs")]
    pub runs: PathBuf,
    /// Actors (default: the spec's `cluster.actors`).
    #[arg(long)]
    pub actors: Option<usize>,
    /// `iceoryx2` or `grpc` between the learner and the actors.
    #[arg(long, default_value = "iceoryx2")]
    pub transport: String,
    #[arg(long, default_value = "human")]
    pub log_format: String,
    /// Override a key of the spec, `--set ppo.learning_rate=1e-4 --set seeds.base=3` (dotted
    /// keys, TOML values, a bare word is a string), checked as a spec file is; the run stores
    /// the resolved spec.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// One process for experiments and debugging: the discriminator, the learner and the
    /// actors as threads of this process instead of child processes (the same code, transports
    /// and numbers).
    #[arg(long)]
    pub in_process: bool,
    /// Go on with this interrupted or stopped run (with its own spec) instead of starting one.
    /// Without it, the newest interrupted run of the same spec is resumed, and the terminal
    /// says so.
    #[arg(long, value_name = "RUN", conflicts_with = "new")]
    pub resume: Option<String>,
    /// Start a fresh run even where an interrupted run of the same spec could be resumed.
    #[arg(long)]
    pub new: bool,
}

pub fn init_logs(format: &str) -> Result<()> {
    let f: pnp_telemetry::LogFormat = format.parse().map_err(|e| anyhow::anyhow!("--log-format: {e}"))?;
    pnp_telemetry::init_tracing(f);
    Ok(())
}

/// Set on SIGTERM or SIGINT.
fn stop_flag() -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(sig, Arc::clone(&stop))?;
    }
    Ok(stop)
}

pub fn learner(a: LearnerArgs) -> Result<()> {
    init_logs(&a.common.log_format)?;
    let opts = pnp_cluster::learner::LearnerOptions {
        runs_dir: a.runs,
        control_listen: a.listen,
        actor_listen: a.actor_listen,
        discriminator_url: a.discriminator,
        shm_namespace: a.shm_namespace,
        token: token::load(a.common.token_file.as_deref())?,
        metrics_listen: a.common.metrics_listen,
        start: a.start,
        heartbeat_timeout: Duration::from_secs_f64(a.heartbeat_timeout_s.max(0.2)),
        checkpoint_every: a.checkpoint_every,
        tls: a.tls_cert.zip(a.tls_key),
        discriminator_ca: a.discriminator_ca,
        device: a.device,
    };
    pnp_cluster::learner::run(&opts, stop_flag()?)
}

pub fn discriminator(a: DiscArgs) -> Result<()> {
    init_logs(&a.common.log_format)?;
    let token = token::load(a.common.token_file.as_deref())?;
    token::check_bind(&a.listen, &token, "discriminator service")?;
    let stop = stop_flag()?;
    let server = pnp_cluster::discriminator::DiscServer::start(pnp_cluster::discriminator::DiscServerOptions {
        listen: a.listen,
        state_dir: a.state,
        token,
        device: a.device.open().context("pnp discriminator --device")?,
        tls: match (&a.tls_cert, &a.tls_key) {
            (Some(cert), Some(key)) => Some(token::server_tls(cert, key)?),
            _ => None,
        },
    })?;
    tracing::info!(addr = %server.local_addr(), tls = a.tls_cert.is_some(), "discriminator service listening");
    let _metrics = match a.common.metrics_listen {
        Some(addr) => {
            let m = pnp_telemetry::Metrics::new("discriminator");
            let stats = server.counters();
            let g = [
                m.gauge("disc_chunks_accepted", "generator chunks accepted"),
                m.gauge("disc_transitions_accepted", "generator transitions accepted"),
                m.gauge("disc_pushes", "PushGeneratorSamples calls that stored their chunks"),
                m.gauge("disc_trainings", "TrainDiscriminator calls that trained and checkpointed"),
                m.gauge("disc_updates", "discriminator gradient steps"),
            ];
            let served = pnp_telemetry::serve(addr, m)?;
            // The service counts in atomics; a small thread mirrors them into the registry.
            std::thread::spawn(move || loop {
                let v = [&stats.chunks_accepted, &stats.transitions_accepted, &stats.pushes, &stats.trainings, &stats.updates];
                for (gauge, n) in g.iter().zip(v) {
                    gauge.set(n.load(Ordering::Relaxed) as f64);
                }
                std::thread::sleep(Duration::from_millis(500));
            });
            Some(served)
        }
        None => None,
    };
    while !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(100));
    }
    server.shutdown();
    Ok(())
}

pub fn actor(a: ActorArgs) -> Result<()> {
    init_logs(&a.common.log_format)?;
    let name = match a.name {
        Some(n) => n,
        None => std::fs::read_to_string("/etc/hostname").map(|s| s.trim().to_string()).unwrap_or_else(|_| "actor".into()),
    };
    let opts = pnp_cluster::actor::ActorOptions {
        learner_url: a.learner,
        name,
        token: token::load(a.common.token_file.as_deref())?,
        transport: a.transport.parse().map_err(|e: String| anyhow::anyhow!("--transport: {e}"))?,
        metrics_listen: a.common.metrics_listen,
        tls_ca: a.tls_ca,
    };
    // One libtorch thread: inference is small and the physics wants the core.
    tch::set_num_threads(1);
    pnp_cluster::actor::run(&opts, &*stop_flag()?)
}

pub fn ctl(a: CtlArgs) -> Result<()> {
    let c = ctl::Ctl::connect_tls(&a.addr, token::load(a.token_file.as_deref())?, a.tls_ca.as_deref())?;
    match a.what {
        CtlWhat::Start { spec, watch, set } => {
            let run = c.start_with(&spec, &set)?;
            println!("{}", run.run_id);
            if watch {
                let last = c.watch(&run.run_id, |ev| println!("{}", ctl::describe(ev)))?;
                finish(&last)?;
            }
        }
        CtlWhat::Stop { run } => {
            let r = c.stop(&run)?;
            println!("{} {}", r.run_id, ctl::status_name(r.status));
        }
        CtlWhat::Status { run } => println!("{}", run_json(&c.status(&run)?)),
        CtlWhat::List => {
            for r in c.list()? {
                println!("{:<28} {:<10} {:<12} {} steps", r.run_id, ctl::status_name(r.status), if r.current_phase.is_empty() { "-" } else { &r.current_phase }, r.env_steps);
            }
        }
        CtlWhat::Watch { run } => {
            let last = c.watch(&run, |ev| println!("{}", ctl::describe(ev)))?;
            finish(&last)?;
        }
        CtlWhat::Health => {
            c.health()?;
            println!("serving");
        }
    }
    Ok(())
}

fn finish(r: &pnp_proto::v1::Run) -> Result<()> {
    println!("{} {}", r.run_id, ctl::status_name(r.status));
    if ctl::status_name(r.status) == "failed" {
        anyhow::bail!("run {} failed: {}", r.run_id, r.error);
    }
    Ok(())
}

/// A run as JSON for scripts: the fields people read, phases included.
pub fn run_json(r: &pnp_proto::v1::Run) -> String {
    let phases: Vec<_> = r
        .phases
        .iter()
        .map(|p| serde_json::json!({ "name": p.name, "status": ctl::status_name(p.status), "env_steps": p.env_steps, "updates": p.updates }))
        .collect();
    serde_json::json!({
        "run_id": r.run_id, "name": r.name, "status": ctl::status_name(r.status), "current_phase": r.current_phase,
        "phases": phases, "policy_version": r.policy_version, "reward_net_version": r.reward_net_version,
        "env_steps": r.env_steps, "error": r.error, "artifacts_dir": r.artifacts_dir, "layout_hash": r.layout_hash,
    })
    .to_string()
}

pub fn train(a: TrainArgs) -> Result<()> {
    let runs = std::path::absolute(&a.runs).context("--runs")?;
    if a.in_process {
        // The roles log into one file, as the processes log into theirs.
        let f: pnp_telemetry::LogFormat = a.log_format.parse().map_err(|e| anyhow::anyhow!("--log-format: {e}"))?;
        let logs = runs.join("cluster-logs");
        std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
        pnp_telemetry::init_tracing_to_file(f, &logs.join("in-process.log")).with_context(|| format!("opening {}", logs.join("in-process.log").display()))?;
    } else {
        init_logs(&a.log_format)?;
    }
    let last = embedded::train(&embedded::TrainOptions { spec: a.spec, sets: a.set, runs_dir: runs, actors: a.actors, transport: a.transport, log_format: a.log_format, in_process: a.in_process, resume: a.resume, new: a.new })?;
    finish(&last)?;
    if let Some(dir) = Some(PathBuf::from(&last.artifacts_dir)) {
        let report = dir.join("eval/report.json");
        if let Ok(text) = std::fs::read_to_string(&report) {
            println!("evaluation ({}):\n{text}", report.display());
        }
    }
    Ok(())
}
