//! Event files read back by TensorBoard's own reader (`EventAccumulator`), through Python.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use pnp_telemetry::{EventWriter, RunLog};

/// Prints `{"file_version": 2.0, "scalars": {tag: [[step, repr(value)], ...]}}`; values as
/// `repr` strings because JSON has no NaN or infinity.
const READ_SCALARS: &str = r#"
import json, sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
acc = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0})
acc.Reload()
scalars = {t: [[e.step, repr(e.value)] for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}
print(json.dumps({"file_version": acc.file_version, "scalars": scalars}))
"#;

type Scalars = BTreeMap<String, Vec<(i64, f64)>>;

fn python() -> PathBuf {
    std::env::var_os("PNP_PYTHON")
        .map(PathBuf::from)
        .expect("PNP_PYTHON is not set: run the tests through scripts/test.sh (it sets up Python with TensorBoard)")
}

/// What TensorBoard reads from the event files in `dir`:
/// `(file version as TensorBoard parsed it from `brain.Event:N`, scalars)`.
fn read_with_tensorboard(dir: &Path) -> (Option<f64>, Scalars) {
    let out = Command::new(python())
        .arg("-c")
        .arg(READ_SCALARS)
        .arg(dir)
        .output()
        .expect("running PNP_PYTHON");
    assert!(
        out.status.success(),
        "TensorBoard reader failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).expect("reader prints JSON");
    let mut scalars = Scalars::new();
    for (tag, events) in json["scalars"].as_object().unwrap() {
        let events = events.as_array().unwrap().iter().map(|e| {
            let value: f64 = e[1].as_str().unwrap().parse().unwrap();
            (e[0].as_i64().unwrap(), value)
        });
        scalars.insert(tag.clone(), events.collect());
    }
    (json["file_version"].as_f64(), scalars)
}

/// TensorBoard keeps `f32`; compare with what survives that.
fn as_stored(value: f64) -> f64 {
    value as f32 as f64
}

fn same_value(a: f64, b: f64) -> bool {
    a == b || (a.is_nan() && b.is_nan())
}

#[test]
fn tensorboard_reads_back_every_scalar() {
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    let mut log = RunLog::open(&logs).unwrap();
    let mut expected = Scalars::new();
    for step in [0i64, 1, 2, 10, 2048] {
        let loss = -0.1 * step as f64 - 0.333;
        let reward = 1.0 + step as f64 / 7.0;
        log.scalars(step, &[("ppo/loss", loss), ("rollout/mean_reward", reward)])
            .unwrap();
        log.scalar("ppo/approx_kl", step, 1e-4 * step as f64)
            .unwrap();
        for (tag, value) in [
            ("ppo/loss", loss),
            ("rollout/mean_reward", reward),
            ("ppo/approx_kl", 1e-4 * step as f64),
        ] {
            expected
                .entry(tag.into())
                .or_default()
                .push((step, as_stored(value)));
        }
    }
    log.scalars(
        3,
        &[("odd/nan", f64::NAN), ("odd/neg_inf", f64::NEG_INFINITY)],
    )
    .unwrap();
    expected.insert("odd/nan".into(), vec![(3, f64::NAN)]);
    expected.insert("odd/neg_inf".into(), vec![(3, f64::NEG_INFINITY)]);
    log.flush().unwrap();

    let (file_version, read) = read_with_tensorboard(&logs);
    assert_eq!(file_version, Some(2.0), "first event is `brain.Event:2`");
    assert_eq!(
        read.keys().collect::<Vec<_>>(),
        expected.keys().collect::<Vec<_>>()
    );
    for (tag, want) in &expected {
        let got = &read[tag];
        let matches = got.len() == want.len()
            && got
                .iter()
                .zip(want)
                .all(|(g, w)| g.0 == w.0 && same_value(g.1, w.1));
        assert!(matches, "{tag}: TensorBoard read {got:?}, wrote {want:?}");
    }
    assert!(
        read["ppo/loss"].iter().any(|&(_, v)| v < 0.0),
        "negative values survive"
    );
}

#[test]
fn event_file_is_named_for_tensorboard() {
    let dir = tempfile::tempdir().unwrap();
    let first = EventWriter::create(dir.path()).unwrap();
    let second = EventWriter::create(dir.path()).unwrap();
    let name = first
        .path()
        .file_name()
        .unwrap()
        .to_str()
        .unwrap()
        .to_owned();
    let parts: Vec<&str> = name.split('.').collect();
    assert!(name.starts_with("events.out.tfevents."), "{name}");
    assert!(parts[3].parse::<u64>().is_ok(), "unix seconds in {name}");
    assert!(
        name.ends_with(&format!(".{}.pnp", std::process::id())),
        "{name}"
    );
    assert_ne!(
        first.path(),
        second.path(),
        "a second writer never overwrites the first"
    );
}

#[test]
fn truncated_event_file_keeps_the_records_before_the_cut() {
    let dir = tempfile::tempdir().unwrap();
    let mut writer = EventWriter::create(dir.path()).unwrap();
    let mut len_after = Vec::new();
    for step in 0..5 {
        writer.add_scalar("loss", step, -(step as f64)).unwrap();
        writer.flush().unwrap();
        len_after.push(std::fs::metadata(writer.path()).unwrap().len());
    }
    // Cut the last record in the middle, as a crash mid-write would.
    let cut = (len_after[3] + len_after[4]) / 2;
    let path = writer.path().to_owned();
    drop(writer);
    std::fs::OpenOptions::new()
        .write(true)
        .open(&path)
        .unwrap()
        .set_len(cut)
        .unwrap();

    let (_, read) = read_with_tensorboard(dir.path());
    assert_eq!(
        read["loss"],
        vec![(0, 0.0), (1, -1.0), (2, -2.0), (3, -3.0)]
    );
}
