//! End to end through containers: the image from `deploy/build-image.sh`, the cluster of
//! `deploy/compose.yaml` (learner, discriminator, one actor), a small run started from the host
//! with `pnp ctl`, the actor's process killed mid-run, the restarted actor rejoining, and the run
//! reaching `completed`. Always ends with `compose down -v` (a guard's `Drop`, also on failure).
//!
//! Needs Docker with Compose (`docker compose` or `docker-compose`); it builds the image from
//! this test's own `pnp` binary under the tag `pnp:e2e` (reused while the binary is unchanged).
//! `PNP_SKIP_DOCKER_TESTS=1` skips it. Run alone:
//! `cargo test --release --test compose -- --nocapture`.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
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

/// Runs `cmd`, killing it after `timeout`; stdout and stderr are captured.
fn run(cmd: &mut Command, timeout: Duration) -> Output {
    let what = format!("{cmd:?}");
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {what}: {e}"));
    let mut out_pipe = child.stdout.take().unwrap();
    let mut err_pipe = child.stderr.take().unwrap();
    let out_t = std::thread::spawn(move || {
        let mut v = Vec::new();
        let _ = out_pipe.read_to_end(&mut v);
        v
    });
    let err_t = std::thread::spawn(move || {
        let mut v = Vec::new();
        let _ = err_pipe.read_to_end(&mut v);
        v
    });
    let deadline = Instant::now() + timeout;
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let s = child.wait().unwrap();
            eprintln!("timed out after {timeout:?}: {what}");
            break s;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    Output { status, stdout: out_t.join().unwrap(), stderr: err_t.join().unwrap() }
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

/// (run status, whether airl-pick is running) from `pnp ctl status RUN`, JSON or text.
fn run_state(out: &str) -> (String, bool) {
    if let Ok(v) = serde_json::from_str::<serde_json::Value>(out.trim()) {
        let run = if v.get("run").is_some() { &v["run"] } else { &v };
        let status = run["status"].as_str().unwrap_or("").to_lowercase();
        let pick = run["phases"].as_array().is_some_and(|ps| {
            ps.iter().any(|p| {
                p["phase"].as_str().or(p["name"].as_str()) == Some("airl-pick")
                    && p["status"].as_str().is_some_and(|s| s.eq_ignore_ascii_case("running"))
            })
        });
        return (status, pick);
    }
    // Text: the run's status is the first of these words to appear; a phase line names itself.
    let lower = out.to_lowercase();
    let status = ["completed", "failed", "stopped", "stopping", "running", "queued"]
        .iter()
        .filter_map(|w| lower.find(w).map(|i| (i, *w)))
        .min()
        .map(|(_, w)| w.to_string())
        .unwrap_or_default();
    let pick = lower.lines().any(|l| l.contains("airl-pick") && l.contains("running"));
    (status, pick)
}

#[test]
#[ignore = "needs the learner, discriminator, actor and ctl roles of issue 4 in `pnp` (not in the binary yet)"]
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

    // Wait for the AIRL phase to be under way, then crash the actor's process. (`docker kill`
    // would count as a manual stop, which the restart policy leaves stopped; a process that dies
    // is what `restart: unless-stopped` is for.)
    let deadline = Instant::now() + RUN_TIMEOUT;
    loop {
        let o = ctl.run(&["status", &run_id]);
        assert!(o.status.success(), "pnp ctl status: {}", text(&o));
        let (status, pick_running) = run_state(&String::from_utf8_lossy(&o.stdout));
        if pick_running {
            break;
        }
        assert!(
            !matches!(status.as_str(), "completed" | "failed" | "stopped"),
            "the run ended ({status}) before airl-pick was seen running; lengthen the spec: {}",
            text(&o)
        );
        assert!(Instant::now() < deadline, "airl-pick never started: {}", text(&o));
        std::thread::sleep(Duration::from_millis(500));
    }
    let restarts_before: u64 = docker_inspect(&actor, "{{.RestartCount}}").parse().unwrap();
    log(start, "airl-pick running: killing the actor's pnp process (SIGKILL)");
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
    log(start, "actor restarted by the restart policy; waiting for the run to finish");

    let final_status = loop {
        let o = ctl.run(&["status", &run_id]);
        assert!(o.status.success(), "pnp ctl status: {}", text(&o));
        let (status, _) = run_state(&String::from_utf8_lossy(&o.stdout));
        if matches!(status.as_str(), "completed" | "failed" | "stopped") {
            break (status, text(&o));
        }
        assert!(Instant::now() < deadline, "the run did not finish within {RUN_TIMEOUT:?}: {}", text(&o));
        std::thread::sleep(Duration::from_secs(2));
    };
    log(start, &format!("run {run_id}: {}", final_status.0));
    assert_eq!(final_status.0, "completed", "the run did not complete after the actor's crash: {}", final_status.1);

    // The learner and the discriminator never restarted; the actor did, once.
    for svc in ["learner", "discriminator"] {
        let id = cluster.container(svc);
        assert_eq!(docker_inspect(&id, "{{.RestartCount}}"), "0", "{svc} restarted");
    }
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
    assert_eq!(run_id_in("started run 000003-e2e (queued)").as_deref(), Some("000003-e2e"));
    assert_eq!(run_id_in(r#"{"run":{"id":"000012-e2e","status":"queued"}}"#).as_deref(), Some("000012-e2e"));
    assert_eq!(run_id_in("no id here 12345-e2e"), None);
    let json = r#"{"run":{"id":"000001-e2e","status":"running","phases":[{"phase":"demos","status":"completed"},{"phase":"airl-pick","status":"running"}]}}"#;
    assert_eq!(run_state(json), ("running".to_string(), true));
    assert_eq!(run_state("000001-e2e  completed\n  demos  completed\n  airl-pick  completed\n").0, "completed");
    assert_eq!(run_state("000001-e2e running\n  demos completed\n  airl-pick running\n"), ("running".to_string(), true));
}
