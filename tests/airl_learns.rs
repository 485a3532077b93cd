//! AIRL on the real workcell through the real service (`pnp train`: learner, discriminator and
//! actor processes): after the clone, the discriminator stays in the thesis's healthy band
//! (4.1.1: accuracy 0.3-0.8) instead of the corner (expert 0.0 / generator 1.0) where -log pi
//! puts it. The known answer: with a demonstrator whose correction is drawn as the clone's
//! policy draws it and a learned logit offset, D starts at one half and the two classes differ
//! only by what the policy's rollouts change; with the thesis's discriminator and the default
//! demonstrator, -log pi (several nats) decides every label. Fixed seeds, one actor.

use std::collections::BTreeMap;
use std::process::Command;

const BASE: &str = r#"
phases = ["demos", "bc", "airl-pick"]
observation_layout = "sensing"
observation_scaling = true
action_mode = "residual"

[scenario]
demos = "smooth"
bc = "smooth"
airl-pick = "smooth"

[seeds]
base = 1

[demos]
pick_episodes = 20
place_episodes = 20

[bc]
gradient_steps = 2_000
log_std_init = [-2.5, -2.5, -1.2, -3.0, -2.5]

[ppo]
learning_rate = 2e-4
target_kl = 0.02
noise_correlation = 0.95
"#;

/// The main job's discriminator and demonstrator settings (assets/runs/default.toml).
const HEALTHY: &str = r#"
[demos.noise]
action_sigma = [0.0821, 0.0821, 0.3012, 0.0498]
near_fraction = 1.0
grip_sigma = 0.0821

[airl]
learn_offset = true
n_disc_updates_per_round = 4
normalize_input = true
total_timesteps_pick = 20_480
"#;

/// The thesis's discriminator (imitation's) and the default demonstrator.
const CORNER: &str = r#"
[airl]
total_timesteps_pick = 20_480
"#;

/// Runs `pnp train` on the spec; returns each `airl-pick/disc/*` curve of its scalars.
fn disc_curves(name: &str, sections: &str) -> BTreeMap<String, Vec<f64>> {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join(format!("{name}.toml"));
    std::fs::write(&spec, format!("name = \"{name}\"\n{BASE}\n{sections}")).unwrap();
    let runs = dir.path().join("runs");
    let out = Command::new(env!("CARGO_BIN_EXE_pnp")).args(["train", spec.to_str().unwrap(), "--runs", runs.to_str().unwrap()]).output().expect("run pnp train");
    assert!(out.status.success(), "pnp train failed:\n{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    let run = std::fs::read_dir(&runs).unwrap().filter_map(|e| e.ok()).find(|e| e.path().join("logs/scalars.csv").is_file()).expect("a run with scalars");
    let csv = std::fs::read_to_string(run.path().join("logs/scalars.csv")).unwrap();
    let mut curves: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for line in csv.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        if let Some(tag) = f[2].strip_prefix("airl-pick/disc/") {
            curves.entry(tag.to_string()).or_default().push(f[3].parse().unwrap());
        }
    }
    assert_eq!(curves.get("disc_acc").map(Vec::len), Some(10), "10 rounds of 2048 steps: {curves:?}");
    curves
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
fn the_discriminator_stays_in_the_healthy_band_after_the_clone() {
    let healthy = disc_curves("healthy", HEALTHY);
    for tag in ["disc_acc_expert", "disc_acc_gen"] {
        let v = &healthy[tag];
        assert!(v.iter().all(|&a| (0.2..=0.8).contains(&a)), "{tag} left 0.2-0.8: {v:?}");
    }
    let acc = mean(&healthy["disc_acc"]);
    assert!((0.3..=0.8).contains(&acc), "mean disc_acc {acc}: {healthy:?}");

    // The same run with the thesis's discriminator and demonstrator: the corner.
    let corner = disc_curves("corner", CORNER);
    assert!(mean(&corner["disc_acc_expert"]) < 0.05 && mean(&corner["disc_acc_gen"]) > 0.9, "{corner:?}");
}
