#!/usr/bin/env bash
# The test command of the README quick start: set up what is missing, then run the whole suite.
set -euo pipefail
cd "$(dirname "$0")/.."
PNP_SETUP_PYTHON_TESTS=1 source scripts/setup.sh
# The compose end-to-end test needs a running Docker engine; on a machine without one it is
# skipped, loudly (CI's machine has one, so there it always runs).
if ! docker info >/dev/null 2>&1; then
  echo "test.sh: no usable Docker engine here: skipping tests/compose.rs (PNP_SKIP_DOCKER_TESTS=1)" >&2
  export PNP_SKIP_DOCKER_TESTS=1
fi
# Physics tests run in release: debug rapier is ~150x slower (STACK.md).
# pnp-gym is the Python extension: built by maturin in the set-up and tested through Python
# (tests/pnp_gym.rs).
cargo test --release --workspace --exclude pnp-gym --all-targets "$@"
