//! Learning on the real workcell through the real service (`pnp train`: learner, discriminator
//! and actor processes, iceoryx2 between them): a residual policy over the blind expert, trained
//! in stage 2 on worn pallets, seats more pallets than the expert on the same evaluation
//! episodes. The known answer: pressing the pallet about 2 cm into its seat before the release
//! seats about 95% of worn pallets where the expert seats about 75% (`workcell/examples/seat_probe.rs`,
//! docs/results.md). The main job's settings without AIRL, which does not change the seat
//! (docs/results.md, the ablation); fixed seeds, one actor, so the numbers are the same on every
//! run.

use std::process::Command;

const SPEC: &str = r#"
name = "residual-learns"
phases = ["demos", "bc", "stage2", "eval"]
observation_layout = "sensing"
observation_scaling = true
action_mode = "residual"

[scenario]
demos = "smooth"
bc = "smooth"
stage2 = "worn"
eval = "worn"

[seeds]
base = 1

[demos]
pick_episodes = 20
place_episodes = 20

[bc]
gradient_steps = 2_000
log_std_init = [-2.5, -2.5, -1.2, -3.0, -2.5]

[stage2]
total_timesteps = 307_200
w_airl_pick = 0.0
w_airl_place = 0.0

[ppo]
learning_rate = 2e-4
target_kl = 0.02
noise_correlation = 0.95

[eval]
episodes = 100
"#;

#[test]
fn a_residual_policy_trained_in_stage_2_seats_more_worn_pallets_than_the_expert() {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("residual.toml");
    std::fs::write(&spec, SPEC).unwrap();
    let runs = dir.path().join("runs");
    let out = Command::new(env!("CARGO_BIN_EXE_pnp"))
        .args(["train", spec.to_str().unwrap(), "--runs", runs.to_str().unwrap()])
        .output()
        .expect("run pnp train");
    assert!(out.status.success(), "pnp train failed:\n{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    let run = std::fs::read_dir(&runs).unwrap().filter_map(|e| e.ok()).find(|e| e.path().join("eval/report.json").is_file()).expect("a run with an evaluation report");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(run.path().join("eval/report.json")).unwrap()).unwrap();
    let rate = |who: &str, what: &str| report[who][what].as_f64().unwrap_or_else(|| panic!("{who}.{what} in {report}"));
    let ci = |who: &str| -> [f64; 2] { serde_json::from_value(report[who]["seated_ci"].clone()).unwrap() };
    let (learned, expert) = (rate("learned", "seated"), rate("expert", "seated"));
    // The clone (the expert plus a zero-mean correction) seats like the expert; stage 2 must
    // seat clearly more, with 95% intervals apart, and keep the pick and the place.
    assert!(ci("learned")[0] > ci("expert")[1], "seated: learned {learned} {:?} vs expert {expert} {:?}", ci("learned"), ci("expert"));
    assert!(rate("learned", "pick") >= rate("expert", "pick") - 0.02, "{report}");
    assert!(rate("learned", "place") >= rate("expert", "place") - 0.02, "{report}");
}
