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
