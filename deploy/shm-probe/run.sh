#!/usr/bin/env bash
# iceoryx2 between containers, checked with pnp-transport itself (docs/deploy.md): builds the
# probe (once; CARGO_TARGET_DIR defaults to target-deploy/), then runs a learner and actors in
# separate containers of the image pnp:local under several sharing setups and prints a line per
# setup: what compose relies on must pass, the two half-shared setups must fail.
#
#   bash deploy/build-image.sh && bash deploy/shm-probe/run.sh
#
# About 2 minutes once built (the two failing setups wait for their 30-60 s timeouts).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
IMAGE="${PNP_IMAGE:-pnp:local}"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$ROOT/target-deploy}"
PROBE="$CARGO_TARGET_DIR/release/pnp-shm-probe"
P="pnp-shm-probe-$$"
log() { printf '[shm-probe] %s\n' "$*" >&2; }

if [ ! -x "$PROBE" ] || [ -n "$(find "$ROOT/deploy/shm-probe/src" "$ROOT/transport/src" "$ROOT/proto/src" -newer "$PROBE" -print -quit)" ]; then
  log "building the probe into $CARGO_TARGET_DIR"
  cargo build --release --manifest-path "$ROOT/deploy/shm-probe/Cargo.toml"
fi

cleanup() {
  docker rm -f "$P-a" "$P-b" "$P-c" >/dev/null 2>&1 || true
  docker volume rm -f "$P-shm" "$P-iox" >/dev/null 2>&1 || true
}
trap cleanup EXIT

volumes() {
  cleanup
  docker volume create --opt type=tmpfs --opt device=tmpfs --opt o=size=1g,uid=10001,gid=10001,mode=1777 "$P-shm" >/dev/null
  docker volume create --opt type=tmpfs --opt device=tmpfs --opt o=size=64m,uid=10001,gid=10001,mode=0700 "$P-iox" >/dev/null
}
probe() { # probe NAME DOCKER-OPTS... -- ARGS...
  local name="$1"; shift
  local opts=()
  while [ "$1" != "--" ]; do opts+=("$1"); shift; done; shift
  docker run -d --name "$name" --init "${opts[@]}" -v "$PROBE:/probe:ro" --entrypoint /probe "$IMAGE" "$@" >/dev/null
}
verdict() { # verdict EXPECT SETUP: EXPECT is pass or fail
  local rc=0 c
  for c in "$P-a" "$P-b" "$P-c"; do
    docker inspect "$c" >/dev/null 2>&1 || continue
    [ "$(docker wait "$c")" = 0 ] || rc=1
  done
  local got=pass; [ $rc = 0 ] || got=fail
  local ok=ok; [ "$got" = "$1" ] || { ok=UNEXPECTED; FAILED=1; }
  printf '%-10s %-4s (expected %s)  %s\n' "$ok" "$got" "$1" "$2"
  for c in "$P-a" "$P-b" "$P-c"; do
    docker inspect "$c" >/dev/null 2>&1 || continue
    docker logs "$c" 2>&1 | grep -v '^ \|^note:\|^$\|stack backtrace' | sed "s/^/    ${c#"$P-"}: /" | head -3 || true
  done
}
FAILED=0
SHARED=(-v "$P-shm:/dev/shm:nocopy" -v "$P-iox:/tmp/iceoryx2:nocopy")

volumes
probe "$P-a" "${SHARED[@]}" -- learner ns 40; sleep 1
probe "$P-b" "${SHARED[@]}" -- actor ns 20 3
probe "$P-c" "${SHARED[@]}" -- actor ns 20 4
verdict pass "tmpfs volumes on /dev/shm and /tmp/iceoryx2 (compose.yaml): 2 actors, 20 chunks each"

volumes
probe "$P-a" --ipc shareable -v "$P-iox:/tmp/iceoryx2" -- learner ns 40; sleep 1
probe "$P-b" --ipc "container:$P-a" -v "$P-iox:/tmp/iceoryx2" -- actor ns 20 3
probe "$P-c" --ipc "container:$P-a" -v "$P-iox:/tmp/iceoryx2" -- actor ns 20 4
verdict pass "joined IPC namespace (ipc: shareable / container:) + /tmp/iceoryx2 volume"

volumes
probe "$P-a" "${SHARED[@]}" -- learner-wait4 ns 20; sleep 1
probe "$P-b" "${SHARED[@]}" -- actor ns 100000000 3; sleep 3
docker kill "$P-b" >/dev/null; sleep 1
probe "$P-c" "${SHARED[@]}" -- actor ns 20 4
docker rm -f "$P-b" >/dev/null
verdict pass "an actor container killed mid-stream, a new actor in a third container"

volumes
probe "$P-a" "${SHARED[@]}" -- learner-wait4 ns 20; sleep 1
probe "$P-b" "${SHARED[@]}" -- actor ns 100000000 3; sleep 3
docker kill "$P-a" "$P-b" >/dev/null; docker rm -f "$P-a" "$P-b" >/dev/null
probe "$P-a" "${SHARED[@]}" -- learner-wait4 ns 20; sleep 1
probe "$P-c" "${SHARED[@]}" -- actor ns 20 4
verdict pass "learner and actor containers killed, a new learner and a new actor"

volumes
probe "$P-a" --ipc shareable -- learner ns 40; sleep 1
probe "$P-b" --ipc "container:$P-a" -- actor ns 20 3
verdict fail "shared /dev/shm only, no shared /tmp/iceoryx2"

volumes
probe "$P-a" -v "$P-iox:/tmp/iceoryx2" -- learner ns 40; sleep 1
probe "$P-b" -v "$P-iox:/tmp/iceoryx2" -- actor ns 20 3
verdict fail "shared /tmp/iceoryx2 only, each its own /dev/shm"

[ $FAILED = 0 ] && log "all as expected" || { log "some setups did not behave as expected"; exit 1; }
