#!/usr/bin/env bash
# The main job of the README quick start: set up what is missing, build, and run the default
# pipeline. Extra arguments go to `pnp` in place of the default job.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
cargo build --release --bin pnp
if [ "$#" -gt 0 ]; then
  exec target/release/pnp "$@"
fi
# Until the training pipeline lands, the main job is the expert's evaluation in every scenario.
for scenario in smooth worn harsh; do
  target/release/pnp eval --policy expert --scenario "$scenario" --episodes 200 --seed 1
done
