//! The CLI contract that later checks rely on, exercised through the real binary.

use std::process::Command;

fn pnp(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_pnp")).args(args).output().expect("run pnp")
}

#[test]
fn eval_json_has_the_contract_fields() {
    let out = pnp(&["eval", "--policy", "expert", "--scenario", "smooth", "--episodes", "2", "--seed", "3", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    assert_eq!(v["episodes"], 2);
    for k in ["pick", "place", "seated"] {
        let r = v[k].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&r), "{k} = {r}");
        let ci = v[format!("{k}_ci")].as_array().unwrap();
        let (lo, hi) = (ci[0].as_f64().unwrap(), ci[1].as_f64().unwrap());
        assert!(lo <= r && r <= hi, "{k} {r} outside [{lo}, {hi}]");
    }
    assert!(v["mean_steps"].as_f64().unwrap() > 0.0);
    assert!(v["safety_violations_per_episode"].as_f64().unwrap() >= 0.0);
}

#[test]
fn bad_arguments_get_a_clear_error_and_a_non_zero_exit() {
    for (args, needle) in [
        (vec!["eval", "--scenario", "muddy", "--episodes", "1"], "unknown scenario `muddy`"),
        (vec!["eval", "--episodes", "-4"], "--episodes must be a positive number, got -4"),
        (vec!["demos", "--phase", "pick", "--episodes", "0", "--out", "x.safetensors"], "--episodes must be a positive number"),
        (vec!["eval", "--seed", "-1", "--episodes", "1"], "--seed must not be negative"),
        (vec!["eval", "--seed", "18446744073709551616", "--episodes", "1"], "--seed must be at most 18446744073709551615"),
        (vec!["train", "small", "--runs", "target/cli-set-test-runs", "--set", "ppo.lr=1"], "unknown field `lr`"),
        (vec!["train", "small", "--runs", "target/cli-set-test-runs", "--set", "ppo.n_steps"], "KEY=VALUE"),
        (vec!["train", "small", "--runs", "target/cli-set-test-runs", "--set", "cluster.learner_device=gpu"], "unknown device `gpu`: expected `cpu`, `cuda` or `cuda:N`"),
        // No machine this runs on has 64 GPUs; refused before any process starts, naming the key.
        (vec!["train", "small", "--runs", "target/cli-set-test-runs", "--set", "cluster.discriminator_device=cuda:63"], "`cluster.discriminator_device = \"cuda:63\"` of spec small: device `cuda:63`: libtorch"),
        (vec!["discriminator", "--state", "target/cli-device-test-disc", "--listen", "127.0.0.1:0", "--device", "cuda:63"], "pnp discriminator --device: device `cuda:63`: libtorch"),
        (vec!["learner", "--device", "tpu"], "unknown device `tpu`"),
    ] {
        let out = pnp(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} should fail");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
}

#[test]
fn a_scenario_file_with_a_workspace_that_misses_the_targets_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("far.toml");
    std::fs::write(&f, "scenario = \"far\"\n[motion]\nworkspace_min = [3.0, -1.7, 0.6, -3.14]\nworkspace_max = [4.0, 1.7, 2.1, 3.14]\n").unwrap();
    let out = pnp(&["eval", "--scenario", f.to_str().unwrap(), "--episodes", "1"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("motion.workspace"), "{err}");
}

#[test]
fn demos_write_a_dataset_of_fixed_horizon_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("pick.safetensors");
    let out = pnp(&["demos", "--phase", "pick", "--scenario", "smooth", "--episodes", "2", "--seed", "1", "--out", f.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let data = pnp_common::dataset::DemoDataset::read(&f, None).unwrap();
    assert_eq!(data.len(), 2);
    assert_eq!(data.horizon(), 600);
    assert_eq!(data.meta().layout.name, "thesis+target");
    // The expert picked in both episodes and then held still.
    assert!((0..2).all(|i| data.outcome(i).picked));
}

#[test]
fn bench_env_json_has_the_contract_fields_and_a_consistent_breakdown() {
    let out = pnp(&["bench", "env", "--steps", "200", "--k", "2", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    assert_eq!(v["scenario"], "worn");
    let rate = v["env_steps_per_sec"].as_f64().unwrap();
    assert!(rate > 0.0);
    // 10 physics steps per env step (WORKCELL.md: 240 Hz physics, 24 Hz control).
    assert!((v["physics_steps_per_sec"].as_f64().unwrap() - 10.0 * rate).abs() < 1e-6 * rate);
    assert_eq!(v["vec_k"], 2);
    assert!(v["vec_env_steps_per_sec"].as_f64().unwrap() > 0.0);
    assert!(v["expert_env_steps_per_sec"].as_f64().unwrap() > 0.0);
    // The breakdown covers every step once, and its parts add up to the whole.
    let states = v["states"].as_array().unwrap();
    let names: Vec<&str> = states.iter().map(|s| s["state"].as_str().unwrap()).collect();
    assert_eq!(names, ["free", "gripper", "contact"]);
    let share: f64 = states.iter().map(|s| s["share_of_steps"].as_f64().unwrap()).sum();
    assert!((share - 1.0).abs() < 1e-9, "shares sum to {share}");
    let us: f64 = states.iter().map(|s| s["share_of_steps"].as_f64().unwrap() * s["us_per_env_step"].as_f64().unwrap()).sum();
    let whole = v["us_per_env_step"].as_f64().unwrap();
    // (The states time env.step inside the loop the whole is timed over: a part, never more.)
    assert!(us > 0.0 && us <= whole * 1.0001, "the states' time {us} us against {whole} us per step");
    // The contact steps by pallets awake: every contact step once, and all of their time. A
    // reset leaves the stacks awake for their first steps, so there are some, and the solver
    // then works on the nests' pallet-pallet pairs.
    let contact = &states[2];
    let by_awake = v["contact_by_awake"].as_array().unwrap();
    let steps: u64 = by_awake.iter().map(|a| a["steps"].as_u64().unwrap()).sum();
    assert_eq!(steps as f64, (contact["share_of_steps"].as_f64().unwrap() * 200.0).round());
    assert!(steps > 0);
    assert!(by_awake.iter().all(|a| (1..=20).contains(&a["awake_pallets"].as_u64().unwrap())));
    let share: f64 = by_awake.iter().map(|a| a["share_of_contact_time"].as_f64().unwrap()).sum();
    assert!((share - 1.0).abs() < 1e-9, "contact time shares sum to {share}");
    let pairs = v["contact_pairs"].as_array().unwrap();
    let kinds: Vec<&str> = pairs.iter().map(|c| c["kinds"].as_str().unwrap()).collect();
    assert_eq!(kinds, ["pallet-pallet", "pallet-fixed", "robot-pallet", "robot-fixed"]);
    let nests = &pairs[0];
    assert!(nests["pairs"].as_f64().unwrap() > 0.0);
    assert!(nests["manifolds"].as_f64().unwrap() >= nests["pairs"].as_f64().unwrap());
}

/// A saved policy through the CLI as a user would: `pnp demos`, `pnp bc`, then `pnp eval
/// --policy FILE` twice (the same numbers), and fed another layout (refused, naming both).
#[test]
fn a_saved_policy_evaluates_reproducibly_and_refuses_another_layout() {
    let dir = tempfile::tempdir().unwrap();
    let path = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    for (phase, seed) in [("pick", "1000"), ("place", "2000")] {
        let out = pnp(&["demos", "--phase", phase, "--scenario", "smooth", "--episodes", "2", "--seed", seed, "--layout", "sensing:scaled", "--out", &path(&format!("{phase}.safetensors"))]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let out = pnp(&["bc", "--demos", &path("pick.safetensors"), &path("place.safetensors"), "--steps", "50", "--out", &path("bc.pt")]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let eval = || {
        let out = pnp(&["eval", "--policy", &path("bc.pt"), "--scenario", "smooth", "--episodes", "2", "--seed", "1", "--json"]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let mut v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        v.as_object_mut().unwrap().remove("wall_s");
        v
    };
    let first = eval();
    assert_eq!(first["episodes"], 2);
    assert!(first["env_steps"].as_u64().unwrap() > 0);
    assert_eq!(first, eval(), "the same policy, seeds and scenario give the same report");
    let out = pnp(&["eval", "--policy", &path("bc.pt"), "--layout", "thesis+target", "--scenario", "smooth", "--episodes", "1"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("thesis+target") && err.contains("sensing:scaled"), "{err}");
}

#[test]
fn report_of_a_folder_that_is_not_a_finished_run_names_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    let out = pnp(&["report", dir.path().to_str().unwrap(), "--out", dir.path().join("r").to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("spec.json"), "{err}");
    // A run whose evaluation never finished: the error says so, and nothing is written.
    std::fs::write(dir.path().join("spec.json"), "{\"name\": \"x\"}").unwrap();
    let out = pnp(&["report", dir.path().to_str().unwrap(), "--out", dir.path().join("r").to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("eval phase did not finish"), "{err}");
    assert!(!dir.path().join("r").exists());
}
