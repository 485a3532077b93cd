//! The MuJoCo cell that `scripts/bench_mujoco.py` steps beside pnp's (docs/workcell.md, "Against
//! MuJoCo") is generated from the project's own numbers. The committed model must be what the
//! script generates from today's sources: a change to the workcell's geometry or layout that
//! the script does not follow, or that leaves the committed model behind, fails here (the
//! script once read the layout's defaults from a file they had moved out of).

use std::path::Path;
use std::process::Command;
use std::time::Duration;

mod support;

#[test]
fn the_committed_mujoco_model_is_what_the_script_generates() {
    let py = std::env::var_os("PNP_PYTHON").expect("PNP_PYTHON is not set: run the tests through scripts/test.sh (it installs mujoco)");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pnp_cell.xml");
    let ran = support::run(
        Command::new(py).arg(root.join("scripts/bench_mujoco.py")).arg("--write-model").arg(&out).current_dir(root),
        Duration::from_secs(120),
    );
    assert!(!ran.timed_out, "bench_mujoco.py --write-model hung:\n{}", ran.text());
    assert!(ran.output.status.success(), "bench_mujoco.py --write-model failed:\n{}", ran.text());
    let generated = std::fs::read_to_string(&out).unwrap();
    let committed = std::fs::read_to_string(root.join("assets/mujoco/pnp_cell.xml")).unwrap();
    if generated != committed {
        let first = generated.lines().zip(committed.lines()).position(|(g, c)| g != c);
        panic!(
            "assets/mujoco/pnp_cell.xml is not what scripts/bench_mujoco.py generates now (first difference at line {}); \
             regenerate it: python scripts/bench_mujoco.py --write-model assets/mujoco/pnp_cell.xml",
            first.map_or("past the shorter file's end".into(), |i| (i + 1).to_string())
        );
    }
}
