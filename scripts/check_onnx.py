"""Checks an ONNX policy written by `pnp export onnx` as another runtime's user would see it.

  python scripts/check_onnx.py policy.onnx samples.safetensors [--tol 1e-5]

1. `onnx.checker` with full shape inference.
2. onnxruntime (CPU) on the reference set `pnp export onnx --samples` wrote: observations from
   rollouts of the checkpoint, with pnp's own (libtorch) action for each; the whole set in one
   batch, then the first rows one at a time.
Prints one JSON line; exits non-zero when a check fails.
"""

import argparse
import json
import sys

import numpy as np
import onnx
import onnxruntime as ort
from safetensors.numpy import load_file


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("model")
    p.add_argument("samples")
    p.add_argument("--tol", type=float, default=1e-5)
    a = p.parse_args()

    model = onnx.load(a.model)
    onnx.checker.check_model(model, full_check=True)
    meta = {e.key: e.value for e in model.metadata_props}
    features = json.loads(meta["pnp.features"])

    s = load_file(a.samples)
    obs, want = s["obs"], s["action"]
    if obs.shape[1] != len(features):
        print(f"the samples have {obs.shape[1]} features, the model's metadata names {len(features)}", file=sys.stderr)
        return 1
    sess = ort.InferenceSession(a.model, providers=["CPUExecutionProvider"])
    batch = sess.run(["action"], {"obs": obs})[0]
    single = np.concatenate([sess.run(["action"], {"obs": obs[i : i + 1]})[0] for i in range(min(100, len(obs)))])
    err_batch = float(np.abs(batch - want).max())
    err_single = float(np.abs(single - want[: len(single)]).max())
    ok = err_batch <= a.tol and err_single <= a.tol
    print(
        json.dumps(
            {
                "checker": "passed",
                "onnx": onnx.__version__,
                "onnxruntime": ort.__version__,
                "ir_version": model.ir_version,
                "opset": [o.version for o in model.opset_import],
                "samples": int(len(obs)),
                "features": len(features),
                "max_abs_diff": err_batch,
                "max_abs_diff_one_at_a_time": err_single,
                "tolerance": a.tol,
                "action_mode": meta.get("pnp.action_mode"),
                "layout": meta.get("pnp.layout"),
                "ok": ok,
            }
        )
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
