//! `pnp train`: an embedded single-host cluster. Starts the discriminator, the learner and N
//! actors as child processes of this binary (iceoryx2 between learner and actors, free
//! loopback ports, a fresh token), starts the run through the control API, prints its progress
//! until it ends, and stops the processes gracefully (SIGTERM).

use std::net::{SocketAddr, TcpListener};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use pnp_proto::v1 as pb;

use crate::ctl::{self, Ctl};

#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// A preset (`small`, `thesis`) or a run-spec file.
    pub spec: String,
    pub runs_dir: PathBuf,
    /// Overrides the spec's `cluster.actors` when set.
    pub actors: Option<usize>,
    /// `iceoryx2` (default) or `grpc` between the learner and the actors.
    pub transport: String,
    pub log_format: String,
}

/// The cluster's processes; dropping it stops them (SIGTERM, then SIGKILL after 10 s).
pub struct Cluster {
    pub children: Vec<(String, Child)>,
    pub control_url: String,
    pub token: String,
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

/// Starts discriminator, learner and `actors` actors; returns once the control API answers.
pub fn start_cluster(exe: &Path, runs_dir: &Path, actors: usize, transport: &str, log_format: &str) -> anyhow::Result<Cluster> {
    std::fs::create_dir_all(runs_dir)?;
    let logs = runs_dir.join("cluster-logs");
    std::fs::create_dir_all(&logs)?;
    let (control, actor, disc) = (free_port()?, free_port()?, free_port()?);
    let token = token();
    let ns = format!("pnp-train-{}", std::process::id());
    let spawn = |name: &str, args: Vec<String>| -> anyhow::Result<(String, Child)> {
        let log = std::fs::File::create(logs.join(format!("{name}.log")))?;
        let child = Command::new(exe)
            .args(&args)
            .env("PNP_TOKEN", &token)
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .with_context(|| format!("starting {name}"))?;
        Ok((name.to_string(), child))
    };
    let mut cluster = Cluster { children: Vec::new(), control_url: format!("http://127.0.0.1:{control}"), token: token.clone() };
    let lf = log_format.to_string();
    cluster.children.push(spawn(
        "discriminator",
        vec!["discriminator".into(), "--state".into(), runs_dir.join("discriminator").display().to_string(), "--listen".into(), format!("127.0.0.1:{disc}"), "--log-format".into(), lf.clone()],
    )?);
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
    cluster.children.push(spawn("learner", learner)?);
    let actor_transport = if transport == "iceoryx2" { "iceoryx2" } else { "grpc" };
    for i in 0..actors {
        cluster.children.push(spawn(
            &format!("actor-{i}"),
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
        )?);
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
                bail!("{name} exited at start ({status}); see {}", logs.join(format!("{name}.log")).display());
            }
        }
        if t0.elapsed() > Duration::from_secs(60) {
            bail!("the learner's control API did not come up within 60 s; see {}", logs.display());
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    Ok(cluster)
}

/// Runs one spec to its end on an embedded cluster; returns the final run.
pub fn train(opts: &TrainOptions) -> anyhow::Result<pb::Run> {
    let mut spec = pnp_common::runspec::RunSpec::load(&opts.spec)?;
    if let Some(n) = opts.actors {
        spec.cluster.actors = n;
    }
    spec.cluster.transport = match opts.transport.as_str() {
        "iceoryx2" => pnp_common::runspec::TransportKind::Iceoryx2,
        "grpc" => pnp_common::runspec::TransportKind::Grpc,
        t => bail!("unknown transport `{t}`: expected iceoryx2 or grpc"),
    };
    spec.validate().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let exe = std::env::current_exe()?;
    let cluster = start_cluster(&exe, &opts.runs_dir, spec.cluster.actors, &opts.transport, &opts.log_format)?;
    let c = Ctl::connect(&cluster.control_url, Some(cluster.token.clone()))?;
    let spec_file = opts.runs_dir.join(format!(".spec-{}.json", std::process::id()));
    std::fs::write(&spec_file, spec.to_json())?;
    let run = c.start(&spec_file.display().to_string());
    let _ = std::fs::remove_file(&spec_file);
    let run = run?;
    println!("run {} started ({} actor(s) over {}); logs in {}", run.run_id, spec.cluster.actors, opts.transport, opts.runs_dir.join("cluster-logs").display());
    let last = c.watch(&run.run_id, |ev| println!("{}", ctl::describe(ev)))?;
    println!("run {} {}; artifacts in {}", last.run_id, ctl::status_name(last.status), last.artifacts_dir);
    drop(cluster);
    Ok(last)
}

/// The address a role binds by default, parsed.
pub fn addr(s: &str) -> SocketAddr {
    s.parse().expect("a valid default address")
}
