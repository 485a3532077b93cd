#!/usr/bin/env bash
# Builds the container image pnp:local from files on this machine only (no registry, no base
# image): stages a root filesystem with the release binary and every shared library `ldd` lists
# for it, then `docker build` of deploy/Dockerfile (FROM scratch + COPY) on that staged tree.
#
#   bash deploy/build-image.sh [--force] [--check]
#
#   --force   rebuild the image even if its stamp says it is up to date
#   --check   afterwards run `pnp --help` and a 2-episode expert eval in the image
#
# Environment: PNP_IMAGE (default pnp:local), PNP_BIN (default $CARGO_TARGET_DIR/release/pnp or
# target/release/pnp; built with `cargo build --release --bin pnp` when missing).
#
# Idempotent and quick when nothing changed: the image carries a label with a stamp made of the
# binary's sha256, the size and mtime of each library, and this script and the Dockerfile; when
# the image's label matches, nothing is staged or built. The staged tree (deploy/.build/) is
# reused: the library layer is restaged only when the library stamp changes, the binary only when
# its hash changes.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
IMAGE="${PNP_IMAGE:-pnp:local}"
BIN="${PNP_BIN:-${CARGO_TARGET_DIR:-$ROOT/target}/release/pnp}"
STAGE="$ROOT/deploy/.build"
PNP_UID=10001
FORCE=0
CHECK=0
for a in "$@"; do
  case "$a" in
    --force) FORCE=1 ;;
    --check) CHECK=1 ;;
    -h|--help) sed -n '2,18p' "$0"; exit 0 ;;
    *) echo "build-image.sh: unknown argument $a" >&2; exit 2 ;;
  esac
done

log() { printf '[build-image] %s\n' "$*" >&2; }

if [ ! -x "$BIN" ]; then
  log "no binary at $BIN: building it (cargo build --release --bin pnp)"
  (
    # shellcheck disable=SC1091
    source "$ROOT/scripts/setup.sh"
    set +eu +o pipefail
    cargo build --release --bin pnp
  )
  [ -x "$BIN" ] || { log "the build did not produce $BIN"; exit 1; }
fi

command -v docker >/dev/null || { log "docker is not installed"; exit 1; }

# A static busybox (Debian's busybox-static, 2 MB) gives the image `wget` for the HTTP health
# checks of the actors (GET /healthz on the metrics port) and a shell for debugging.
BUSYBOX="${PNP_BUSYBOX:-/bin/busybox}"
if [ ! -x "$BUSYBOX" ]; then
  log "installing busybox-static (Debian package) for the image's health probes"
  if [ "$(id -u)" = "0" ]; then SUDO=; else SUDO=sudo; fi
  $SUDO apt-get install -y -qq busybox-static >/dev/null 2>&1 \
    || { $SUDO apt-get update -qq >/dev/null && $SUDO apt-get install -y -qq busybox-static >/dev/null; }
fi
if ldd "$BUSYBOX" >/dev/null 2>&1; then
  log "$BUSYBOX is dynamically linked; the image needs a static one (busybox-static)"; exit 1
fi

# --- what goes in: the binary's libraries, resolved --------------------------------------------
# `ldd` output lines: "libfoo.so.1 => /path/libfoo.so.1 (0x...)" or "/lib64/ld-linux-x86-64.so.2 (0x...)".
LDD_OUT="$(ldd "$BIN")"
if grep -q "not found" <<<"$LDD_OUT"; then
  log "ldd cannot resolve every library of $BIN:"; grep "not found" <<<"$LDD_OUT" >&2; exit 1
fi
INTERP="$(readelf -l "$BIN" | sed -n 's/.*\[Requesting program interpreter: \(.*\)\]/\1/p')"
[ -n "$INTERP" ] || { log "no program interpreter in $BIN"; exit 1; }
# "SONAME<TAB>resolved path" for each library (the loader under its interpreter path).
LIBS="$(awk '$2 == "=>" && $3 ~ /^\// { print $1 "\t" $3 }' <<<"$LDD_OUT")"
LIB_STAMP="$(
  { printf 'interp\t%s\t' "$INTERP"; stat -L -c '%s %Y' "$INTERP"
    while IFS=$'\t' read -r so path; do printf '%s\t%s\t' "$so" "$path"; stat -L -c '%s %Y' "$path"; done <<<"$LIBS"
    stat -L -c '%s %Y' "$BUSYBOX"
    sha256sum "$ROOT/deploy/build-image.sh" "$ROOT/deploy/Dockerfile"
  } | sha256sum | cut -c1-16)"
BIN_HASH="$(sha256sum "$BIN" | cut -c1-64)"
STAMP="${LIB_STAMP}-${BIN_HASH:0:16}"

if [ "$FORCE" = 0 ] && [ "$(docker image inspect -f '{{index .Config.Labels "org.pnp.stamp"}}' "$IMAGE" 2>/dev/null || true)" = "$STAMP" ]; then
  log "$IMAGE is up to date (stamp $STAMP)"
else
  mkdir -p "$STAGE"
  # --- base layer: libraries, loader, /etc, /tmp -------------------------------------------------
  if [ "$(cat "$STAGE/base.stamp" 2>/dev/null || true)" != "$LIB_STAMP" ]; then
    log "staging the libraries ($(wc -l <<<"$LIBS") from ldd, plus the loader $INTERP)"
    rm -rf "$STAGE/base" "$STAGE/writable" "$STAGE/base.stamp"
    B="$STAGE/base"
    # no /dev or /run/secrets: Docker makes them (an image directory under a named volume's
    # mount point would hand its owner and mode to the volume: root 0755 on /dev/shm)
    mkdir -p "$B/opt/pnp/lib" "$B/etc" "$B/tmp" "$B/usr/local/bin"
    chmod 1777 "$B/tmp"
    put() { # put SRC DEST: hard link when possible (same file system, no copy), else copy
      mkdir -p "$(dirname "$2")"
      ln -f "$(readlink -f "$1")" "$2" 2>/dev/null || cp -L --preserve=mode "$1" "$2"
    }
    put "$INTERP" "$B$INTERP"
    put "$BUSYBOX" "$B/usr/local/bin/busybox"
    while IFS=$'\t' read -r so path; do
      case "$path" in
        # the system's libraries (glibc, libstdc++, libgcc_s) keep their Debian path
        /lib/*|/usr/lib/*|/lib64/*) put "$path" "$B$(dirname "$path")/$so" ;;
        # torch's (libtorch_cpu, libc10, libgomp) and the CUDA runtime it links (libcudart,
        # libcupti) go to one directory on LD_LIBRARY_PATH
        *) put "$path" "$B/opt/pnp/lib/$so" ;;
      esac
    done <<<"$LIBS"
    cat >"$B/etc/passwd" <<EOF
root:x:0:0:root:/root:/sbin/nologin
pnp:x:$PNP_UID:$PNP_UID:pnp:/var/lib/pnp:/sbin/nologin
nobody:x:65534:65534:nobody:/nonexistent:/sbin/nologin
EOF
    cat >"$B/etc/group" <<EOF
root:x:0:
pnp:x:$PNP_UID:
nogroup:x:65534:
EOF
    # glibc >= 2.34 has the files and dns NSS back ends built in; say which to use.
    printf 'passwd: files\ngroup: files\nhosts: files dns\n' >"$B/etc/nsswitch.conf"
    # directories pnp writes to (copied with --chown=pnp by the Dockerfile); named volumes
    # mounted on them start with this ownership
    W="$STAGE/writable"
    mkdir -p "$W/var-lib-pnp/runs" "$W/var-lib-pnp/disc" "$W/tmp-iceoryx2"
    chmod 0755 "$W/var-lib-pnp" "$W/var-lib-pnp/runs" "$W/var-lib-pnp/disc"
    chmod 0700 "$W/tmp-iceoryx2"   # as iceoryx2 makes it itself
    echo "$LIB_STAMP" >"$STAGE/base.stamp"
  else
    log "reusing the staged libraries (stamp $LIB_STAMP)"
  fi
  # --- app layer: the binary -----------------------------------------------------------------
  if [ "$(cat "$STAGE/app.stamp" 2>/dev/null || true)" != "$BIN_HASH" ]; then
    log "staging the binary $BIN"
    rm -rf "$STAGE/app" "$STAGE/app.stamp"
    mkdir -p "$STAGE/app/usr/local/bin"
    if command -v strip >/dev/null; then
      # the release profile keeps line tables (debug = "line-tables-only", ~130 MB): drop them
      # in the image; symbol names stay, so backtraces still name functions
      strip --strip-debug -o "$STAGE/app/usr/local/bin/pnp" "$BIN"
    else
      cp "$BIN" "$STAGE/app/usr/local/bin/pnp"
    fi
    chmod 0755 "$STAGE/app/usr/local/bin/pnp"
    echo "$BIN_HASH" >"$STAGE/app.stamp"
  fi
  log "docker build -t $IMAGE (context $(du -shL "$STAGE" | cut -f1))"
  # the classic builder (no buildx on this machine) reads the Dockerfile from outside the context
  OLD_ID="$(docker image inspect -f '{{.Id}}' "$IMAGE" 2>/dev/null || true)"
  # (its deprecation notice is kept out of the log unless the build fails)
  if ! out="$(DOCKER_BUILDKIT=0 docker build --quiet -t "$IMAGE" \
      --label "org.pnp.stamp=$STAMP" --label "org.pnp.binary-sha256=$BIN_HASH" \
      -f "$ROOT/deploy/Dockerfile" "$STAGE" 2>&1)"; then
    printf '%s\n' "$out" >&2; log "docker build failed"; exit 1
  fi
  # the image this one replaces, if nothing else names it now: remove it (it is 480 MB)
  if [ -n "$OLD_ID" ] && [ "$OLD_ID" != "$(docker image inspect -f '{{.Id}}' "$IMAGE")" ] \
     && [ "$(docker image inspect -f '{{len .RepoTags}}' "$OLD_ID" 2>/dev/null || echo 1)" = 0 ]; then
    docker image rm "$OLD_ID" >/dev/null 2>&1 || true
  fi
  log "built $IMAGE: $(docker image inspect -f '{{.Size}}' "$IMAGE" | awk '{ printf "%.0f MB", $1 / 1e6 }')"
fi

if [ "$CHECK" = 1 ]; then
  log "check: pnp --help"
  docker run --rm "$IMAGE" --help >/dev/null
  log "check: pnp eval --policy expert --scenario smooth --episodes 2 --seed 1 --json"
  docker run --rm "$IMAGE" eval --policy expert --scenario smooth --episodes 2 --seed 1 --json
fi
