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
# The main job with the default run spec (assets/runs/default.toml): demonstrations, the clone,
# a residual policy over the blind expert trained in stage 2 on worn pallets, and a 1000-episode
# evaluation against the expert, on an embedded single-host cluster (the discriminator, the
# learner and one actor as processes, iceoryx2 between them). Runs and logs go to runs/.
exec target/release/pnp train default --runs runs
