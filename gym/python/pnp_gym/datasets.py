"""`pnp demos` files (format `pnp-demos`, docs/dataset-format.md) as the datasets users load:
a local Minari dataset, or imitation's `TrajectoryWithRew` list, and back.

    from pnp_gym import datasets
    demos = datasets.read_demos("pick.safetensors")            # checksums verified
    ds = datasets.to_minari("pick.safetensors", "pnp/worn-pick-v0")
    trajs = datasets.to_imitation("pick.safetensors")         # imitation's BC, AIRL, GAIL take it
    back = datasets.from_minari("pnp/worn-pick-v0")            # a Demos again
    assert back.to_bytes() == open("pick.safetensors", "rb").read()

Reading needs numpy and safetensors only; `to_minari`/`from_minari` need `minari` (with h5py,
`pip install "minari[hdf5]"`), `to_imitation` needs `imitation`, `save_imitation` also HF `datasets`.
The reader verifies both checksums and refuses what the Rust reader refuses (`DemosError`,
naming the file and the reason), like scripts/read_demos.py.

What goes where (the same in both directions, so a round trip gives the file's bytes again):

- Minari: episode `i` has `observations` obs[i] (T+1 rows), `actions`, `rewards`,
  `terminations` = dones[i] (terminated only) and `truncations` 1 at the last step of every
  episode that did not terminate (the fixed horizon cut it), `infos` `stage` (T+1, the stage of
  each observation) and `picked`/`placed`/`seated` (the episode's outcome, the same on each of
  the T+1 rows), the episode's `seed` (and `options={"start": "holding"}` for place episodes) in
  its episode metadata. The env spec is `pnp/PalletPnP-<scenario>-v0` with the file's layout and
  `episode_mode="fixed_horizon"`, `max_episode_steps` = T; the file's metadata is kept whole
  under the dataset metadata key `pnp_demos`.
- imitation: one `TrajectoryWithRew` per episode, `obs` (T+1), `acts`, `rews`, `terminal` =
  terminated (a horizon cut is not terminal), `infos[t]` = `{"stage", "next_stage"}` of step t,
  the last one also `episode_seed`, `picked`, `placed`, `seated` and `truncated`.

Command line: `python -m pnp_gym.datasets info|minari|imitation|from-minari ...` (`--help`).
"""

import argparse
import dataclasses
import hashlib
import json
import os
import struct
import sys
import tempfile

import numpy as np

FORMAT = "pnp-demos"
VERSION = "1"
CHECKSUM_KEYS = ("sha256", "metadata_sha256")
#: The tensors of a version-1 file: dtype and shape (N episodes, T steps, D features, A values).
TENSORS = {
    "obs": (np.float32, "N,T+1,D"),
    "acts": (np.float32, "N,T,A"),
    "rewards": (np.float32, "N,T"),
    "dones": (np.uint8, "N,T"),
    "stage": (np.uint8, "N,T+1"),
    "episode_seed": (np.uint64, "N"),
    "picked": (np.uint8, "N"),
    "placed": (np.uint8, "N"),
    "seated": (np.uint8, "N"),
}
_ST_DTYPE = {np.dtype(np.float32): "F32", np.dtype(np.uint8): "U8", np.dtype(np.uint64): "U64"}
# The writer's order in the data section: decreasing alignment, then by name (pnp_common::dataset).
_DATA_ORDER = ("episode_seed", "acts", "obs", "rewards", "dones", "picked", "placed", "seated", "stage")
#: The Minari dataset metadata key that keeps the file's own metadata.
MINARI_META_KEY = "pnp_demos"
#: The file next to an imitation dataset (`save_imitation`) that keeps the file's metadata.
IMITATION_META_FILE = "pnp_demos.json"


class DemosError(ValueError):
    """A file, dataset or set of trajectories that is not a valid pnp demonstration set."""


def metadata_sha256(meta):
    """SHA-256 over the metadata entries but the two checksums, in sorted key order, each key
    and value preceded by its UTF-8 length as a little-endian u64 (docs/dataset-format.md)."""
    h = hashlib.sha256()
    for key in sorted((k for k in meta if k not in CHECKSUM_KEYS), key=lambda k: k.encode("utf-8")):
        for s in (key.encode("utf-8"), meta[key].encode("utf-8")):
            h.update(struct.pack("<Q", len(s)))
            h.update(s)
    return h.hexdigest()


def layout_hash(features):
    """First 16 hex digits of SHA-256 over the feature names joined by newlines."""
    return hashlib.sha256("\n".join(features).encode("utf-8")).hexdigest()[:16]


@dataclasses.dataclass(frozen=True)
class Demos:
    """One demonstration file's content: `meta` (string to string, as in the file) and `arrays`
    (numpy, the dtypes and shapes of `TENSORS`)."""

    meta: dict
    arrays: dict
    source: str = "<memory>"

    def __post_init__(self):
        _check(self.meta, self.arrays, self.source)

    @property
    def phase(self):
        return self.meta["phase"]

    @property
    def scenario(self):
        return self.meta["scenario"]

    @property
    def horizon(self):
        return int(self.meta["horizon"])

    @property
    def act_dim(self):
        return int(self.meta["act_dim"])

    @property
    def features(self):
        return tuple(json.loads(self.meta["obs_features"]))

    def __len__(self):
        return int(self.arrays["episode_seed"].shape[0])

    def observation_space(self):
        from gymnasium import spaces

        return spaces.Box(-np.inf, np.inf, (len(self.features),), np.float32)

    def action_space(self):
        from gymnasium import spaces

        return spaces.Box(-1.0, 1.0, (self.act_dim,), np.float32)

    def env_spec(self):
        """The gymnasium `EnvSpec` of the environment the episodes are from (`pnp_gym`'s, with the
        file's layout, fixed horizon), or None for a scenario that is not a registered preset."""
        import gymnasium as gym

        import pnp_gym

        if self.scenario not in pnp_gym.SCENARIOS:
            return None
        spec = gym.spec(f"pnp/PalletPnP-{self.scenario}-v0")
        kwargs = dict(spec.kwargs, layout=self.meta["obs_layout_name"], episode_mode="fixed_horizon")
        return dataclasses.replace(spec, kwargs=kwargs, max_episode_steps=self.horizon)

    def reset_options(self):
        """The `reset` options that start this phase's episodes (place episodes start holding)."""
        return {"start": "holding"} if self.phase == "place" else None

    def to_bytes(self):
        """The file's bytes, exactly as `pnp demos` writes them: checksums recomputed, header
        with sorted keys and no whitespace padded with spaces to a multiple of 8 bytes."""
        data, infos, start = bytearray(), {}, 0
        for name in _DATA_ORDER:
            a = np.ascontiguousarray(self.arrays[name])
            raw = a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes()
            data += raw
            infos[name] = {"dtype": _ST_DTYPE[a.dtype], "shape": list(a.shape), "data_offsets": [start, start + len(raw)]}
            start += len(raw)
        meta = {k: v for k, v in self.meta.items() if k not in CHECKSUM_KEYS}
        meta["sha256"] = hashlib.sha256(data).hexdigest()
        meta["metadata_sha256"] = metadata_sha256(meta)
        header = {"__metadata__": meta, **infos}
        # serde_json's compact form: no whitespace, non-ASCII as UTF-8, every object's keys
        # sorted (its maps are BTreeMaps; code-point order is UTF-8 byte order).
        head = json.dumps(header, separators=(",", ":"), ensure_ascii=False, sort_keys=True).encode("utf-8")
        head += b" " * (-len(head) % 8)
        return struct.pack("<Q", len(head)) + head + bytes(data)

    def write(self, path):
        """Writes the file atomically (a temporary file in the target's folder, renamed over it)."""
        path = os.fspath(path)
        folder = os.path.dirname(os.path.abspath(path))
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(self.to_bytes())
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise


def _check(meta, arrays, where):
    """What the Rust reader checks besides the checksums: metadata, shapes, dtypes, values."""
    if not isinstance(meta, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in meta.items()):
        raise DemosError(f"{where}: the metadata must map strings to strings")
    if meta.get("format") != FORMAT:
        raise DemosError(f"{where} is not a pnp demonstration set (format {meta.get('format')!r}, expected {FORMAT!r})")
    if meta.get("format_version") != VERSION:
        raise DemosError(f"{where} has format version {meta.get('format_version')!r}; this reader knows {VERSION}")
    for key in ("phase", "scenario", "obs_layout_name", "obs_features", "obs_layout_hash", "act_dim", "horizon", "seed"):
        if key not in meta:
            raise DemosError(f"{where}: metadata entry {key!r} is missing")
    if meta["phase"] not in ("pick", "place"):
        raise DemosError(f"{where}: phase {meta['phase']!r} is neither 'pick' nor 'place'")
    try:
        features = json.loads(meta["obs_features"])
        t, act_dim = int(meta["horizon"]), int(meta["act_dim"])
    except ValueError as e:
        raise DemosError(f"{where}: unparsable metadata ({e})") from None
    if not isinstance(features, list) or not all(isinstance(f, str) for f in features):
        raise DemosError(f"{where}: obs_features is not a list of names")
    if layout_hash(features) != meta["obs_layout_hash"]:
        raise DemosError(f"{where}: obs_features do not hash to obs_layout_hash {meta['obs_layout_hash']}")
    if t <= 0 or act_dim <= 0:
        raise DemosError(f"{where}: horizon {t} and act_dim {act_dim} must be positive")
    extra = sorted(set(arrays) - set(TENSORS))
    if extra:
        raise DemosError(f"{where}: tensors this reader does not know: {extra}")
    for name in TENSORS:
        if name not in arrays:
            raise DemosError(f"{where}: tensor {name!r} is missing")
    n = int(np.shape(arrays["episode_seed"])[0]) if np.ndim(arrays["episode_seed"]) == 1 else -1
    dims = {"N": n, "T": t, "T+1": t + 1, "D": len(features), "A": act_dim}
    for name, (dtype, shape) in TENSORS.items():
        a = arrays[name]
        want = tuple(dims[s] for s in shape.split(","))
        if not isinstance(a, np.ndarray) or a.dtype != dtype or a.shape != want:
            got = f"{a.dtype}{list(a.shape)}" if isinstance(a, np.ndarray) else type(a).__name__
            raise DemosError(f"{where}: tensor {name!r} is {got}, expected {np.dtype(dtype)}{list(want)}")
    for name in ("obs", "acts", "rewards"):
        if not np.isfinite(arrays[name]).all():
            raise DemosError(f"{where}: tensor {name!r} holds a non-finite number")
    for name in ("dones", "picked", "placed", "seated"):
        if (arrays[name] > 1).any():
            raise DemosError(f"{where}: tensor {name!r} holds a flag other than 0 or 1")
    if t > 1 and arrays["dones"][:, :-1].any():
        raise DemosError(f"{where}: tensor 'dones' has a done before the last step")
    if (arrays["stage"] > 2).any():
        raise DemosError(f"{where}: tensor 'stage' holds a stage flag above 2")


def _empty(name, meta):
    """The tensor `name` of a set of no episodes."""
    t, d, a = int(meta["horizon"]), len(json.loads(meta["obs_features"])), int(meta["act_dim"])
    dims = {"N": 0, "T": t, "T+1": t + 1, "D": d, "A": a}
    dtype, shape = TENSORS[name]
    return np.zeros(tuple(dims[s] for s in shape.split(",")), dtype)


def read_demos(path):
    """Reads and verifies a `pnp-demos` file: returns a `Demos`, or raises `DemosError` naming
    the file when it is truncated, not safetensors, another format or version, damaged (a
    checksum differs) or inconsistent (docs/dataset-format.md, "What a reader refuses")."""
    from safetensors import SafetensorError
    from safetensors.numpy import load

    path = os.fspath(path)
    with open(path, "rb") as f:
        raw = f.read()
    if len(raw) < 8:
        raise DemosError(f"{path} is truncated: {len(raw)} bytes")
    (n,) = struct.unpack("<Q", raw[:8])
    if 8 + n > len(raw):
        raise DemosError(f"{path} is truncated: the header needs {8 + n} bytes, the file has {len(raw)}")
    try:
        header = json.loads(raw[8:8 + n])
        end = max((v["data_offsets"][1] for k, v in header.items() if k != "__metadata__"), default=0)
    except (ValueError, TypeError, KeyError, IndexError, AttributeError) as e:
        raise DemosError(f"{path} is not a safetensors file (its header: {e})") from None
    if 8 + n + end != len(raw):
        raise DemosError(f"{path} is truncated or has trailing bytes: the header declares {8 + n + end} bytes, the file has {len(raw)}")
    meta = header.get("__metadata__") or {}
    # Format and version before the checksums, as the Rust reader does.
    if meta.get("format") != FORMAT:
        raise DemosError(f"{path} is not a pnp demonstration file (format {meta.get('format')!r}, expected {FORMAT!r})")
    if meta.get("format_version") != VERSION:
        raise DemosError(f"{path} has format version {meta.get('format_version')!r}; this reader knows {VERSION}")
    data_sha = hashlib.sha256(raw[8 + n:]).hexdigest()
    if data_sha != meta.get("sha256"):
        raise DemosError(f"{path} is damaged: tensor data SHA-256 {data_sha}, recorded {meta.get('sha256')}")
    meta_sha = metadata_sha256(meta)
    if meta_sha != meta.get("metadata_sha256"):
        raise DemosError(f"{path} is damaged: metadata SHA-256 {meta_sha}, recorded {meta.get('metadata_sha256')}")
    try:
        arrays = load(raw)  # the safetensors library itself, as any user reads it
    except SafetensorError as e:
        raise DemosError(f"{path} is not a valid safetensors file: {e}") from None
    return Demos(dict(meta), arrays, path)


def _as_demos(src):
    return src if isinstance(src, Demos) else read_demos(src)


# ---------------------------------------------------------------------------------------- Minari


def _minari_root(root):
    """A context in which minari stores and finds datasets under `root` (MINARI_DATASETS_PATH)."""
    import contextlib

    @contextlib.contextmanager
    def ctx():
        if root is None:
            yield
            return
        old = os.environ.get("MINARI_DATASETS_PATH")
        os.environ["MINARI_DATASETS_PATH"] = os.fspath(root)
        try:
            yield
        finally:
            if old is None:
                del os.environ["MINARI_DATASETS_PATH"]
            else:
                os.environ["MINARI_DATASETS_PATH"] = old

    return ctx()


def minari_buffers(src):
    """The episodes of a demonstration file as minari `EpisodeBuffer`s."""
    from minari.data_collector import EpisodeBuffer

    d = _as_demos(src)
    a, t = d.arrays, d.horizon
    buffers = []
    for i in range(len(d)):
        terminated = a["dones"][i].astype(bool)
        truncated = np.zeros(t, dtype=bool)
        truncated[-1] = not terminated[-1]  # the fixed horizon cut it
        # Lists of numpy scalars, not arrays: minari's arrow storage cannot read back a 1-D
        # array info (0.5.4 writes its row shape as ""); both storages keep the dtype.
        infos = {
            "stage": list(a["stage"][i]),
            # The episode's outcome on every row (the environment reports it on the last step).
            "picked": [np.bool_(a["picked"][i])] * (t + 1),
            "placed": [np.bool_(a["placed"][i])] * (t + 1),
            "seated": [np.bool_(a["seated"][i])] * (t + 1),
        }
        buffers.append(
            EpisodeBuffer(
                id=i,
                seed=int(a["episode_seed"][i]),
                options=d.reset_options(),
                observations=a["obs"][i].copy(),
                actions=a["acts"][i].copy(),
                rewards=a["rewards"][i].copy(),
                terminations=terminated,
                truncations=truncated,
                infos=infos,
            )
        )
    return buffers


def to_minari(src, dataset_id, *, root=None, author=None, author_email=None, code_permalink=None, description=None, algorithm_name=None, data_format="hdf5"):
    """Creates the local Minari dataset `dataset_id` (e.g. ``pnp/worn-pick-v0``) from a
    demonstration file (or `Demos`), under `root` or minari's own (``MINARI_DATASETS_PATH``,
    else ``~/.minari/datasets``). Returns the `minari.MinariDataset`."""
    import minari

    d = _as_demos(src)
    spec = d.env_spec()
    if description is None:
        description = (
            f"pnp expert demonstrations, {d.phase} phase, scenario {d.scenario}, layout {d.meta['obs_layout_name']}: "
            f"{len(d)} episodes of {d.horizon} steps (master seed {d.meta['seed']}, {d.meta.get('created_by', '?')}); "
            f"converted from a pnp-demos file by pnp_gym.datasets"
        )
    with _minari_root(root):
        ds = minari.create_dataset_from_buffers(
            dataset_id,
            minari_buffers(d),
            env=spec,
            observation_space=d.observation_space(),
            action_space=d.action_space(),
            algorithm_name=algorithm_name or f"pnp rule-based expert ({d.meta.get('created_by', 'pnp demos')})",
            author=author,
            author_email=author_email,
            code_permalink=code_permalink,
            description=description,
            data_format=data_format,
            jpeg_encoding=False,
        )
        ds.storage.update_metadata({MINARI_META_KEY: dict(d.meta)})
    return ds


def from_minari(dataset, *, root=None):
    """The `Demos` of a Minari dataset made by `to_minari`: a `MinariDataset`, a dataset id
    (found under `root` or minari's own), or the dataset's data folder. Checks that every
    episode is complete and consistent; the arrays keep their dtypes (float32 stays float32)."""
    import minari

    if isinstance(dataset, (str, os.PathLike)):
        where = os.fspath(dataset)
        with _minari_root(root):
            if os.path.isdir(where):
                dataset = minari.MinariDataset(where)
            else:
                dataset = minari.load_dataset(where)
    where = f"minari dataset {dataset.spec.dataset_id}"
    meta = dataset.storage.metadata.get(MINARI_META_KEY)
    if not isinstance(meta, dict):
        raise DemosError(f"{where} has no {MINARI_META_KEY!r} metadata: it was not made from a pnp-demos file")
    t = int(meta["horizon"])
    idx = list(dataset.episode_indices)
    seeds = [m.get("seed") for m in dataset.storage.get_episode_metadata(idx)]
    cols = {k: [] for k in TENSORS}
    for i, (ep, seed) in enumerate(zip(dataset.iterate_episodes(idx), seeds)):
        term, trunc = np.asarray(ep.terminations), np.asarray(ep.truncations)
        if len(ep) != t or term.shape != (t,) or trunc.shape != (t,):
            raise DemosError(f"{where}: episode {ep.id} has {len(ep)} steps, the horizon is {t}")
        if (term & trunc).any() or bool(term[-1]) == bool(trunc[-1]) or trunc[:-1].any():
            raise DemosError(f"{where}: episode {ep.id} must end terminated or truncated at its last step, and only there")
        if seed is None:
            raise DemosError(f"{where}: episode {ep.id} has no seed")
        infos = ep.infos or {}
        for key in ("stage", "picked", "placed", "seated"):
            if key not in infos or np.shape(infos[key]) != (t + 1,):
                raise DemosError(f"{where}: episode {ep.id} lacks the info {key!r} of {t + 1} rows")
        outcome = {}
        for key in ("picked", "placed", "seated"):
            v = np.asarray(infos[key])
            if not (v == v[0]).all():
                raise DemosError(f"{where}: episode {ep.id}: info {key!r} is not the same on every row")
            outcome[key] = np.uint8(bool(v[0]))
        cols["obs"].append(np.asarray(ep.observations))
        cols["acts"].append(np.asarray(ep.actions))
        cols["rewards"].append(np.asarray(ep.rewards))
        cols["dones"].append(term.astype(np.uint8))
        cols["stage"].append(np.asarray(infos["stage"]))
        cols["episode_seed"].append(np.uint64(seed))
        for key, v in outcome.items():
            cols[key].append(v)
    arrays = {}
    for name, (dtype, _) in TENSORS.items():
        parts = cols[name]
        for p in parts:
            if np.asarray(p).dtype != dtype:
                raise DemosError(f"{where}: {name} is {np.asarray(p).dtype}, expected {np.dtype(dtype)}")
        arrays[name] = np.stack(parts) if parts else _empty(name, meta)
    return Demos(dict(meta), arrays, where)


# ------------------------------------------------------------------------------------- imitation


def to_imitation(src):
    """The episodes of a demonstration file (or `Demos`) as imitation's `TrajectoryWithRew`s."""
    from imitation.data.types import TrajectoryWithRew

    d = _as_demos(src)
    a, t = d.arrays, d.horizon
    trajs = []
    for i in range(len(d)):
        stage = a["stage"][i]
        infos = [{"stage": int(stage[s]), "next_stage": int(stage[s + 1])} for s in range(t)]
        terminal = bool(a["dones"][i, -1])
        infos[-1].update(
            episode_seed=int(a["episode_seed"][i]),
            picked=bool(a["picked"][i]),
            placed=bool(a["placed"][i]),
            seated=bool(a["seated"][i]),
            truncated=not terminal,
        )
        trajs.append(
            TrajectoryWithRew(
                obs=a["obs"][i].copy(),
                acts=a["acts"][i].copy(),
                infos=np.array(infos, dtype=object),
                terminal=terminal,
                rews=a["rewards"][i].copy(),
            )
        )
    return trajs


def from_imitation(trajectories, meta):
    """The `Demos` of trajectories made by `to_imitation`, with the file's metadata `meta`."""
    where = "imitation trajectories"
    t = int(meta["horizon"])
    cols = {k: [] for k in TENSORS}
    for j, tr in enumerate(trajectories):
        if len(tr.acts) != t:
            raise DemosError(f"{where}: trajectory {j} has {len(tr.acts)} steps, the horizon is {t}")
        if tr.infos is None or len(tr.infos) != t:
            raise DemosError(f"{where}: trajectory {j} lacks the infos to_imitation writes")
        infos = list(tr.infos)
        try:
            stage = [infos[0]["stage"]] + [info["next_stage"] for info in infos]
            if any(infos[s]["stage"] != stage[s] for s in range(t)):
                raise DemosError(f"{where}: trajectory {j}: infos' stage and next_stage disagree")
            last = infos[-1]
            seed, outcome = last["episode_seed"], [last[k] for k in ("picked", "placed", "seated")]
        except (KeyError, TypeError) as e:
            raise DemosError(f"{where}: trajectory {j} lacks the info {e}") from None
        if bool(last.get("truncated")) == bool(tr.terminal):
            raise DemosError(f"{where}: trajectory {j} must be either terminal or truncated")
        rews = getattr(tr, "rews", None)
        if rews is None:
            raise DemosError(f"{where}: trajectory {j} has no rewards (a Trajectory, not a TrajectoryWithRew)")
        dones = np.zeros(t, np.uint8)
        dones[-1] = bool(tr.terminal)
        cols["obs"].append(np.asarray(tr.obs))
        cols["acts"].append(np.asarray(tr.acts))
        cols["rewards"].append(np.asarray(rews))
        cols["dones"].append(dones)
        cols["stage"].append(np.asarray(stage, np.uint8))
        cols["episode_seed"].append(np.uint64(seed))
        for key, v in zip(("picked", "placed", "seated"), outcome):
            cols[key].append(np.uint8(bool(v)))
    arrays = {}
    for name, (dtype, _) in TENSORS.items():
        for p in cols[name]:
            if np.asarray(p).dtype != dtype:
                raise DemosError(f"{where}: {name} is {np.asarray(p).dtype}, expected {np.dtype(dtype)}")
        arrays[name] = np.stack(cols[name]) if cols[name] else _empty(name, meta)
    return Demos(dict(meta), arrays, where)


def save_imitation(src, out):
    """Saves the trajectories with `imitation.data.serialize.save` (a HF `datasets` folder;
    `imitation.data.serialize.load(out)` reads it) and the file's metadata beside them
    (`pnp_demos.json`), so that `load_imitation(out)` gives the `Demos` back."""
    from imitation.data import serialize

    d = _as_demos(src)
    out = os.fspath(out)
    serialize.save(out, to_imitation(d))
    with open(os.path.join(out, IMITATION_META_FILE), "w") as f:
        json.dump(d.meta, f, sort_keys=True)


def load_imitation(out):
    """The `Demos` of a folder written by `save_imitation`. Floats come back from HF datasets
    as float32 again (values are exact: float32 to float64 and back loses nothing)."""
    from imitation.data import serialize

    out = os.fspath(out)
    try:
        with open(os.path.join(out, IMITATION_META_FILE)) as f:
            meta = json.load(f)
    except FileNotFoundError:
        raise DemosError(f"{out} has no {IMITATION_META_FILE}: it was not written by save_imitation") from None
    trajs = serialize.load(out)
    from imitation.data.types import TrajectoryWithRew

    def f32(x):
        x = np.asarray(x)
        y = x.astype(np.float32)
        if not np.array_equal(y.astype(x.dtype), x):
            raise DemosError(f"{out}: values that are not float32")
        return y

    fixed = [
        TrajectoryWithRew(obs=f32(tr.obs), acts=f32(tr.acts), infos=np.array(list(tr.infos), dtype=object), terminal=bool(tr.terminal), rews=f32(tr.rews))
        for tr in trajs
    ]
    return from_imitation(fixed, meta)


# ------------------------------------------------------------------------------- command line


def summary(d):
    a = d.arrays
    return {
        "path": d.source,
        "format": d.meta["format"],
        "format_version": int(d.meta["format_version"]),
        "checksum_ok": True,
        "phase": d.phase,
        "scenario": d.scenario,
        "obs_layout_name": d.meta["obs_layout_name"],
        "obs_layout_hash": d.meta["obs_layout_hash"],
        "episodes": len(d),
        "horizon": d.horizon,
        "episode_seeds": [int(s) for s in a["episode_seed"]],
        "picked": int(a["picked"].sum()),
        "placed": int(a["placed"].sum()),
        "seated": int(a["seated"].sum()),
        "terminated": int(a["dones"].sum()),
        "mean_return": float(a["rewards"].sum(axis=1).mean()) if len(d) else 0.0,
        "sha256": hashlib.sha256(d.to_bytes()).hexdigest(),
    }


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m pnp_gym.datasets", description="pnp-demos files as Minari datasets and imitation trajectories, and back")
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("info", help="verify a pnp-demos file and print a JSON summary")
    s.add_argument("file")
    s = sub.add_parser("minari", help="create a local Minari dataset from a pnp-demos file")
    s.add_argument("file")
    s.add_argument("--id", required=True, help="the dataset id, e.g. pnp/worn-pick-v0")
    s.add_argument("--root", help="the datasets folder (default: MINARI_DATASETS_PATH, else ~/.minari/datasets)")
    s.add_argument("--author")
    s.add_argument("--author-email")
    s.add_argument("--code-permalink")
    s.add_argument("--description")
    s.add_argument("--data-format", default="hdf5", choices=("hdf5", "arrow"))
    s = sub.add_parser("from-minari", help="write a Minari dataset made by `minari` back as a pnp-demos file")
    s.add_argument("dataset", help="a dataset id or its data folder")
    s.add_argument("--root")
    s.add_argument("--out", required=True)
    s = sub.add_parser("imitation", help="save a pnp-demos file as imitation trajectories (imitation.data.serialize)")
    s.add_argument("file")
    s.add_argument("--out", required=True, help="the folder to write")
    s = sub.add_parser("from-imitation", help="write a folder made by `imitation` back as a pnp-demos file")
    s.add_argument("folder")
    s.add_argument("--out", required=True)
    args = p.parse_args(argv)
    try:
        if args.cmd == "info":
            print(json.dumps(summary(read_demos(args.file))))
        elif args.cmd == "minari":
            d = read_demos(args.file)
            ds = to_minari(d, args.id, root=args.root, author=args.author, author_email=args.author_email, code_permalink=args.code_permalink, description=args.description, data_format=args.data_format)
            print(f"{args.file}: {len(d)} episodes, {ds.total_steps} steps -> minari dataset {args.id} at {ds.storage.data_path.parent}")
        elif args.cmd == "from-minari":
            d = from_minari(args.dataset, root=args.root)
            d.write(args.out)
            print(f"{args.out}: {len(d)} episodes, sha256 {hashlib.sha256(d.to_bytes()).hexdigest()}")
        elif args.cmd == "imitation":
            d = read_demos(args.file)
            save_imitation(d, args.out)
            print(f"{args.file}: {len(d)} trajectories -> {args.out} (imitation.data.serialize.load reads it)")
        elif args.cmd == "from-imitation":
            d = load_imitation(args.folder)
            d.write(args.out)
            print(f"{args.out}: {len(d)} episodes, sha256 {hashlib.sha256(d.to_bytes()).hexdigest()}")
    except DemosError as e:
        print(f"refused: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
