#!/usr/bin/env bash
# One-time set-up shared by the quick-start scripts; safe to run again (every step is skipped when
# already done). Source it: it exports the variables the build and the binaries need.
#
# - a Python virtual environment outside the checkout (so a fresh clone reuses it), holding the
#   pinned torch wheel that provides libtorch for tch, plus the reference libraries the parity
#   tests compare against;
# - LIBTORCH_USE_PYTORCH=1 and the loader path to torch's libraries.
set -euo pipefail

PNP_HOME="${PNP_HOME:-$HOME/.cache/pnp}"
PNP_VENV="${PNP_VENV:-$PNP_HOME/venv}"
TORCH_VERSION="2.15.0"          # the libtorch version tch 0.27 expects
PY_TEST_REQS=(
  "stable-baselines3==2.7.*" "gymnasium" "numpy" "safetensors" "tensorboard" "scipy"
  "tqdm" "rich" "scikit-learn" "onnx==1.24.*" "onnxruntime==1.32.*"
)
IMITATION_VERSION="1.0.1"       # pins an old stable-baselines3, so installed with --no-deps

log() { printf '[setup] %s\n' "$*" >&2; }

mkdir -p "$PNP_HOME"
if [ ! -x "$PNP_VENV/bin/python" ]; then
  log "creating virtual environment $PNP_VENV"
  # A Python without its venv module (Debian's python3 without python3-venv) gets virtualenv
  # from pip instead.
  if ! python3 -m venv "$PNP_VENV" 2>/dev/null; then
    rm -rf "$PNP_VENV"
    python3 -m pip install --quiet --user --disable-pip-version-check virtualenv
    python3 -m virtualenv --quiet "$PNP_VENV"
  fi
fi
PY="$PNP_VENV/bin/python"

if ! "$PY" -c "import torch, sys; sys.exit(0 if torch.__version__.split('+')[0] == '$TORCH_VERSION' else 1)" 2>/dev/null; then
  log "installing torch==$TORCH_VERSION (about 5 GB, once)"
  "$PY" -m pip install --quiet --disable-pip-version-check "torch==$TORCH_VERSION"
fi

if [ "${PNP_SETUP_PYTHON_TESTS:-0}" = "1" ]; then
  if ! "$PY" -c "import stable_baselines3, imitation, safetensors, tensorboard, gymnasium, onnx, onnxruntime" 2>/dev/null; then
    log "installing the reference libraries for the parity tests"
    "$PY" -m pip install --quiet --disable-pip-version-check "${PY_TEST_REQS[@]}"
    "$PY" -m pip install --quiet --disable-pip-version-check --no-deps "imitation==$IMITATION_VERSION"
  fi
fi

TORCH_LIB="$("$PY" -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))')"
export PNP_VENV PNP_PYTHON="$PY"
export LIBTORCH_USE_PYTORCH=1
export PATH="$PNP_VENV/bin:$PATH"
export LD_LIBRARY_PATH="$TORCH_LIB${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
