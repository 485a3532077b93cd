//! End to end through containers: the image from `deploy/build-image.sh`, the cluster of
//! `deploy/compose.yaml` (learner, discriminator, one actor), a small run started from the host
//! with `pnp ctl`, the actor's process killed mid-run, the restarted actor rejoining, the
//! discriminator's and then the learner's container killed and started again, and the run
//! reaching `completed` with every step counted once. Always ends with `compose down -v` (a guard's `Drop`, also on failure).
//!
//! Needs Docker with Compose (`docker compose` or `docker-compose`); it builds the image from
//! this test's own `pnp` binary under the tag `pnp:e2e` (reused while the binary is unchanged).
//! `PNP_SKIP_DOCKER_TESTS=1` skips it. Run alone:
//! `cargo test --release --test compose -- --nocapture`.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

const IMAGE: &str = "pnp:e2e";
/// The whole run (demos, then AIRL on the pick phase) must finish within this.
const RUN_TIMEOUT: Duration = Duration::from_secs(20 * 60);

/// The run the test starts: the first two phases, tiny, but long enough (64 PPO rollouts of 512
/// steps) for the actor to be killed while `airl-pick` is running.
const SPEC: &str = r#"
name = "e2e"
phases = ["demos", "airl-pick"]

[scenario]
demos = "smooth"
airl-pick = "smooth"

[seeds]
base = 7

[cluster]
actors = 1
workcells_per_actor = 1
transport = "iceoryx2"
mode = "sync"

[demos]
pick_episodes = 2
place_episodes = 2

[airl]
demo_batch_size = 64
total_timesteps_pick = 32_768

[ppo]
n_steps = 512
batch_size = 128
n_epochs = 2
"#;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn log(start: Instant, msg: &str) {
    eprintln!("[compose e2e {:>6.1}s] {msg}", start.elapsed().as_secs_f64());
}

mod support;

/// Runs `cmd`, killing it after `timeout` (with the stacks of what hung on stderr).
fn run(cmd: &mut Command, timeout: Duration) -> Output {
    let ran = support::run(cmd, timeout);
    if ran.timed_out {
        eprintln!("{}", ran.stacks);
    }
    ran.output
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

fn compose_command() -> Vec<String> {
    let v2 = Command::new("docker").args(["compose", "version"]).output();
    if v2.map(|o| o.status.success()).unwrap_or(false) {
        vec!["docker".into(), "compose".into()]
    } else {
        vec!["docker-compose".into()]
    }
}

/// A started compose project; `Drop` takes it down with its volumes (and prints the last logs
/// when the test is failing).
struct Cluster {
    compose: Vec<String>,
    project: String,
    file: PathBuf,
    env: Vec<(String, String)>,
}

impl Cluster {
    fn cmd(&self, args: &[&str]) -> Command {
        let mut c = Command::new(&self.compose[0]);
        c.args(&self.compose[1..]).args(["-p", &self.project, "-f"]).arg(&self.file).args(args);
        c.envs(self.env.iter().map(|(k, v)| (k.as_str(), v.as_str())));
        c
    }

    fn ok(&self, args: &[&str], timeout: Duration) -> String {
        let o = run(&mut self.cmd(args), timeout);
        assert!(o.status.success(), "compose {args:?} failed: {}", text(&o));
        String::from_utf8_lossy(&o.stdout).into_owned()
    }

    fn container(&self, service: &str) -> String {
        let ids = self.ok(&["ps", "-q", service], Duration::from_secs(60));
        let id = ids.lines().next().unwrap_or("").trim().to_string();
        assert!(!id.is_empty(), "no container for service {service}");
        id
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        if std::thread::panicking() {
            let o = run(&mut self.cmd(&["logs", "--no-color", "--tail=80"]), Duration::from_secs(60));
            eprintln!("---- last logs of {} ----\n{}", self.project, text(&o));
        }
        let o = run(&mut self.cmd(&["down", "-v", "--remove-orphans", "-t", "10"]), Duration::from_secs(180));
        if !o.status.success() {
            eprintln!("compose down failed for {}: {}", self.project, text(&o));
        }
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn docker_inspect(id: &str, format: &str) -> String {
    let o = run(Command::new("docker").args(["inspect", "-f", format, id]), Duration::from_secs(30));
    assert!(o.status.success(), "docker inspect {id}: {}", text(&o));
    String::from_utf8_lossy(&o.stdout).trim().to_string()
}

struct Ctl {
    addr: String,
    token: PathBuf,
}

impl Ctl {
    fn run(&self, args: &[&str]) -> Output {
        let mut c = Command::new(env!("CARGO_BIN_EXE_pnp"));
        c.args(["ctl", "--addr", &self.addr, "--token-file"]).arg(&self.token).args(args);
        run(&mut c, Duration::from_secs(60))
    }
}

/// The run id in `pnp ctl start`'s output: `NNNNNN-e2e` (docs/runs.md), as a word of text or a
/// JSON string.
fn run_id_in(out: &str) -> Option<String> {
    out.split(|c: char| !(c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.'))
        .find(|w| w.len() > 7 && w.as_bytes()[..6].iter().all(u8::is_ascii_digit) && w[6..].starts_with("-e2e"))
        .map(str::to_string)
}

/// What `pnp ctl status RUN` says (JSON: `status`, `phases[].name/status`). Progress within a
/// phase comes from the learner's metrics instead (`status` fills it in when a phase ends).
#[derive(Debug, PartialEq)]
struct RunState {
    status: String,
    pick_running: bool,
}

fn run_state(out: &str) -> Option<RunState> {
    let v: serde_json::Value = serde_json::from_str(out.trim()).ok()?;
    let run = if v.get("run").is_some() { &v["run"] } else { &v };
    let status = run["status"].as_str()?.to_lowercase();
    let pick_running = run["phases"].as_array().is_some_and(|ps| {
        ps.iter().any(|p| {
            p["name"].as_str().or(p["phase"].as_str()) == Some("airl-pick")
                && p["status"].as_str().is_some_and(|s| s.eq_ignore_ascii_case("running"))
        })
    });
    Some(RunState { status, pick_running })
}

impl Ctl {
    /// The run's state; a few failed calls in a row are tolerated (the learner may be busy),
    /// more are an error.
    fn status(&self, run_id: &str) -> (RunState, String) {
        let mut failures = 0;
        loop {
            let o = self.run(&["status", run_id]);
            let out = String::from_utf8_lossy(&o.stdout).into_owned();
            match run_state(&out) {
                Some(st) if o.status.success() => return (st, out),
                _ => {
                    failures += 1;
                    assert!(failures < 5, "pnp ctl status {run_id} failed 5 times in a row ({}): {}", o.status, text(&o));
                    std::thread::sleep(Duration::from_secs(1));
                }
            }
        }
    }
}

/// `GET path` over HTTP/1.0; the body, or None when the server does not answer 200.
fn http_get(addr: &str, path: &str) -> Option<String> {
    use std::io::{Read, Write};
    let mut c = std::net::TcpStream::connect(addr).ok()?;
    c.set_read_timeout(Some(Duration::from_secs(10))).ok()?;
    write!(c, "GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n").ok()?;
    let mut resp = String::new();
    c.read_to_string(&mut resp).ok()?;
    let (head, body) = resp.split_once("\r\n\r\n")?;
    (head.starts_with("HTTP/1.1 200") || head.starts_with("HTTP/1.0 200")).then(|| body.to_string())
}

/// The value on the first line `NAME{...} VALUE` or `NAME VALUE` of a Prometheus text page.
fn metric(text: &str, name: &str) -> Option<f64> {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .find(|l| l.strip_prefix(name).is_some_and(|rest| rest.starts_with('{') || rest.starts_with(' ')))
        .and_then(|l| l.rsplit(' ').next()?.parse().ok())
}

#[test]
fn compose_cluster_runs_and_survives_an_actor_crash() {
    if std::env::var("PNP_SKIP_DOCKER_TESTS").as_deref() == Ok("1") {
        eprintln!("PNP_SKIP_DOCKER_TESTS=1: skipped");
        return;
    }
    let start = Instant::now();
    let help = run(Command::new(env!("CARGO_BIN_EXE_pnp")).arg("--help"), Duration::from_secs(30));
    for role in ["learner", "discriminator", "actor", "ctl"] {
        assert!(text(&help).lines().any(|l| l.trim_start().starts_with(role)), "`pnp --help` lists no `{role}`");
    }
    let docker = run(Command::new("docker").args(["info", "--format", "{{.ServerVersion}}"]), Duration::from_secs(30));
    assert!(docker.status.success(), "Docker is not usable (set PNP_SKIP_DOCKER_TESTS=1 to skip): {}", text(&docker));

    // The image, from this test's binary.
    log(start, "building the image");
    let o = run(
        Command::new("bash")
            .arg(root().join("deploy/build-image.sh"))
            .env("PNP_BIN", env!("CARGO_BIN_EXE_pnp"))
            .env("PNP_IMAGE", IMAGE),
        Duration::from_secs(900),
    );
    assert!(o.status.success(), "deploy/build-image.sh failed: {}", text(&o));

    // The token (readable by the containers' uid 10001) and the run spec.
    let dir = tempfile::tempdir().unwrap();
    let token = dir.path().join("token");
    std::fs::write(&token, format!("e2e-{}-{}\n", std::process::id(), start.elapsed().as_nanos())).unwrap();
    set_mode(&token, 0o644);
    let spec = dir.path().join("e2e.toml");
    std::fs::write(&spec, SPEC).unwrap();

    let port = free_port();
    let cluster = Cluster {
        compose: compose_command(),
        project: format!("pnp-e2e-{}", std::process::id()),
        file: root().join("deploy/compose.yaml"),
        env: vec![
            ("PNP_IMAGE".into(), IMAGE.into()),
            ("PNP_ACTORS".into(), "1".into()),
            ("PNP_CONTROL_PORT".into(), port.to_string()),
            ("PNP_TOKEN_FILE".into(), token.display().to_string()),
            ("PNP_LEARNER_START".into(), String::new()), // nothing at boot: the test starts its run
            ("PNP_LOG".into(), "info".into()),
        ],
    };
    log(start, &format!("compose up ({}, control port {port})", cluster.project));
    cluster.ok(&["up", "-d"], Duration::from_secs(300));

    let ctl = Ctl { addr: format!("http://127.0.0.1:{port}"), token };
    let deadline = Instant::now() + Duration::from_secs(180);
    loop {
        let o = ctl.run(&["health"]);
        if o.status.success() {
            break;
        }
        assert!(Instant::now() < deadline, "the learner is not healthy through the published port: {}", text(&o));
        std::thread::sleep(Duration::from_secs(2));
    }
    let actor = cluster.container("actor");
    assert_eq!(docker_inspect(&actor, "{{.State.Status}}"), "running");
    log(start, "healthy; starting the run");

    let o = ctl.run(&["start", spec.to_str().unwrap()]);
    assert!(o.status.success(), "pnp ctl start: {}", text(&o));
    let run_id = run_id_in(&text(&o)).unwrap_or_else(|| panic!("no run id in `pnp ctl start` output: {}", text(&o)));
    log(start, &format!("run {run_id} started"));

    // The learner's metrics, on the ephemeral host port compose published.
    let metrics_addr = cluster.ok(&["port", "learner", "9101"], Duration::from_secs(30)).trim().to_string();
    let learner_metric = |name: &str| http_get(&metrics_addr, "/metrics").and_then(|m| metric(&m, name));

    // Wait for the AIRL phase to be a few PPO updates in, then crash the actor's process.
    // (`docker kill` would count as a manual stop, which the restart policy leaves stopped; a
    // process that dies is what `restart: unless-stopped` is for.)
    let deadline = Instant::now() + RUN_TIMEOUT;
    let updates_at_kill = loop {
        let (st, out) = ctl.status(&run_id);
        let updates = learner_metric("pnp_learner_updates_total").unwrap_or(0.0);
        if st.pick_running && updates >= 3.0 {
            break updates;
        }
        assert!(
            !matches!(st.status.as_str(), "completed" | "failed" | "stopped"),
            "the run ended ({}) before airl-pick was seen 3 updates in; lengthen the spec: {out}",
            st.status
        );
        assert!(Instant::now() < deadline, "airl-pick never got going: {out}");
        std::thread::sleep(Duration::from_millis(300));
    };
    let restarts_before: u64 = docker_inspect(&actor, "{{.RestartCount}}").parse().unwrap();
    log(start, &format!("airl-pick {updates_at_kill} updates in: killing the actor's pnp process (SIGKILL)"));
    let o = run(
        Command::new("docker").args(["exec", &actor, "/usr/local/bin/busybox", "sh", "-c", "kill -9 $(/usr/local/bin/busybox pidof pnp)"]),
        Duration::from_secs(30),
    );
    // exec may be cut off by the container going down; what counts is the restart below.
    let _ = o;

    let deadline_restart = Instant::now() + Duration::from_secs(120);
    loop {
        let restarts: u64 = docker_inspect(&actor, "{{.RestartCount}}").parse().unwrap();
        if restarts > restarts_before && docker_inspect(&actor, "{{.State.Status}}") == "running" {
            break;
        }
        assert!(Instant::now() < deadline_restart, "the actor container was not restarted");
        std::thread::sleep(Duration::from_millis(500));
    }
    log(start, "actor restarted by the restart policy; waiting for the run to go on");
    // The run goes on: PPO updates resume with the restarted actor.
    loop {
        let updates = learner_metric("pnp_learner_updates_total").unwrap_or(0.0);
        let (st, out) = ctl.status(&run_id);
        if updates >= updates_at_kill + 2.0 || st.status == "completed" {
            log(start, &format!("{updates} updates; waiting for the run to finish"));
            break;
        }
        assert!(!matches!(st.status.as_str(), "failed" | "stopped"), "the run ended after the actor's crash: {out}");
        assert!(Instant::now() < deadline, "no PPO update after the actor's restart: {out}");
        std::thread::sleep(Duration::from_millis(500));
    }

    // Whole containers killed (`docker kill`: SIGKILL to the container, which the restart
    // policy leaves down, as a lost host would), then started again as an operator would: the
    // discriminator resumes its phase, the learner the run, each from its checkpoint.
    for svc in ["discriminator", "learner"] {
        let id = cluster.container(svc);
        let (st, out) = ctl.status(&run_id);
        if st.status == "completed" {
            panic!("the run completed before the {svc} container could be killed; lengthen the spec: {out}");
        }
        // A started container may publish its ports on other host ports: looked up each time.
        let updates = || {
            let addr = cluster.ok(&["port", "learner", "9101"], Duration::from_secs(30)).trim().to_string();
            http_get(&addr, "/metrics").and_then(|m| metric(&m, "pnp_learner_updates_total")).unwrap_or(0.0)
        };
        // The learner's counter starts again from 0 in a new process.
        let before = if svc == "learner" { 0.0 } else { updates() };
        log(start, &format!("docker kill {svc}"));
        let o = run(Command::new("docker").args(["kill", &id]), Duration::from_secs(60));
        assert!(o.status.success(), "docker kill {svc}: {}", text(&o));
        assert_ne!(docker_inspect(&id, "{{.State.Status}}"), "running", "{svc} still running after docker kill");
        std::thread::sleep(Duration::from_secs(2));
        let o = run(Command::new("docker").args(["start", &id]), Duration::from_secs(60));
        assert!(o.status.success(), "docker start {svc}: {}", text(&o));
        // The run goes on: the learner answers and its updates count up again.
        let deadline_back = Instant::now() + Duration::from_secs(180);
        loop {
            let back = ctl.run(&["health"]).status.success() && updates() > before;
            let (st, out) = if back { ctl.status(&run_id) } else { (RunState { status: String::new(), pick_running: false }, String::new()) };
            if back && (st.pick_running || st.status == "completed") {
                break;
            }
            assert!(!matches!(st.status.as_str(), "failed" | "stopped"), "the run ended after the {svc} container was killed: {out}");
            assert!(Instant::now() < deadline_back, "no progress after the {svc} container was started again: {out}");
            std::thread::sleep(Duration::from_millis(500));
        }
        log(start, &format!("{svc} back; the run goes on"));
    }

    let (final_state, final_out) = loop {
        let (st, out) = ctl.status(&run_id);
        if matches!(st.status.as_str(), "completed" | "failed" | "stopped") {
            break (st, out);
        }
        assert!(Instant::now() < deadline, "the run did not finish within {RUN_TIMEOUT:?}: {out}");
        std::thread::sleep(Duration::from_secs(2));
    };
    log(start, &format!("run {run_id}: {}", final_state.status));
    assert_eq!(final_state.status, "completed", "the run did not complete after the actor's crash: {final_out}");

    // The actor, in its own container, sent over shared memory (the spec asks for iceoryx2),
    // before and after its restart.
    let actor_logs = cluster.ok(&["logs", "--no-color", "actor"], Duration::from_secs(60));
    let over_shm = actor_logs.matches("sending over iceoryx2").count();
    assert!(over_shm >= 2, "the actor should send over iceoryx2 before and after its restart ({over_shm} times):\n{actor_logs}");

    // Every step of airl-pick was counted once, across an actor crash and two container kills.
    let v: serde_json::Value = serde_json::from_str(final_out.trim()).unwrap();
    let run = if v.get("run").is_some() { &v["run"] } else { &v };
    let pick = run["phases"].as_array().unwrap().iter().find(|p| p["name"].as_str().or(p["phase"].as_str()) == Some("airl-pick")).unwrap();
    assert_eq!(pick["env_steps"].as_u64(), Some(32_768), "{final_out}");
    // The killed learner resumed the run from a checkpoint.
    let learner_logs = cluster.ok(&["logs", "--no-color", "learner"], Duration::from_secs(60));
    assert!(learner_logs.contains("resuming from checkpoint"), "the restarted learner did not resume from a checkpoint:\n{learner_logs}");
    drop(cluster);
    log(start, "compose down -v done");
}

#[cfg(unix)]
fn set_mode(p: &Path, mode: u32) {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(p, std::fs::Permissions::from_mode(mode)).unwrap();
}

#[cfg(not(unix))]
fn set_mode(_: &Path, _: u32) {}

#[test]
fn run_ids_and_states_are_read_from_ctl_output() {
    assert_eq!(run_id_in("000003-e2e\n").as_deref(), Some("000003-e2e"));
    assert_eq!(run_id_in(r#"{"run_id":"000012-e2e","status":"queued"}"#).as_deref(), Some("000012-e2e"));
    assert_eq!(run_id_in("no id here 12345-e2e"), None);
    let json = r#"{"run_id":"000001-e2e","status":"running","phases":[{"name":"demos","status":"completed","updates":0},{"name":"airl-pick","status":"running","updates":7}]}"#;
    assert_eq!(run_state(json), Some(RunState { status: "running".into(), pick_running: true }));
    let done = r#"{"status":"completed","phases":[{"name":"demos","status":"completed"},{"name":"airl-pick","status":"completed","updates":64}]}"#;
    assert_eq!(run_state(done), Some(RunState { status: "completed".into(), pick_running: false }));
    let metrics = "# HELP x\npnp_learner_updates_total{process=\"learner\"} 48\npnp_learner_live_actors{process=\"learner\"} 1.0\n";
    assert_eq!(metric(metrics, "pnp_learner_updates_total"), Some(48.0));
    assert_eq!(metric(metrics, "pnp_learner_live_actors"), Some(1.0));
    assert_eq!(metric(metrics, "pnp_learner_updates"), None);
    assert_eq!(run_state("error: status: unknown run"), None);
}
