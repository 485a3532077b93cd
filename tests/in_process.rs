//! The fast path: `pnp train --in-process` runs the discriminator, the learner and the actor as
//! threads of one process, over the same transports, and gives the cluster's numbers: with one
//! actor and the same seed, the same evaluation and bit-identical policies and reward nets.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

mod support;

/// A tiny run takes well under a minute; past this it is a hang, and the test says where.
const TIMEOUT: Duration = Duration::from_secs(8 * 60);

/// Every phase, a few PPO rounds each: about half a minute per run on 2 cores.
const TINY: &str = r#"
name = "tiny"
phases = ["demos", "bc", "airl-pick", "airl-place", "stage2", "eval"]
observation_layout = "sensing"
observation_scaling = true
action_mode = "residual"
[demos]
pick_episodes = 2
place_episodes = 2
[bc]
gradient_steps = 200
[airl]
demo_batch_size = 64
learn_offset = true
total_timesteps_pick = 512
total_timesteps_place = 512
[ppo]
n_steps = 256
batch_size = 64
n_epochs = 2
[stage2]
total_timesteps = 512
airl_share = 0.1
[eval]
episodes = 2
"#;

fn train(spec: &Path, runs: &Path, extra: &[&str]) -> std::path::PathBuf {
    let mut args = vec!["train", spec.to_str().unwrap(), "--runs", runs.to_str().unwrap(), "--set", "eval.episodes=4"];
    args.extend(extra);
    let ran = support::run(Command::new(env!("CARGO_BIN_EXE_pnp")).args(&args), TIMEOUT);
    assert!(
        !ran.timed_out && ran.output.status.success(),
        "pnp train {extra:?} {}:\n{}\n{}\n{}",
        if ran.timed_out { "hung" } else { "failed" },
        ran.text(),
        support::log_tails(runs, 60),
        ran.stacks
    );
    runs.join("000001-tiny")
}

fn bytes(run: &Path, file: &str) -> Vec<u8> {
    std::fs::read(run.join(file)).unwrap_or_else(|e| panic!("{}: {e}", run.join(file).display()))
}

/// A safetensors file's header, parsed (its metadata is a map, written in no fixed order), and
/// its tensor bytes.
fn safetensors_parts(b: &[u8]) -> (serde_json::Value, Vec<u8>) {
    let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    (serde_json::from_slice(&b[8..8 + n]).unwrap(), b[8 + n..].to_vec())
}

#[test]
fn in_process_gives_the_clusters_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("tiny.toml");
    std::fs::write(&spec, TINY).unwrap();
    let cluster = train(&spec, &dir.path().join("cluster"), &[]);
    let fast = train(&spec, &dir.path().join("fast"), &["--in-process"]);
    // The override reached the run, and the run stored the resolved spec.
    let stored: serde_json::Value = serde_json::from_slice(&bytes(&fast, "spec.json")).unwrap();
    assert_eq!(stored["eval"]["episodes"], 4, "{stored}");
    let report = |run: &Path| -> serde_json::Value { serde_json::from_slice(&bytes(run, "eval/report.json")).unwrap() };
    let (a, b) = (report(&cluster), report(&fast));
    assert_eq!(a["learned"]["episodes"], 4);
    for key in ["learned", "expert", "lineage"] {
        let strip = |v: &serde_json::Value| {
            let mut v = v.clone();
            // Wall time is the only thing allowed to differ.
            fn drop_wall(v: &mut serde_json::Value) {
                match v {
                    serde_json::Value::Object(m) => {
                        m.remove("wall_s");
                        m.values_mut().for_each(drop_wall);
                    }
                    serde_json::Value::Array(a) => a.iter_mut().for_each(drop_wall),
                    _ => {}
                }
            }
            drop_wall(&mut v);
            v
        };
        assert_eq!(strip(&a[key]), strip(&b[key]), "eval/report.json `{key}` differs");
    }
    for file in ["bc/policy.pt", "airl-pick/reward-net.safetensors", "airl-place/reward-net.safetensors", "airl-place/policy.pt", "stage2/policy.pt"] {
        let (ha, ta) = safetensors_parts(&bytes(&cluster, file));
        let (hb, tb) = safetensors_parts(&bytes(&fast, file));
        assert_eq!(ha, hb, "{file}: the header (metadata, shapes, offsets) differs");
        assert!(ta == tb, "{file}: the tensors differ between the cluster and the in-process run");
    }
}
