//! One learner per runs directory: a second `pnp train` on a directory whose learner is live is
//! refused, naming the holder, and the first run goes on unharmed (before the lease, the second
//! learner took the first one's live run for a crashed one's and both wrote its artifacts).

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Demonstrations only, enough of them to be still running when the second job starts.
const DEMOS: &str = r#"
name = "demos"
phases = ["demos"]
[demos]
pick_episodes = 24
place_episodes = 8
"#;

#[test]
fn a_second_train_on_a_live_runs_directory_is_refused_and_the_first_run_completes() {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("demos.toml");
    std::fs::write(&spec, DEMOS).unwrap();
    let runs = dir.path().join("runs");
    let pnp = env!("CARGO_BIN_EXE_pnp");
    let first = Command::new(pnp).args(["train", spec.to_str().unwrap(), "--runs", runs.to_str().unwrap()]).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    // The first learner is up once its lease names it.
    let lease = runs.join(".learner.lock");
    let t0 = Instant::now();
    // (Only a learner writes it: `pnp train` itself only asks.)
    while !std::fs::read_to_string(&lease).is_ok_and(|t| t.starts_with("learner ")) {
        assert!(t0.elapsed() < Duration::from_secs(60), "the first learner never took its lease");
        std::thread::sleep(Duration::from_millis(50));
    }
    let second = Command::new(pnp).args(["train", spec.to_str().unwrap(), "--runs", runs.to_str().unwrap()]).output().unwrap();
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(!second.status.success(), "the second job must be refused");
    assert!(err.contains("another learner holds the runs directory") && err.contains(&runs.display().to_string()), "{err}");
    let holder = std::fs::read_to_string(&lease).unwrap();
    assert!(err.contains(holder.trim()), "the message names the holder `{}`: {err}", holder.trim());
    let out = first.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "the first run went on: {stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("000001-demos completed"), "{stdout}");
    assert!(!runs.join("000002-demos").exists(), "the refused job made no run");
}
