//! `pnp export onnx` end to end: a policy cloned by a real (tiny) `pnp train`, in residual mode
//! on the scaled sensing layout (so the scaling is folded into the graph), exported; the file
//! passes `onnx.checker`, onnxruntime reproduces pnp's actions on 10,000 observations from
//! rollouts, and `pnp eval --policy policy.onnx` (tract, no libtorch) ends every episode as the
//! checkpoint does. Bad files get clear errors.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

mod support;

const CLONE: &str = r#"
name = "clone"
phases = ["demos", "bc"]
observation_layout = "sensing"
observation_scaling = true
action_mode = "residual"
[demos]
pick_episodes = 2
place_episodes = 2
[bc]
gradient_steps = 300
"#;

const TIMEOUT: Duration = Duration::from_secs(8 * 60);

fn pnp(args: &[&str]) -> support::Ran {
    support::pnp(args, TIMEOUT)
}

fn ok(args: &[&str]) -> String {
    support::pnp_ok(args, TIMEOUT)
}

fn outcomes(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

#[test]
fn an_exported_policy_acts_as_its_checkpoint_in_onnxruntime_and_in_the_cell() {
    let dir = tempfile::tempdir().unwrap();
    let d = |f: &str| dir.path().join(f).display().to_string();
    std::fs::write(d("clone.toml"), CLONE).unwrap();
    ok(&["train", &d("clone.toml"), "--runs", &d("runs")]);
    let policy = d("runs/000001-clone/bc/policy.pt");

    let summary = ok(&["export", "onnx", "--policy", &policy, "--scenario", "worn", "--out", &d("policy.onnx"), "--samples", &d("samples.safetensors"), "--json"]);
    let summary: serde_json::Value = serde_json::from_str(summary.trim()).unwrap();
    assert_eq!(summary["input_layout"], "sensing", "raw features in: {summary}");
    assert_eq!(summary["trained_layout"], "sensing:scaled");
    assert_eq!(summary["action_mode"], "residual");

    // Another runtime: onnx.checker and onnxruntime against pnp's own actions.
    let py = std::env::var_os("PNP_PYTHON").expect("PNP_PYTHON is not set: run the tests through scripts/test.sh (it sets up onnx and onnxruntime)");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/check_onnx.py");
    let check = support::run(Command::new(py).arg(script).args([d("policy.onnx"), d("samples.safetensors")]), Duration::from_secs(300));
    let text = check.text();
    assert!(check.output.status.success(), "check_onnx.py failed:\n{text}");
    let report: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&check.output.stdout).trim()).unwrap_or_else(|e| panic!("{e}: {text}"));
    assert_eq!(report["samples"], 10_000, "{report}");
    assert!(report["max_abs_diff"].as_f64().unwrap() <= 1e-5, "{report}");

    // In the cell: the ONNX file through tract, against the checkpoint through libtorch.
    let eval = |p: &str, out: &str| ok(&["eval", "--policy", p, "--scenario", "worn", "--episodes", "20", "--seed", "1", "--episodes-out", &d(out), "--json"]);
    let (from_onnx, from_pt) = (eval(&d("policy.onnx"), "onnx.jsonl"), eval(&policy, "pt.jsonl"));
    let (a, b) = (outcomes(&dir.path().join("onnx.jsonl")), outcomes(&dir.path().join("pt.jsonl")));
    assert_eq!(a.len(), 20);
    // Per seed, the same pick, place and episode length. The seat check of a marginal place is
    // chaotic: moving the checkpoint's own actions by 1e-8 flips about a third of this clone's
    // seat outcomes (docs/export.md), so seated is compared as a rate.
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x["seed"], y["seed"]);
        for k in ["picked", "placed", "steps"] {
            assert_eq!(x[k], y[k], "seed {}: `{k}` differs between the ONNX file and the checkpoint\n{from_onnx}\n{from_pt}", x["seed"]);
        }
    }
    assert!(a.iter().filter(|o| o["placed"] == true).count() > 0, "the clone places some pallets, or the comparison says little: {from_onnx}");
    let (ra, rb): (serde_json::Value, serde_json::Value) = (serde_json::from_str(from_onnx.trim()).unwrap(), serde_json::from_str(from_pt.trim()).unwrap());
    let (s, ci) = (ra["seated"].as_f64().unwrap(), &rb["seated_ci"]);
    assert!(s >= ci[0].as_f64().unwrap() && s <= ci[1].as_f64().unwrap(), "seated {s} outside the checkpoint's 95% interval {ci}");

    // Bad input: a file that is not ONNX, and an ONNX-named file of another kind.
    std::fs::write(d("junk.onnx"), b"not a model").unwrap();
    let bad = pnp(&["eval", "--policy", &d("junk.onnx"), "--episodes", "1"]);
    assert!(!bad.output.status.success());
    assert!(bad.text().contains("junk.onnx") && bad.text().contains("not a readable ONNX model"), "{}", bad.text());
    let bad = pnp(&["export", "onnx", "--policy", &d("samples.safetensors"), "--out", &d("x.onnx")]);
    assert!(!bad.output.status.success() && bad.text().contains("samples.safetensors"), "{}", bad.text());
    assert!(!dir.path().join("x.onnx").exists(), "a refused export writes nothing");
}
