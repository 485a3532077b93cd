//! Python reads what Rust writes: `scripts/read_demos.py` (numpy + safetensors only) opens a
//! small dataset, verifies both checksums the way the Rust writer computes them, and reports the
//! shapes, the layout hash and the sums we expect. The interpreter is `$PNP_PYTHON` (set by
//! `scripts/setup.sh`), else `python3`. Missing numpy or safetensors is a failure, not a skip.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use pnp_common::{DemoDataset, DemoMeta, DemoPhase, Episode, ObsLayout, Outcome};

fn python() -> String {
    std::env::var("PNP_PYTHON").unwrap_or_else(|_| "python3".to_string())
}

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/read_demos.py")
}

fn require_python_libs(py: &str) {
    let out = Command::new(py)
        .args(["-c", "import numpy, safetensors"])
        .output()
        .unwrap_or_else(|e| panic!("cannot run the Python interpreter `{py}` ($PNP_PYTHON or python3): {e}"));
    assert!(
        out.status.success(),
        "the Python interpreter `{py}` lacks numpy or safetensors, which the dataset reader needs.\n\
         Install them with `{py} -m pip install numpy safetensors`, or run `bash scripts/test.sh`, \
         which sets up ~/.cache/pnp/venv and exports PNP_PYTHON.\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn dataset() -> DemoDataset {
    let layout =
        ObsLayout::new("thesis+target", &["ee_x", "ee_y", "ee_z", "stage", "target_x", "target_y", "target_z"]);
    let meta = DemoMeta {
        phase: DemoPhase::Place,
        scenario: "worn".into(),
        layout,
        act_dim: 5,
        horizon: 12,
        seed: 7,
        created_by: "pnp-common python_reads_demos test".into(),
        scenario_config: serde_json::json!({ "name": "worn", "spheres": 60, "note": "ünïcode ✓" }),
        extra: BTreeMap::from([("noise".to_string(), "{\"obs_std\": 0.001}".to_string())]),
    };
    let mut ds = DemoDataset::new(meta).unwrap();
    for e in 0..3u64 {
        let obs: Vec<f32> = (0..13 * 7).map(|i| (e * 100 + i) as f32 * 0.25).collect();
        let acts: Vec<f32> = (0..12 * 5).map(|i| ((e as usize + i) % 9) as f32 / 8.0 - 0.5).collect();
        let rewards = vec![0.5f32; 12];
        let stage: Vec<u8> = (0..13).map(|i| if i < 6 { 1 } else { 2 }).collect();
        ds.push_episode(Episode {
            seed: 70 + e,
            obs: &obs,
            acts: &acts,
            rewards: &rewards,
            stage: &stage,
            terminated: e == 2,
            outcome: Outcome { picked: true, placed: e != 1, seated: e == 0 },
        })
        .unwrap();
    }
    ds
}

#[test]
fn python_reads_what_rust_writes() {
    let py = python();
    require_python_libs(&py);
    let ds = dataset();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("place.safetensors");
    ds.write(&path).unwrap();

    let out = Command::new(&py).arg(script()).arg(&path).arg("--json").output().unwrap();
    assert!(
        out.status.success(),
        "read_demos.py refused a valid file:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let s: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("read_demos.py --json prints one JSON object");

    assert_eq!(s["checksum_ok"], true);
    assert_eq!(s["format"], "pnp-demos");
    assert_eq!(s["format_version"], 1);
    assert_eq!(s["phase"], "place");
    assert_eq!(s["scenario"], "worn");
    assert_eq!(s["obs_layout_name"], "thesis+target");
    assert_eq!(s["obs_layout_hash"], ds.meta().layout.hash());
    assert_eq!(s["obs_features"], serde_json::json!(ds.meta().layout.features));
    assert_eq!(s["seed"], 7);
    assert_eq!(s["episodes"], 3);
    assert_eq!(s["horizon"], 12);
    let shapes = serde_json::json!({
        "obs": [3, 13, 7], "acts": [3, 12, 5], "rewards": [3, 12], "dones": [3, 12], "stage": [3, 13],
        "episode_seed": [3], "picked": [3], "placed": [3], "seated": [3],
    });
    assert_eq!(s["shapes"], shapes);
    assert_eq!(s["dtypes"]["obs"], "float32");
    assert_eq!(s["dtypes"]["episode_seed"], "uint64");
    assert_eq!(s["dtypes"]["stage"], "uint8");
    assert_eq!(s["episode_seeds"], serde_json::json!([70, 71, 72]));
    assert_eq!((s["picked"].as_u64(), s["placed"].as_u64(), s["seated"].as_u64()), (Some(3), Some(2), Some(1)));
    assert_eq!(s["terminated"], 1);
    let obs_sum: f64 = ds.obs().iter().map(|&x| x as f64).sum();
    let acts_sum: f64 = ds.acts().iter().map(|&x| x as f64).sum();
    assert!((s["obs_sum"].as_f64().unwrap() - obs_sum).abs() < 1e-6, "{} vs {obs_sum}", s["obs_sum"]);
    assert!((s["acts_sum"].as_f64().unwrap() - acts_sum).abs() < 1e-6, "{} vs {acts_sum}", s["acts_sum"]);
    assert!((s["mean_return"].as_f64().unwrap() - 6.0).abs() < 1e-9);

    // The human summary works too.
    let out = Command::new(&py).arg(script()).arg(&path).output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("checksums ok") && text.contains("3 episodes x 12 steps"), "{text}");
}

#[test]
fn python_detects_damage_like_rust() {
    let py = python();
    require_python_libs(&py);
    let ds = dataset();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("damaged.safetensors");
    let mut bytes = ds.to_bytes();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;

    // One flipped bit in the data section.
    bytes[8 + n + 33] ^= 0x04;
    std::fs::write(&path, &bytes).unwrap();
    assert!(DemoDataset::read(&path, None).is_err());
    let out = Command::new(&py).arg(script()).arg(&path).output().unwrap();
    assert_eq!(out.status.code(), Some(1), "{}", String::from_utf8_lossy(&out.stderr));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("damaged") && err.contains("tensor data"), "{err}");

    // An edited metadata value of the same length: only the metadata checksum sees it.
    let mut bytes = ds.to_bytes();
    let at = bytes.windows(6).position(|w| w == b"\"worn\"").unwrap();
    bytes[at + 1..at + 5].copy_from_slice(b"harz");
    std::fs::write(&path, &bytes).unwrap();
    assert!(DemoDataset::read(&path, None).is_err());
    let out = Command::new(&py).arg(script()).arg(&path).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.code() == Some(1) && err.contains("metadata SHA-256"), "{err}");

    // Truncated.
    let bytes = ds.to_bytes();
    std::fs::write(&path, &bytes[..bytes.len() - 10]).unwrap();
    let out = Command::new(&py).arg(script()).arg(&path).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.code() == Some(1) && err.contains("truncated"), "{err}");
}
