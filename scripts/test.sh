#!/usr/bin/env bash
# The test command of the README quick start: set up what is missing, then run the whole suite.
set -euo pipefail
cd "$(dirname "$0")/.."
PNP_SETUP_PYTHON_TESTS=1 source scripts/setup.sh
# Physics tests run in release: debug rapier is ~150x slower (STACK.md).
cargo test --release --workspace --all-targets "$@"
