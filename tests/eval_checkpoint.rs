//! `pnp eval --policy <run>/<phase>/ppo-NNNNNN.ckpt`: any of a run's PPO checkpoints can be
//! evaluated, as the phase's policy file is. The phase's last checkpoint holds the nets of its
//! `policy.pt`, so the two end every episode alike; a damaged checkpoint is refused, naming it.

use std::time::Duration;

mod support;

/// Demonstrations, a clone and 10 stage-2 updates of 256 steps, in residual mode: about half a
/// minute on 2 cores.
const SPEC: &str = r#"
name = "ckpt"
phases = ["demos", "bc", "stage2"]
observation_layout = "sensing"
observation_scaling = true
action_mode = "residual"
[scenario]
stage2 = "worn"
[demos]
pick_episodes = 2
place_episodes = 2
[bc]
gradient_steps = 200
[ppo]
n_steps = 256
batch_size = 64
n_epochs = 2
[stage2]
total_timesteps = 2560
w_airl_pick = 0.0
w_airl_place = 0.0
"#;

const TIMEOUT: Duration = Duration::from_secs(8 * 60);

fn outcomes(path: &std::path::Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

#[test]
fn a_runs_ppo_checkpoint_evaluates_as_its_policy_file_and_a_damaged_one_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = |f: &str| dir.path().join(f).display().to_string();
    std::fs::write(d("ckpt.toml"), SPEC).unwrap();
    support::pnp_ok(&["train", &d("ckpt.toml"), "--runs", &d("runs")], TIMEOUT);
    let stage2 = dir.path().join("runs/000001-ckpt/stage2");
    let last = stage2.join("ppo-000010.ckpt");
    assert!(last.is_file(), "no checkpoint after 10 updates in {}", stage2.display());

    let eval = |policy: &str, out: &str| {
        let text = support::pnp_ok(&["eval", "--policy", policy, "--scenario", "worn", "--episodes", "6", "--seed", "31", "--episodes-out", &d(out), "--json"], TIMEOUT);
        outcomes(&dir.path().join(out)).into_iter().zip(std::iter::repeat(text)).collect::<Vec<_>>()
    };
    let from_ckpt = eval(&last.display().to_string(), "ckpt.jsonl");
    let from_policy = eval(&stage2.join("policy.pt").display().to_string(), "policy.jsonl");
    assert_eq!(from_ckpt.len(), 6);
    // The same nets on one libtorch thread: the same actions, so every outcome, seated included.
    for ((a, _), (b, text)) in from_ckpt.iter().zip(&from_policy) {
        assert_eq!(a, b, "the checkpoint and policy.pt end an episode differently\n{text}");
    }

    // Two bytes flipped in the tensor data: refused by the checksum, naming the file.
    let mut bytes = std::fs::read(&last).unwrap();
    let n = bytes.len();
    bytes[n - 100] ^= 0x5a;
    bytes[n - 99] ^= 0x5a;
    let damaged = dir.path().join("damaged.ckpt");
    std::fs::write(&damaged, &bytes).unwrap();
    let ran = support::pnp(&["eval", "--policy", &damaged.display().to_string(), "--scenario", "worn", "--episodes", "1", "--json"], TIMEOUT);
    let text = ran.text();
    assert!(!ran.output.status.success(), "a damaged checkpoint was evaluated:\n{text}");
    assert!(text.contains("damaged.ckpt"), "the error does not name the file:\n{text}");
    assert!(!text.contains("panicked"), "{text}");
}
