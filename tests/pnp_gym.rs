//! The Python package `pnp_gym` (gym/), through its own pytest suite in the set-up's virtual
//! environment: gymnasium's and SB3's env checkers, the registered ids, the expert against this
//! build's `pnp eval`, the SB3 vector environment, SB3 PPO on it, no libtorch in the extension.
//! scripts/setup.sh builds and installs the package (maturin) when the Python tests are set up.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

mod support;

#[test]
fn the_python_package_passes_its_suite() {
    let py = std::env::var_os("PNP_PYTHON").expect("PNP_PYTHON is not set: run the tests through scripts/test.sh (it builds and installs pnp_gym)");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let ran = support::run(
        Command::new(py)
            .args(["-m", "pytest", "-q", "-p", "no:cacheprovider"])
            .arg(root.join("gym/tests"))
            .env("PNP_BIN", env!("CARGO_BIN_EXE_pnp"))
            .current_dir(root),
        Duration::from_secs(10 * 60),
    );
    assert!(!ran.timed_out, "pytest gym/tests hung:\n{}\n{}", ran.text(), ran.stacks);
    assert!(ran.output.status.success(), "pytest gym/tests failed:\n{}", ran.text());
}
