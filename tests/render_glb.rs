//! `pnp render --glb`: the 3-D replay of an episode from the command line, for the expert and
//! for a saved policy (a tiny clone), beside the 2-D pictures or alone; and a frame of it drawn
//! by `scripts/render_glb_frame.py` (numpy, matplotlib, trimesh in the test venv), which reads
//! the file as a viewer would and says what the frame shows.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

mod support;

const TIMEOUT: Duration = Duration::from_secs(5 * 60);

fn pnp(args: &[&str]) -> support::Ran {
    support::pnp(args, TIMEOUT)
}

fn ok(args: &[&str]) -> String {
    support::pnp_ok(args, TIMEOUT)
}

/// The step count of the summary line: `pallet 13: picked true placed true seated true in 512 steps`.
fn steps_of(stdout: &str) -> usize {
    let line = stdout.lines().find(|l| l.starts_with("pallet ")).unwrap_or_else(|| panic!("no summary line in:\n{stdout}"));
    line.split_whitespace().rev().nth(1).unwrap().parse().unwrap()
}

/// The glb's keyframe count per animation channel (read from its JSON chunk's accessors).
fn keyframes(glb: &Path) -> Vec<u64> {
    let bytes = std::fs::read(glb).unwrap();
    assert_eq!(&bytes[..4], b"glTF");
    let n = u32::from_le_bytes(bytes[12..16].try_into().unwrap()) as usize;
    let doc: serde_json::Value = serde_json::from_slice(&bytes[20..20 + n]).unwrap();
    let anim = &doc["animations"][0];
    anim["channels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            let s = &anim["samplers"][c["sampler"].as_u64().unwrap() as usize];
            let (i, o) = (&doc["accessors"][s["input"].as_u64().unwrap() as usize], &doc["accessors"][s["output"].as_u64().unwrap() as usize]);
            assert_eq!(i["count"], o["count"]);
            i["count"].as_u64().unwrap()
        })
        .collect()
}

#[test]
fn the_expert_and_a_saved_policy_replay_as_glb() {
    let dir = tempfile::tempdir().unwrap();
    let d = |f: &str| dir.path().join(f).display().to_string();

    // The expert: the replay beside the pictures.
    let out = ok(&["render", "--policy", "expert", "--scenario", "worn", "--seed", "3", "--out", &d("pics"), "--glb", &d("expert.glb")]);
    let steps = steps_of(&out);
    assert!(out.contains("expert.glb"), "{out}");
    for f in ["top.png", "side.png", "timeline.png", "trace.csv"] {
        assert!(dir.path().join("pics").join(f).is_file(), "{f}");
    }
    let k = keyframes(&dir.path().join("expert.glb"));
    assert!(!k.is_empty() && k.iter().all(|&n| n as usize == steps), "{k:?} vs {steps} steps");

    // Neither output: refused.
    let ran = pnp(&["render", "--policy", "expert", "--seed", "3"]);
    assert!(!ran.output.status.success());
    assert!(ran.text().contains("--glb"), "{}", ran.text());

    // A saved policy: a clone of one demonstration, correcting the expert in residual mode.
    ok(&["demos", "--phase", "pick", "--scenario", "smooth", "--episodes", "1", "--seed", "1", "--out", &d("demos.safetensors")]);
    ok(&["bc", "--demos", &d("demos.safetensors"), "--steps", "20", "--out", &d("policy.pt")]);
    let out = ok(&["render", "--policy", &d("policy.pt"), "--action-mode", "residual", "--scenario", "worn", "--seed", "3", "--glb", &d("policy.glb")]);
    let steps = steps_of(&out);
    let k = keyframes(&dir.path().join("policy.glb"));
    assert!(!k.is_empty() && k.iter().all(|&n| n as usize == steps), "{k:?} vs {steps} steps");

    // A frame of the expert's replay, drawn the way a viewer reads the file.
    let py = std::env::var_os("PNP_PYTHON").expect("PNP_PYTHON is not set: run the tests through scripts/test.sh (it sets up matplotlib and trimesh)");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/render_glb_frame.py");
    let check = support::run(Command::new(py).arg(script).args([&d("expert.glb"), "--frame", "grip", "--around", "gripper", "--out", &d("grip.png")]), Duration::from_secs(300));
    let text = check.text();
    assert!(check.output.status.success(), "render_glb_frame.py failed:\n{text}");
    let s: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&check.output.stdout).trim()).unwrap_or_else(|e| panic!("{e}: {text}"));
    let again = steps_of(&ok(&["render", "--policy", "expert", "--scenario", "worn", "--seed", "3", "--glb", &d("again.glb")]));
    assert_eq!(s["keyframes"], serde_json::json!([again]), "one keyframe per step on every channel: {s}");
    assert_eq!(s["nodes"], 37, "{s}");
    assert_eq!(s["grip"], "engaged", "at the grip event: {s}");
    assert_eq!(s["stage"], 1, "{s}");
    assert_eq!(s["trimesh_nodes"], 36, "trimesh sees every body's mesh: {s}");
    let png = std::fs::read(d("grip.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    // The same episode twice: the same file, byte for byte.
    assert_eq!(std::fs::read(d("expert.glb")).unwrap(), std::fs::read(d("again.glb")).unwrap());
}
