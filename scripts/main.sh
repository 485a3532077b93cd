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
# The whole training pipeline (demos, AIRL pick and place, stage 2, evaluation) with the default
# run spec (assets/runs/small.toml) on an embedded single-host cluster: the discriminator, the
# learner and one actor as processes, iceoryx2 between them. Runs and logs go to runs/.
exec target/release/pnp train small --runs runs
