"""`pnp_gym.datasets`: `pnp demos` files of this build to Minari and imitation and back, bit for
bit; imitation's BC trains on the exported trajectories; damaged and foreign files are refused.

Run by tests/pnp_gym.rs with the rest of gym/tests; `PNP_BIN` is the `pnp` binary that records
the demonstrations (3 episodes of 600 steps per phase, a second or two).
"""

import hashlib
import json
import os
import pathlib
import shutil
import struct
import subprocess
import sys
import warnings

import numpy as np
import pytest

from pnp_gym import datasets

ROOT = pathlib.Path(__file__).resolve().parents[2]
EPISODES = 3


def record(out, phase, seed):
    subprocess.run(
        [os.environ["PNP_BIN"], "demos", "--phase", phase, "--scenario", "worn", "--episodes", str(EPISODES), "--seed", str(seed), "--out", str(out)],
        check=True,
        capture_output=True,
    )
    return out


@pytest.fixture(scope="module")
def demo_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("demos")
    return {"pick": record(d / "pick.safetensors", "pick", 11), "place": record(d / "place.safetensors", "place", 12)}


def quiet(fn, *args, **kwargs):
    # minari warns of every optional field left out (author, permalink, eval env).
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=UserWarning, module=r"minari\..*")
        return fn(*args, **kwargs)


def assert_same_arrays(a, b):
    assert set(a.arrays) == set(b.arrays) == set(datasets.TENSORS)
    for name in datasets.TENSORS:
        x, y = a.arrays[name], b.arrays[name]
        assert x.dtype == y.dtype and x.shape == y.shape, name
        # Bit for bit, not by value: the bytes of every element.
        assert x.tobytes() == y.tobytes(), name
    assert a.meta == b.meta


def test_the_reader_verifies_the_file_as_scripts_read_demos_does(demo_files):
    for phase, path in demo_files.items():
        d = datasets.read_demos(path)
        assert d.phase == phase and d.scenario == "worn" and len(d) == EPISODES and d.horizon == 600
        assert d.arrays["obs"].dtype == np.float32 and d.arrays["obs"].shape == (EPISODES, 601, len(d.features))
        # Writing it again gives the Rust writer's bytes: header, padding, checksums and all.
        assert d.to_bytes() == path.read_bytes()
        ref = subprocess.run([sys.executable, str(ROOT / "scripts/read_demos.py"), str(path), "--json"], check=True, capture_output=True, text=True)
        ref = json.loads(ref.stdout)
        ours = datasets.summary(d)
        for key in ("episodes", "horizon", "episode_seeds", "picked", "placed", "seated", "terminated", "obs_layout_hash"):
            assert ours[key] == ref[key], key
    # Not degenerate: the expert lifts the pallet in worn pick episodes.
    assert datasets.read_demos(demo_files["pick"]).arrays["picked"].sum() >= 1


@pytest.mark.parametrize("data_format", ["hdf5", "arrow"])
def test_minari_round_trip_is_bit_exact(demo_files, tmp_path, data_format):
    import gymnasium as gym
    import minari

    for phase, path in demo_files.items():
        src = datasets.read_demos(path)
        ds_id = f"pnp/worn-{phase}-{data_format}-v0"
        ds = quiet(datasets.to_minari, path, ds_id, root=tmp_path, author="pnp tests", data_format=data_format)
        assert ds.total_episodes == EPISODES and ds.total_steps == EPISODES * 600
        assert ds.storage.metadata["data_format"] == data_format

        # As a Minari user loads it: by id, from the datasets folder.
        os.environ["MINARI_DATASETS_PATH"] = str(tmp_path)
        try:
            assert ds_id in minari.list_local_datasets()
            loaded = minari.load_dataset(ds_id)
        finally:
            del os.environ["MINARI_DATASETS_PATH"]
        assert loaded.observation_space == gym.spaces.Box(-np.inf, np.inf, (len(src.features),), np.float32)
        assert loaded.action_space == gym.spaces.Box(-1.0, 1.0, (5,), np.float32)
        assert loaded.env_spec.id == "pnp/PalletPnP-worn-v0"
        assert loaded.env_spec.kwargs["layout"] == src.meta["obs_layout_name"]
        assert loaded.env_spec.kwargs["episode_mode"] == "fixed_horizon"
        assert loaded.env_spec.max_episode_steps == 600
        env = loaded.recover_environment()
        assert env.observation_space == loaded.observation_space
        assert env.unwrapped.feature_names == src.features

        a = src.arrays
        meta = list(loaded.storage.get_episode_metadata(loaded.episode_indices))
        for i, ep in enumerate(loaded.iterate_episodes()):
            assert ep.observations.dtype == np.float32 and ep.observations.shape == (601, len(src.features))
            np.testing.assert_array_equal(ep.observations, a["obs"][i])
            np.testing.assert_array_equal(ep.actions, a["acts"][i])
            np.testing.assert_array_equal(ep.rewards, a["rewards"][i])
            # Terminated and truncated kept apart: the horizon cut is a truncation.
            assert list(ep.terminations) == list(a["dones"][i].astype(bool))
            assert ep.truncations[-1] == (not ep.terminations[-1]) and not ep.truncations[:-1].any()
            np.testing.assert_array_equal(ep.infos["stage"], a["stage"][i])
            for key in ("picked", "placed", "seated"):
                assert ep.infos[key].shape == (601,) and bool(ep.infos[key][-1]) == bool(a[key][i])
            assert meta[i]["seed"] == int(a["episode_seed"][i])
            assert meta[i].get("options") == ({"start": "holding"} if phase == "place" else None)

        back = datasets.from_minari(ds_id, root=tmp_path)
        assert_same_arrays(src, back)
        assert back.to_bytes() == path.read_bytes()
        # And from the data folder, without an id.
        assert datasets.from_minari(ds.storage.data_path).to_bytes() == path.read_bytes()


def test_the_command_line_round_trips_a_file_through_minari_and_imitation(demo_files, tmp_path):
    path = demo_files["place"]
    mod = [sys.executable, "-m", "pnp_gym.datasets"]
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    out = subprocess.run(mod + ["minari", str(path), "--id", "pnp/cli-place-v0", "--root", str(tmp_path / "minari")], check=True, capture_output=True, text=True, env=env)
    assert "3 episodes, 1800 steps" in out.stdout
    subprocess.run(mod + ["from-minari", "pnp/cli-place-v0", "--root", str(tmp_path / "minari"), "--out", str(tmp_path / "back.safetensors")], check=True, capture_output=True, env=env)
    assert (tmp_path / "back.safetensors").read_bytes() == path.read_bytes()
    subprocess.run(mod + ["imitation", str(path), "--out", str(tmp_path / "imitation")], check=True, capture_output=True, env=env)
    subprocess.run(mod + ["from-imitation", str(tmp_path / "imitation"), "--out", str(tmp_path / "back2.safetensors")], check=True, capture_output=True, env=env)
    assert (tmp_path / "back2.safetensors").read_bytes() == path.read_bytes()
    info = subprocess.run(mod + ["info", str(path)], check=True, capture_output=True, text=True, env=env)
    assert json.loads(info.stdout)["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()


def test_imitation_round_trip_is_bit_exact(demo_files, tmp_path):
    from imitation.data import serialize
    from imitation.data.types import TrajectoryWithRew

    src = datasets.read_demos(demo_files["pick"])
    trajs = datasets.to_imitation(src)
    assert len(trajs) == EPISODES and all(isinstance(t, TrajectoryWithRew) for t in trajs)
    a = src.arrays
    for i, tr in enumerate(trajs):
        assert tr.obs.dtype == np.float32 and tr.obs.shape == (601, len(src.features))
        assert tr.acts.shape == (600, 5) and tr.rews.dtype == np.float32 and len(tr.infos) == 600
        assert tr.terminal == bool(a["dones"][i, -1])
        last = tr.infos[-1]
        assert last["episode_seed"] == int(a["episode_seed"][i]) and last["truncated"] == (not tr.terminal)
        assert last["picked"] == bool(a["picked"][i]) and last["seated"] == bool(a["seated"][i])
    assert_same_arrays(src, datasets.from_imitation(trajs, src.meta))
    assert datasets.from_imitation(trajs, src.meta).to_bytes() == demo_files["pick"].read_bytes()

    # On disk with imitation's own serializer (HF datasets), read back by imitation's loader.
    out = tmp_path / "trajs"
    datasets.save_imitation(src, out)
    loaded = serialize.load(out)
    assert len(loaded) == EPISODES
    for tr, want in zip(loaded, trajs):
        np.testing.assert_array_equal(np.asarray(tr.obs, np.float32), want.obs)
        np.testing.assert_array_equal(np.asarray(tr.acts, np.float32), want.acts)
        assert tr.infos[-1] == want.infos[-1]
    back = datasets.load_imitation(out)
    assert_same_arrays(src, back)
    assert back.to_bytes() == demo_files["pick"].read_bytes()


def test_imitation_bc_trains_an_epoch_on_the_exported_trajectories(demo_files):
    import torch
    from imitation.algorithms import bc
    from imitation.data import rollout

    torch.manual_seed(0)
    src = datasets.read_demos(demo_files["pick"])
    trajs = datasets.to_imitation(src)
    transitions = rollout.flatten_trajectories(trajs)
    assert len(transitions) == EPISODES * 600
    trainer = bc.BC(
        observation_space=src.observation_space(),
        action_space=src.action_space(),
        demonstrations=trajs,
        rng=np.random.default_rng(0),
        batch_size=64,
        device="cpu",
    )

    def loss():
        with torch.no_grad():
            obs = torch.as_tensor(np.array(transitions.obs))
            acts = torch.as_tensor(np.array(transitions.acts))
            return float(trainer.loss_calculator(trainer.policy, obs, acts).loss)

    # BC's loss is the action distribution's; the value head takes no part in it.
    action_params = {k: p for k, p in trainer.policy.named_parameters() if not k.startswith(("value_net", "mlp_extractor.value_net"))}
    assert any(k.startswith("action_net") for k in action_params) and "log_std" in action_params
    before_params = {k: p.detach().clone() for k, p in action_params.items()}
    before = loss()
    batches = []
    trainer.train(n_epochs=1, progress_bar=False, on_batch_end=lambda: batches.append(1))
    after = loss()
    assert len(batches) == EPISODES * 600 // 64  # one pass over the data, whole batches
    assert np.isfinite(before) and np.isfinite(after)
    assert after < before, f"one epoch of BC did not lower its loss: {before} -> {after}"
    unchanged = [k for k, p in action_params.items() if torch.equal(before_params[k], p)]
    assert not unchanged, f"parameter tensors of the policy that BC did not update: {unchanged}"
    actions, _ = trainer.policy.predict(transitions.obs[:4], deterministic=True)
    assert actions.shape == (4, 5)


def damaged(path, tmp_path, name, edit):
    raw = bytearray(path.read_bytes())
    edit(raw)
    out = tmp_path / name
    out.write_bytes(bytes(raw))
    return out


def test_damaged_and_foreign_files_are_refused_with_the_reason(demo_files, tmp_path):
    from safetensors.numpy import save_file

    path = demo_files["pick"]
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])

    def flip_data(b):
        b[8 + n + 100] ^= 0x01

    def edit_meta(b):
        i = bytes(b).index(b'"scenario":"worn"')
        b[i + 12] = ord("W")  # same length, so the header still parses

    cases = {
        "data.safetensors": (flip_data, "damaged: tensor data SHA-256"),
        "meta.safetensors": (edit_meta, "damaged: metadata SHA-256"),
        "short.safetensors": (lambda b: b.__delitem__(slice(len(b) - 10, None)), "truncated"),
        "long.safetensors": (lambda b: b.extend(b"\0" * 8), "trailing bytes"),
        "header.safetensors": (lambda b: b.__setitem__(slice(8, 9), b"#"), "not a safetensors file"),
        "tiny.safetensors": (lambda b: b.__delitem__(slice(4, None)), "truncated"),
    }
    for name, (edit, reason) in cases.items():
        bad = damaged(path, tmp_path, name, edit)
        with pytest.raises(datasets.DemosError, match=reason) as e:
            datasets.read_demos(bad)
        assert str(bad) in str(e.value)

    # A safetensors file of another format, and of a later version of this one.
    other = tmp_path / "other.safetensors"
    save_file({"x": np.zeros(3, np.float32)}, str(other), metadata={"format": "something-else"})
    with pytest.raises(datasets.DemosError, match="not a pnp demonstration file"):
        datasets.read_demos(other)
    d = datasets.read_demos(path)
    v2 = tmp_path / "v2.safetensors"
    save_file(d.arrays, str(v2), metadata=dict(d.meta, format_version="2"))
    with pytest.raises(datasets.DemosError, match="format version '2'"):
        datasets.read_demos(v2)
    # Consistent checksums but a flag of 2: refused as the Rust reader refuses it.
    bad_flag = dict(d.arrays, seated=np.full(EPISODES, 2, np.uint8))
    with pytest.raises(datasets.DemosError, match="'seated' holds a flag other than 0 or 1"):
        datasets.Demos(d.meta, bad_flag)
    with pytest.raises(datasets.DemosError, match="'obs' is float64"):
        datasets.Demos(d.meta, dict(d.arrays, obs=d.arrays["obs"].astype(np.float64)))

    # The command line says why and exits 1.
    ran = subprocess.run([sys.executable, "-m", "pnp_gym.datasets", "minari", str(tmp_path / "data.safetensors"), "--id", "pnp/bad-v0", "--root", str(tmp_path / "m")], capture_output=True, text=True)
    assert ran.returncode == 1 and "refused:" in ran.stderr and "damaged" in ran.stderr
    assert not (tmp_path / "m").exists(), "a refused file left a dataset behind"


def test_a_minari_dataset_not_made_from_a_pnp_file_is_refused(tmp_path):
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    buf = EpisodeBuffer(
        observations=np.zeros((3, 2), np.float32),
        actions=np.zeros((2, 2), np.float32),
        rewards=np.zeros(2, np.float32),
        terminations=np.array([False, True]),
        truncations=np.array([False, False]),
    )
    os.environ["MINARI_DATASETS_PATH"] = str(tmp_path)
    try:
        ds = quiet(minari.create_dataset_from_buffers, "other/thing-v0", [buf], observation_space=space, action_space=space)
    finally:
        del os.environ["MINARI_DATASETS_PATH"]
    with pytest.raises(datasets.DemosError, match="not made from a pnp-demos file"):
        datasets.from_minari(ds)
    shutil.rmtree(tmp_path / "other", ignore_errors=True)
