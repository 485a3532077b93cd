"""Shared helpers of the parity scripts: tensor files written by the Rust side, and the
mapping between pnp's parameter names and the reference libraries' module names."""
import hashlib
import json
import re
import sys

import torch
from safetensors import safe_open
from safetensors.torch import save_file


def load(path):
    """Tensors and metadata of a safetensors file."""
    with safe_open(path, framework="pt") as f:
        meta = f.metadata() or {}
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    return tensors, meta


def save(path, tensors, meta=None):
    """Writes tensors with the `sha256` metadata entry that pnp's reader checks (names in
    sorted order, each name's bytes then the tensor's little-endian bytes)."""
    tensors = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    h = hashlib.sha256()
    for k in sorted(tensors):
        h.update(k.encode())
        h.update(tensors[k].numpy().tobytes())
    meta = dict(meta or {})
    meta["sha256"] = h.hexdigest()
    save_file(tensors, path, metadata=meta)


def sb3_name(ours):
    """pnp actor-critic name -> Stable-Baselines3 ActorCriticPolicy parameter name."""
    m = re.fullmatch(r"(pi|vf)\.latent\.(\d+)\.(weight|bias)", ours)
    if m:
        net = "policy_net" if m.group(1) == "pi" else "value_net"
        return f"mlp_extractor.{net}.{2 * int(m.group(2))}.{m.group(3)}"
    return {"pi.log_std": "log_std"}.get(ours, ours.replace("pi.action_net", "action_net").replace("vf.value_net", "value_net"))


def imitation_mlp_name(layer_idx, n_hidden, kind):
    return f"dense{layer_idx}.{kind}" if layer_idx < n_hidden else f"dense_final.{kind}"


def die(msg):
    print(msg, file=sys.stderr)
    sys.exit(2)


def meta_json(meta, key):
    return json.loads(meta[key])


def imitation_reward_name(ours, kind, reward_hidden, potential_hidden):
    """pnp reward-net name (`reward.g.1.weight`, `reward.h_norm.count`, ...) -> imitation's
    BasicShapedRewardNet / BasicRewardNet state-dict key."""
    m = re.fullmatch(r"reward\.(g|h)(_norm)?\.(\w+)\.?(\w+)?", ours)
    if not m:
        raise KeyError(ours)
    net, norm, a, b = m.groups()
    base = "mlp" if kind == "basic" else "_base.mlp"
    prefix = base if net == "g" else "potential._potential_net"
    if norm:
        return f"{prefix}.normalize_input.{a}"
    n_hidden = len(reward_hidden if net == "g" else potential_hidden)
    layer = int(a)
    return f"{prefix}.dense{layer}.{b}" if layer < n_hidden else f"{prefix}.dense_final.{b}"
