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
# PyPI's torch is one CUDA build for every machine. By default it goes in CPU-lean: the wheel,
# then those of its requirements that it loads to import (`import torch`, which tch's build runs,
# loads libtorch_cuda.so, and that links cuBLAS, cuDNN, cuFFT, cuSPARSE, NCCL, NVSHMEM, ... even
# where there is no GPU), less these, which only GPU code loads: 1.3 GB less (docs/setup.md).
# PNP_SETUP_GPU=1 installs the whole set, or completes a CPU-lean venv.
TORCH_GPU_ONLY=(triton cuda-bindings nvidia-cusolver nvidia-nvtx)
PY_TEST_REQS=(
  "stable-baselines3==2.7.*" "gymnasium" "numpy" "safetensors" "tensorboard" "scipy"
  "tqdm" "rich" "scikit-learn" "onnx==1.24.*" "onnxruntime==1.32.*" "pytest"
  "minari[hdf5]==0.5.4" "datasets==5.*" "jsonpickle==4.*"
)
# What the Python tests import: a venv that lacks one gets the packages above.
PY_TEST_MODULES=(stable_baselines3 imitation safetensors tensorboard gymnasium onnx onnxruntime pytest minari h5py datasets jsonpickle)
# scripts/render_glb_frame.py (tests/render_glb.rs) draws a frame of a 3-D replay.
PY_TEST_REQS+=("matplotlib" "trimesh")
PY_TEST_MODULES+=(matplotlib trimesh)
# scripts/bench_mujoco.py steps a MuJoCo model of the cell beside pnp's (docs/workcell.md).
PY_TEST_REQS+=("mujoco==4.2.0")
PY_TEST_MODULES+=(mujoco)
MATURIN_VERSION="1.16.*"        # builds pnp_gym (gym/), the workcell as a Python package
IMITATION_VERSION="1.0.1"       # pins an old stable-baselines3, so installed with --no-deps

log() { printf '[setup] %s\n' "$*" >&2; }
PNP_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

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

torch_set="$([ "${PNP_SETUP_GPU:-0}" = "1" ] && echo gpu || echo lean)"
if ! "$PY" -c "import torch, sys; sys.exit(0 if torch.__version__.split('+')[0] == '$TORCH_VERSION' else 1)" 2>/dev/null; then
  if [ "$torch_set" = "gpu" ]; then
    log "installing torch==$TORCH_VERSION with all its CUDA packages (PNP_SETUP_GPU=1; 5.3 GB, once)"
    "$PY" -m pip install --quiet --disable-pip-version-check "torch==$TORCH_VERSION"
  else
    log "installing torch==$TORCH_VERSION, CPU-lean (4.1 GB, once; PNP_SETUP_GPU=1 for the GPU set)"
    "$PY" -m pip install --quiet --disable-pip-version-check --no-deps "torch==$TORCH_VERSION"
    # The installed torch's metadata then names only what it loads (TORCH_GPU_ONLY out, also as
    # extras of cuda-toolkit[...]), so that this pip and the later ones (stable-baselines3
    # requires torch) install the rest of its requirements and no more.
    "$PY" - "${TORCH_GPU_ONLY[@]}" <<'PYEOF'
import base64, hashlib, importlib.metadata as md, re, sys
gpu_only = {name.lower() for name in sys.argv[1:]}
dist = md.distribution("torch")
meta, record = (next(f for f in dist.files if f.name == n and f.parent.name.endswith(".dist-info")).locate()
                for n in ("METADATA", "RECORD"))
head, sep, body = meta.read_text(encoding="utf-8").partition("\n\n")
lines = []
for line in head.split("\n"):
    if line.startswith("Requires-Dist:"):
        req = line.split(":", 1)[1].strip()
        if re.match(r"[A-Za-z0-9._-]+", req).group(0).lower().replace("_", "-") in gpu_only:
            continue
        line = "Requires-Dist: " + re.sub(r"\[([^]]*)\]", lambda m: "[" + ",".join(
            e for e in m.group(1).split(",") if "nvidia-" + e.strip() not in gpu_only) + "]", req, count=1)
    lines.append(line)
data = ("\n".join(lines) + sep + body).encode("utf-8")
meta.write_bytes(data)
digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
rows = [f"{r.split(',')[0]},sha256={digest},{len(data)}" if r.split(",")[0].endswith(".dist-info/METADATA") else r
        for r in record.read_text(encoding="utf-8").splitlines()]
record.write_text("\n".join(rows) + "\n", encoding="utf-8")
PYEOF
    "$PY" -m pip install --quiet --disable-pip-version-check "torch==$TORCH_VERSION"
    if ! "$PY" -c "import torch" 2>/dev/null; then
      log "the CPU-lean torch does not import here: installing all its CUDA packages"
      torch_set=gpu
    fi
  fi
fi
if [ "$torch_set" = "gpu" ] && ! "$PY" -c "import importlib.metadata as md, sys; [md.version(d) for d in sys.argv[1:]]" "${TORCH_GPU_ONLY[@]}" 2>/dev/null; then
  log "adding torch's GPU-only packages to the CPU-lean venv (PNP_SETUP_GPU=1; 1.3 GB, once)"
  # Reinstalled first for its own metadata, which names them all.
  "$PY" -m pip install --quiet --disable-pip-version-check --force-reinstall --no-deps "torch==$TORCH_VERSION"
  "$PY" -m pip install --quiet --disable-pip-version-check "torch==$TORCH_VERSION"
fi

if [ "${PNP_SETUP_PYTHON_TESTS:-0}" = "1" ]; then
  if ! "$PY" -c "import $(IFS=,; echo "${PY_TEST_MODULES[*]}")" 2>/dev/null; then
    log "installing the reference libraries for the parity tests"
    "$PY" -m pip install --quiet --disable-pip-version-check "${PY_TEST_REQS[@]}"
    "$PY" -m pip install --quiet --disable-pip-version-check --no-deps "imitation==$IMITATION_VERSION"
  fi
fi

# pnp_gym, the workcell as a Python package (PNP_SETUP_GYM=1, and for the tests): built with
# maturin from this checkout and installed into the virtual environment; rebuilt when the
# sources it is made of change.
if [ "${PNP_SETUP_GYM:-0}" = "1" ] || [ "${PNP_SETUP_PYTHON_TESTS:-0}" = "1" ]; then
  if ! "$PY" -c "import maturin, gymnasium" 2>/dev/null; then
    log "installing maturin and gymnasium"
    "$PY" -m pip install --quiet --disable-pip-version-check "maturin==$MATURIN_VERSION" gymnasium numpy
  fi
  gym_stamp="$(cd "$PNP_ROOT" && find gym/src gym/python gym/Cargo.toml gym/pyproject.toml workcell common assets Cargo.toml Cargo.lock \
    -type f ! -name '*.pyc' -print0 | sort -z | xargs -0 sha256sum | sha256sum | cut -d' ' -f1)"
  if [ "$(cat "$PNP_VENV/.pnp_gym.stamp" 2>/dev/null)" != "$gym_stamp" ] || ! "$PY" -c "import pnp_gym" 2>/dev/null; then
    log "building pnp_gym (maturin, release)"
    rm -rf "$PNP_HOME/wheels"
    (cd "$PNP_ROOT/gym" && "$PNP_VENV/bin/maturin" build --release --quiet --interpreter "$PY" --out "$PNP_HOME/wheels" >&2)
    "$PY" -m pip install --quiet --disable-pip-version-check --force-reinstall --no-deps "$PNP_HOME"/wheels/pnp_gym-*.whl
    echo "$gym_stamp" > "$PNP_VENV/.pnp_gym.stamp"
  fi
fi

TORCH_LIB="$("$PY" -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))')"
export PNP_VENV PNP_PYTHON="$PY"
export LIBTORCH_USE_PYTORCH=1
export PATH="$PNP_VENV/bin:$PATH"
export LD_LIBRARY_PATH="$TORCH_LIB${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
