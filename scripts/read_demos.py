#!/usr/bin/env python3
"""Read a pnp demonstration file (format `pnp-demos`, version 1) and print a summary.

Needs numpy and safetensors only (the venv of scripts/setup.sh has both). Verifies both
checksums exactly as the Rust writer computes them (docs/dataset-format.md):

- `sha256`: SHA-256 of the tensor data section, every byte after the 8-byte length and the
  JSON header;
- `metadata_sha256`: SHA-256 over the other metadata entries in sorted key order, each key and
  each value preceded by its UTF-8 length as a little-endian u64.

Usage: read_demos.py FILE [--json]. Exit status 0 when the file is valid, 1 when it is refused
(the reason goes to stderr), 2 on bad usage.
"""

import hashlib
import json
import struct
import sys

try:
    import numpy as np
    from safetensors import safe_open
    from safetensors.numpy import load_file
except ImportError as e:  # pragma: no cover - reported, not skipped
    sys.exit(f"read_demos.py needs numpy and safetensors ({e}); "
             f"install them with `{sys.executable} -m pip install numpy safetensors`")

FORMAT = "pnp-demos"
VERSION = "1"
CHECKSUM_KEYS = ("sha256", "metadata_sha256")


class Refused(Exception):
    pass


def metadata_sha256(meta):
    h = hashlib.sha256()
    for key in sorted(k for k in meta if k not in CHECKSUM_KEYS):
        for s in (key.encode("utf-8"), meta[key].encode("utf-8")):
            h.update(struct.pack("<Q", len(s)))
            h.update(s)
    return h.hexdigest()


def layout_hash(features):
    """First 16 hex digits of SHA-256 over the feature names joined by newlines."""
    return hashlib.sha256("\n".join(features).encode("utf-8")).hexdigest()[:16]


def read_demos(path):
    """Returns (metadata dict, dict of numpy arrays) or raises Refused."""
    with open(path, "rb") as f:
        raw = f.read()
    if len(raw) < 8:
        raise Refused(f"{path} is truncated: {len(raw)} bytes")
    (n,) = struct.unpack("<Q", raw[:8])
    if 8 + n > len(raw):
        raise Refused(f"{path} is truncated: the header needs {8 + n} bytes, the file has {len(raw)}")
    header = json.loads(raw[8:8 + n])
    end = max((v["data_offsets"][1] for k, v in header.items() if k != "__metadata__"), default=0)
    if 8 + n + end != len(raw):
        raise Refused(f"{path} is truncated or has trailing bytes: the header declares {8 + n + end} "
                      f"bytes, the file has {len(raw)}")
    meta = header.get("__metadata__", {})
    if meta.get("format") != FORMAT:
        raise Refused(f"{path} is not a pnp demonstration file (format {meta.get('format')!r})")
    if meta.get("format_version") != VERSION:
        raise Refused(f"{path} has format version {meta.get('format_version')!r}, this reader knows {VERSION}")

    data_sha = hashlib.sha256(raw[8 + n:]).hexdigest()
    if data_sha != meta.get("sha256"):
        raise Refused(f"{path} is damaged: tensor data SHA-256 {data_sha}, recorded {meta.get('sha256')}")
    meta_sha = metadata_sha256(meta)
    if meta_sha != meta.get("metadata_sha256"):
        raise Refused(f"{path} is damaged: metadata SHA-256 {meta_sha}, recorded {meta.get('metadata_sha256')}")

    features = json.loads(meta["obs_features"])
    if layout_hash(features) != meta["obs_layout_hash"]:
        raise Refused(f"{path}: obs_features do not hash to obs_layout_hash {meta['obs_layout_hash']}")

    # The safetensors library itself, as any user would read it.
    arrays = load_file(path)
    with safe_open(path, framework="numpy") as f:
        if f.metadata() != meta:
            raise Refused(f"{path}: safetensors reports other metadata than the header holds")

    N = arrays["episode_seed"].shape[0]
    T = int(meta["horizon"])
    expected = {
        "obs": ((N, T + 1, len(features)), np.float32),
        "acts": ((N, T, int(meta["act_dim"])), np.float32),
        "rewards": ((N, T), np.float32),
        "dones": ((N, T), np.uint8),
        "stage": ((N, T + 1), np.uint8),
        "episode_seed": ((N,), np.uint64),
        "picked": ((N,), np.uint8),
        "placed": ((N,), np.uint8),
        "seated": ((N,), np.uint8),
    }
    for name, (shape, dtype) in expected.items():
        if name not in arrays:
            raise Refused(f"{path}: tensor {name!r} is missing")
        a = arrays[name]
        if a.shape != shape or a.dtype != dtype:
            raise Refused(f"{path}: tensor {name!r} is {a.dtype}{list(a.shape)}, expected {np.dtype(dtype)}{list(shape)}")
    return meta, arrays


def summary(path, meta, arrays):
    a = arrays
    return {
        "path": path,
        "format": meta["format"],
        "format_version": int(meta["format_version"]),
        "checksum_ok": True,
        "phase": meta["phase"],
        "scenario": meta["scenario"],
        "obs_layout_name": meta["obs_layout_name"],
        "obs_layout_hash": meta["obs_layout_hash"],
        "obs_features": json.loads(meta["obs_features"]),
        "seed": int(meta["seed"]),
        "created_by": meta["created_by"],
        "episodes": int(a["episode_seed"].shape[0]),
        "horizon": int(meta["horizon"]),
        "shapes": {k: list(v.shape) for k, v in sorted(a.items())},
        "dtypes": {k: str(v.dtype) for k, v in sorted(a.items())},
        "episode_seeds": [int(s) for s in a["episode_seed"]],
        "picked": int(a["picked"].sum()),
        "placed": int(a["placed"].sum()),
        "seated": int(a["seated"].sum()),
        "terminated": int(a["dones"].sum()),
        "mean_return": float(a["rewards"].sum(axis=1).mean()) if a["rewards"].size else 0.0,
        "obs_sum": float(a["obs"].astype(np.float64).sum()),
        "acts_sum": float(a["acts"].astype(np.float64).sum()),
    }


def main(argv):
    args = [a for a in argv[1:] if a != "--json"]
    if len(args) != 1:
        print(__doc__, file=sys.stderr)
        return 2
    path = args[0]
    try:
        meta, arrays = read_demos(path)
    except Refused as e:
        print(f"refused: {e}", file=sys.stderr)
        return 1
    s = summary(path, meta, arrays)
    if "--json" in argv:
        print(json.dumps(s))
        return 0
    print(f"{path}: {s['format']} v{s['format_version']}, checksums ok")
    print(f"  phase {s['phase']}, scenario {s['scenario']}, seed {s['seed']}, by {s['created_by']}")
    print(f"  layout {s['obs_layout_name']} ({s['obs_layout_hash']}): {', '.join(s['obs_features'])}")
    print(f"  {s['episodes']} episodes x {s['horizon']} steps")
    for name in ("obs", "acts", "rewards", "dones", "stage", "episode_seed", "picked", "placed", "seated"):
        print(f"    {name:13s} {s['dtypes'][name]:8s} {s['shapes'][name]}")
    n = max(s["episodes"], 1)
    print(f"  picked {s['picked']}/{s['episodes']} ({100 * s['picked'] / n:.1f}%), "
          f"placed {s['placed']} ({100 * s['placed'] / n:.1f}%), seated {s['seated']} ({100 * s['seated'] / n:.1f}%), "
          f"terminated {s['terminated']}, mean return {s['mean_return']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
