//! `pnp train` stopped the ordinary ways (SIGTERM, as `timeout` and service managers send it;
//! SIGINT, as Ctrl-C sends it): the run is stopped through the control API first, so it ends
//! `stopped` in the registry, then every process of the embedded cluster goes, within a bound,
//! and the terminal says what happened. Real processes, a real registry.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

const LONG: &str = r#"
name = "long"
phases = ["demos", "airl-pick"]
[demos]
pick_episodes = 2
place_episodes = 1
[airl]
demo_batch_size = 64
total_timesteps_pick = 2_000_000
[ppo]
n_steps = 256
batch_size = 64
n_epochs = 2
"#;

/// Processes whose command line names `dir` (the embedded cluster's children all do).
fn processes_naming(dir: &Path) -> Vec<String> {
    let needle = dir.to_string_lossy().to_string();
    let mut found = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().filter_map(|e| e.ok()) {
        if let Ok(cmd) = std::fs::read(e.path().join("cmdline")) {
            let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
            if cmd.contains(&needle) {
                found.push(cmd);
            }
        }
    }
    found
}

/// Starts `pnp train SPEC --runs RUNS` and returns once a line of its output passes `ready`
/// (within 120 s, else the test fails saying `what`): the child, and a thread that collects the
/// whole output until it ends.
fn train_until(spec: &Path, runs: &Path, what: &str, ready: fn(&str) -> bool) -> (std::process::Child, std::thread::JoinHandle<String>) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_pnp"))
        .args(["train", spec.to_str().unwrap(), "--runs", runs.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (tx, rx) = mpsc::channel();
    let stdout = child.stdout.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut all = String::new();
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if ready(&line) {
                let _ = tx.send(());
            }
            all.push_str(&line);
            all.push('\n');
        }
        all
    });
    rx.recv_timeout(Duration::from_secs(120)).unwrap_or_else(|_| panic!("{what} within 120 s"));
    (child, reader)
}

/// Starts `pnp train` on `spec_text`, interrupts it with `signal` once airl-pick runs, and
/// checks the orderly stop; returns the folder, the runs directory and the spec file.
fn interrupt_mid_run(signal: &str, spec_text: &str) -> (tempfile::TempDir, std::path::PathBuf, std::path::PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("long.toml");
    std::fs::write(&spec, spec_text).unwrap();
    let runs = dir.path().join("runs");
    // Wait for the first PPO update of airl-pick, then interrupt.
    let (mut child, reader) = train_until(&spec, &runs, "airl-pick started", |l| l.contains("airl-pick: "));
    let status = Command::new("kill").arg(format!("-{signal}")).arg(child.id().to_string()).status().unwrap();
    assert!(status.success());
    let t0 = Instant::now();
    let exit = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        // The run's stop grace (60 s) plus the processes' (10 s each, in parallel), with margin.
        assert!(t0.elapsed() < Duration::from_secs(90), "pnp train still running 90 s after SIG{signal}");
        std::thread::sleep(Duration::from_millis(100));
    };
    let stdout = reader.join().unwrap();
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut stderr).unwrap();
    assert!(!exit.success(), "an interrupted job exits non-zero: {exit:?}");
    assert!(stdout.contains("interrupted: stopping run"), "{stdout}");
    assert!(stderr.contains("ended `stopped` in phase airl-pick") && stderr.contains("every process of the cluster has stopped"), "{stderr}");
    assert!(stderr.contains("--resume 000001-"), "the terminal says how to go on: {stderr}");
    // The registry holds the run as stopped, not failed.
    let store = pnp_cluster::registry::RunStore::open(&runs).unwrap();
    let run = store.registry.runs_with_status(&[pnp_cluster::registry::RunStatus::Stopped]).unwrap();
    assert_eq!(run.len(), 1, "one stopped run: {stdout}\n{stderr}");
    // No orphans: nothing of the cluster is left running.
    let left = processes_naming(&runs);
    assert!(left.is_empty(), "still running after SIG{signal}: {left:?}");
    (dir, runs, spec)
}

#[test]
fn sigterm_stops_the_run_then_every_process() {
    interrupt_mid_run("TERM", LONG);
}

#[test]
fn sigint_stops_the_run_then_every_process() {
    interrupt_mid_run("INT", LONG);
}

/// Long enough to be interrupted, short enough to finish: 24 rounds of 256 steps.
const SHORT: &str = r#"
name = "long"
phases = ["demos", "airl-pick"]
[demos]
pick_episodes = 2
place_episodes = 1
[airl]
demo_batch_size = 64
total_timesteps_pick = 6144
[ppo]
n_steps = 256
batch_size = 64
n_epochs = 2
"#;

/// Run again after Ctrl-C, the same job says it resumes the interrupted run and finishes it
/// from its checkpoints (no second run); `--resume` of a finished run is refused, naming it.
#[test]
fn a_rerun_after_an_interruption_resumes_the_run_and_says_so() {
    let (_dir, runs, spec) = interrupt_mid_run("INT", SHORT);
    let pnp = env!("CARGO_BIN_EXE_pnp");
    let out = Command::new(pnp).args(["train", spec.to_str().unwrap(), "--runs", runs.to_str().unwrap()]).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("resuming run 000001-long (stopped, in phase airl-pick"), "{stdout}");
    assert!(stdout.contains("run 000001-long completed"), "{stdout}");
    let store = pnp_cluster::registry::RunStore::open(&runs).unwrap();
    let all = store.registry.list_runs().unwrap();
    assert_eq!(all.len(), 1, "no second run: {:?}", all.iter().map(|r| &r.id).collect::<Vec<_>>());
    assert_eq!(all[0].attempts, 2);
    let pick = store.registry.phase(&all[0].id, pnp_common::runspec::Phase::AirlPick).unwrap();
    assert_eq!(pick.metrics.as_ref().and_then(|m| m["updates"].as_u64()), Some(24), "{:?}", pick.metrics);
    let again = Command::new(pnp).args(["train", spec.to_str().unwrap(), "--runs", runs.to_str().unwrap(), "--resume", "000001-long"]).output().unwrap();
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(!again.status.success() && err.contains("--resume 000001-long: that run is completed"), "{err}");
}

/// The learner of a running job killed with SIGKILL: `pnp train` says so, restarts it, the run
/// resumes from its checkpoint and completes, and the job succeeds (no bare transport error).
#[test]
fn a_killed_learner_is_restarted_and_the_job_finishes() {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("short.toml");
    std::fs::write(&spec, SHORT).unwrap();
    let runs = dir.path().join("runs");
    let (mut child, reader) = train_until(&spec, &runs, "four airl-pick updates", |l| l.contains("airl-pick: ") && l.contains("update 4,"));
    let learner: Vec<u32> = std::fs::read_dir("/proc")
        .unwrap()
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let cmd = String::from_utf8_lossy(&std::fs::read(e.path().join("cmdline")).ok()?).replace('\0', " ");
            (cmd.contains(&runs.to_string_lossy().to_string()) && cmd.contains(" learner ")).then(|| e.file_name().to_str()?.parse().ok())?
        })
        .collect();
    assert_eq!(learner.len(), 1, "one learner process: {learner:?}");
    assert!(Command::new("kill").arg("-KILL").arg(learner[0].to_string()).status().unwrap().success());
    let t0 = Instant::now();
    let exit = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(180), "pnp train did not finish after its learner was killed");
        std::thread::sleep(Duration::from_millis(100));
    };
    let stdout = reader.join().unwrap();
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut stderr).unwrap();
    assert!(exit.success(), "the job finishes: {stdout}\n{stderr}");
    assert!(stdout.contains("learner exited") && stdout.contains("restarted it (1 of at most 5 in 10 minutes)"), "{stdout}");
    assert!(stdout.contains("run 000001-long completed"), "{stdout}");
    let store = pnp_cluster::registry::RunStore::open(&runs).unwrap();
    let run = store.registry.run("000001-long").unwrap();
    assert_eq!(run.attempts, 2, "resumed once");
    let pick = store.registry.phase(&run.id, pnp_common::runspec::Phase::AirlPick).unwrap();
    assert_eq!(pick.metrics.as_ref().and_then(|m| m["updates"].as_u64()), Some(24), "{:?}", pick.metrics);
    assert!(processes_naming(&runs).is_empty(), "nothing left running");
}
