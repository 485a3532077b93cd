//! Storage that takes no more writes under the runs directory. A run whose disk fills up is
//! paused, not failed: `pnp train` says so and how to go on, and once there is room the same
//! command resumes it from what was saved (nothing saved is lost or redone). A read-only runs
//! directory is refused at the start, naming why.
//!
//! A real full disk: a tmpfs of a few MB mounted under the test's folder (needs root, as this
//! project's CI has; elsewhere the test says it is skipped).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

mod support;

/// A tiny pipeline whose artifacts (about 17 MB in all) overflow a 6 MB disk part-way.
const SPEC: &str = r#"
name = "tiny"
phases = ["demos", "bc", "airl-pick", "airl-place", "stage2", "eval"]
observation_layout = "sensing"
observation_scaling = true
action_mode = "delta"
[demos]
pick_episodes = 2
place_episodes = 2
[bc]
gradient_steps = 200
[airl]
demo_batch_size = 64
learn_offset = true
total_timesteps_pick = 4096
total_timesteps_place = 4096
[ppo]
n_steps = 256
batch_size = 64
n_epochs = 2
[stage2]
total_timesteps = 4096
airl_share = 0.1
[eval]
episodes = 3
"#;

/// A tmpfs mounted at `at` for the test's life.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(at: &Path, options: &str) -> Option<Self> {
        std::fs::create_dir_all(at).unwrap();
        let ok = Command::new("mount").args(["-t", "tmpfs", "-o", options, "tmpfs"]).arg(at).status().is_ok_and(|s| s.success());
        ok.then(|| Self(at.to_path_buf()))
    }

    fn resize(&self, options: &str) {
        let s = Command::new("mount").args(["-o", &format!("remount,{options}")]).arg(&self.0).status().unwrap();
        assert!(s.success(), "remounting {} with {options}", self.0.display());
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

fn train(spec: &Path, runs: &Path) -> (bool, String) {
    let ran = support::run(Command::new(env!("CARGO_BIN_EXE_pnp")).arg("train").arg(spec).arg("--runs").arg(runs), Duration::from_secs(8 * 60));
    assert!(!ran.timed_out, "pnp train hung:\n{}\n{}", ran.text(), ran.stacks);
    (ran.output.status.success(), ran.text())
}

#[test]
fn a_full_disk_pauses_the_run_and_the_same_command_resumes_it_when_there_is_room() {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("tiny.toml");
    std::fs::write(&spec, SPEC).unwrap();
    let runs = dir.path().join("runs");
    let Some(disk) = Tmpfs::mount(&runs, "size=6m") else {
        eprintln!("SKIPPED: cannot mount a tmpfs here (needs root); the full-disk test did not run");
        return;
    };

    let (ok, text) = train(&spec, &runs);
    assert!(!ok, "the run fit on 6 MB, so the disk never filled: {text}");
    assert!(text.contains("paused: the disk is full under"), "no word of the full disk: {text}");
    assert!(text.contains("No space left on device"), "{text}");
    assert!(!text.contains("000001-tiny failed"), "a full disk failed the run instead of pausing it: {text}");
    assert!(text.contains("--resume 000001-tiny"), "no word of how to go on: {text}");
    let paused_in = text.split("paused: the disk is full under").nth(1).and_then(|t| t.split("(phase ").nth(1)).and_then(|t| t.split(':').next()).unwrap().to_string();
    assert_ne!(paused_in, "demos", "the disk filled before anything was saved, so nothing is tested: {text}");

    disk.resize("size=64m");
    let (ok, text) = train(&spec, &runs);
    assert!(ok, "the run did not go on once there was room: {text}");
    assert!(text.contains("resuming run 000001-tiny (stopped, in phase"), "{text}");
    assert!(text.contains("run 000001-tiny completed"), "{text}");
    // It went on where it paused: the phases completed before the pause are not run again.
    let first = text.lines().filter_map(|l| l.strip_prefix("000001-tiny running phase=")).find(|p| *p != "-").unwrap();
    assert_eq!(first, paused_in, "the resumed run started at `{first}`, not where it paused: {text}");
}

#[test]
fn a_read_only_runs_directory_is_refused_at_the_start_naming_why() {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("tiny.toml");
    std::fs::write(&spec, SPEC).unwrap();
    let runs = dir.path().join("runs");
    let Some(_disk) = Tmpfs::mount(&runs, "size=1m,ro") else {
        eprintln!("SKIPPED: cannot mount a tmpfs here (needs root); the read-only test did not run");
        return;
    };
    let (ok, text) = train(&spec, &runs);
    assert!(!ok, "{text}");
    assert!(text.contains(&format!("the runs directory {} cannot be written: the file system is read-only", runs.display())), "{text}");
}
