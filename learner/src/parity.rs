//! Running the Python reference scripts (Stable-Baselines3, imitation, gymnasium) that the
//! parity tests and benchmarks compare against. The interpreter is `$PNP_PYTHON` (set by
//! `scripts/setup.sh`), else `python3`; a missing package is an error that says what to install,
//! never a silent skip.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, Context};

/// The interpreter the reference scripts run under.
pub fn python() -> PathBuf {
    std::env::var_os("PNP_PYTHON").map(PathBuf::from).unwrap_or_else(|| PathBuf::from("python3"))
}

/// The workspace's `scripts/parity` folder.
pub fn scripts_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("scripts").join("parity")
}

/// Fails with an explanation unless every module in `modules` imports.
pub fn require_python_modules(modules: &[&str]) -> anyhow::Result<()> {
    let py = python();
    let code = format!("import {}", modules.join(", "));
    let out = Command::new(&py)
        .args(["-c", &code])
        .output()
        .with_context(|| format!("starting the Python interpreter {} (set PNP_PYTHON; `source scripts/setup.sh`)", py.display()))?;
    if !out.status.success() {
        bail!(
            "the reference packages are missing from {}: `{code}` failed:\n{}\ninstall them with `PNP_SETUP_PYTHON_TESTS=1 source scripts/setup.sh`",
            py.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(())
}

/// Runs `scripts/parity/<script>` with `args`; returns its stdout, or an error carrying stderr.
pub fn run_script(script: &str, args: &[&str]) -> anyhow::Result<String> {
    let py = python();
    let path = scripts_dir().join(script);
    let out = Command::new(&py)
        .arg(&path)
        .args(args)
        .output()
        .with_context(|| format!("running {} {}", py.display(), path.display()))?;
    if !out.status.success() {
        bail!("{} failed ({}):\n{}", path.display(), out.status, String::from_utf8_lossy(&out.stderr));
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Largest `|ours - theirs| / max(1, |theirs|)` over all entries, with the flat index where it
/// occurs. Shapes must agree in element count.
pub fn max_scaled_diff(ours: &tch::Tensor, theirs: &tch::Tensor) -> (f64, usize) {
    let a: Vec<f64> = Vec::<f64>::try_from(ours.to_kind(tch::Kind::Double).flatten(0, -1)).expect("f64");
    let b: Vec<f64> = Vec::<f64>::try_from(theirs.to_kind(tch::Kind::Double).flatten(0, -1)).expect("f64");
    assert_eq!(a.len(), b.len(), "element counts differ: ours {:?}, theirs {:?}", ours.size(), theirs.size());
    let mut worst = (0.0, 0);
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        let d = (x - y).abs() / y.abs().max(1.0);
        // NaN counts as the worst difference.
        if d.is_nan() || d > worst.0 {
            worst = (d, i);
        }
    }
    worst
}

/// Collects every mismatch beyond `tol` (see [`max_scaled_diff`]) as a line naming the
/// quantity; empty when all match.
#[derive(Default)]
pub struct ParityReport {
    pub lines: Vec<String>,
    pub failures: usize,
}

impl ParityReport {
    pub fn check(&mut self, name: &str, ours: &tch::Tensor, theirs: &tch::Tensor, tol: f64) {
        let (d, i) = max_scaled_diff(ours, theirs);
        let ok = d <= tol;
        if !ok {
            self.failures += 1;
        }
        self.lines.push(format!("{} {name}: max scaled diff {d:.2e} at {i}", if ok { "ok  " } else { "FAIL" }));
    }

    pub fn check_scalar(&mut self, name: &str, ours: f64, theirs: f64, tol: f64) {
        self.check(name, &tch::Tensor::from_slice(&[ours]), &tch::Tensor::from_slice(&[theirs]), tol);
    }

    /// Panics listing every line when anything failed; prints the lines otherwise.
    pub fn finish(&self, what: &str) {
        let text = self.lines.join("\n");
        assert!(self.failures == 0, "{what}: {} mismatch(es) against the reference:\n{text}", self.failures);
        println!("{what}:\n{text}");
    }
}
