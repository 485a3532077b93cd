"""pnp_gym as its users take it: gymnasium's and SB3's checkers, the registered ids, the expert
against `pnp eval`, the vector environment against the single one, SB3 PPO, and no libtorch.

Run by tests/pnp_gym.rs (scripts/test.sh builds and installs the package first); `PNP_BIN` is
the `pnp` binary to compare with.
"""

import json
import os
import pathlib
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

import pnp_gym

ROOT = pathlib.Path(__file__).resolve().parents[2]


def episode(env, expert, seed):
    """One expert episode from `reset(seed)`: its outcome, as `pnp eval --episodes-out` writes it."""
    obs, info = env.reset(seed=seed)
    assert info["seed"] == seed
    while True:
        obs, _, terminated, truncated, info = env.step(expert(obs))
        if terminated or truncated:
            return {"picked": info["picked"], "placed": info["placed"], "seated": info["seated"] is True, "steps": info["episode_steps"]}


def test_gymnasium_env_checker_passes_without_warnings():
    from gymnasium.utils.env_checker import check_env

    env = gym.make("pnp/PalletPnP-worn-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # Forces and errors have no finite bound, so the observation box is unbounded (as
        # MuJoCo's are); gymnasium warns of that, and of nothing else here.
        warnings.filterwarnings("ignore", message=r".*Box observation space (minimum|maximum) value is (-)?infinity")
        check_env(env.unwrapped, skip_render_check=True)


def test_sb3_env_checker_passes_without_warnings():
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(pnp_gym.PalletPnPEnv("smooth"), warn=True)


def test_every_scenario_is_registered_and_a_scenario_file_is_taken():
    for s in pnp_gym.SCENARIOS:
        env = gym.make(f"pnp/PalletPnP-{s}-v0")
        assert env.unwrapped.scenario == s
        assert env.observation_space.shape == (len(env.unwrapped.feature_names),)
        assert env.action_space.shape == (pnp_gym.ACT_DIM,)
    from_file = gym.make("pnp/PalletPnP-v0", scenario=str(ROOT / "assets/scenarios/worn.toml"))
    preset = gym.make("pnp/PalletPnP-worn-v0")
    a, _ = from_file.reset(seed=7)
    b, _ = preset.reset(seed=7)
    np.testing.assert_array_equal(a, b)


def test_layouts_are_listed_by_name_and_chosen_by_argument():
    assert set(pnp_gym.LAYOUTS) >= {"thesis", "thesis+target", "contact", "sensing", "vision"}
    env = pnp_gym.PalletPnPEnv("worn", layout="sensing")
    assert env.layout == "sensing"
    assert env.feature_names == pnp_gym.LAYOUTS["sensing"]
    obs, _ = env.reset(seed=1)
    assert obs.dtype == np.float32 and obs.shape == (len(pnp_gym.LAYOUTS["sensing"]),)


def test_seeding_follows_gymnasium():
    env = pnp_gym.PalletPnPEnv("worn")
    first, _ = env.reset(seed=3)
    second, info = env.reset()
    assert info["seed"] == 4
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, second)
    # Unseeded, an environment draws its first seed from gymnasium's np_random.
    unseeded = pnp_gym.PalletPnPEnv("worn")
    _, info = unseeded.reset()
    assert 0 <= info["seed"] < 2**63


def test_the_expert_gives_exactly_the_outcomes_of_pnp_eval(tmp_path):
    out = tmp_path / "episodes.jsonl"
    subprocess.run(
        [os.environ["PNP_BIN"], "eval", "--policy", "expert", "--scenario", "worn", "--episodes", "20", "--seed", "1", "--episodes-out", str(out), "--json"],
        check=True,
        capture_output=True,
    )
    reference = [json.loads(line) for line in out.read_text().splitlines()]
    env = gym.make("pnp/PalletPnP-worn-v0")
    expert = pnp_gym.Expert(env)
    ours = [episode(env, expert, seed) for seed in range(1, 21)]
    assert [{k: r[k] for k in ("picked", "placed", "seated", "steps")} for r in reference] == ours
    # Not a degenerate comparison: the expert seats most but not all worn episodes.
    assert 10 <= sum(o["seated"] for o in ours) <= 20


def test_the_vector_env_runs_the_single_envs_episodes_with_sb3_autoreset():
    k, base = 2, 5
    venv = pnp_gym.PalletPnPVecEnv(k, "worn", seed=base)
    expert = pnp_gym.Expert(venv)
    obs = venv.reset()
    singles = [pnp_gym.PalletPnPEnv("worn") for _ in range(k)]
    # Episode j of workcell i has seed base + i + 0x9E3779B9 * j, as the actors seed theirs.
    for i, env in enumerate(singles):
        first, _ = env.reset(seed=base + i)
        np.testing.assert_array_equal(obs[i], first)
    ended = [0] * k
    while min(ended) < 2:
        venv.step_async(expert(obs))
        obs, rewards, dones, infos = venv.step_wait()
        for i, env in enumerate(singles):
            if ended[i] >= 2:
                continue
            want_obs, want_r, term, trunc, want_info = env.step(env.expert_action())
            assert rewards[i] == np.float32(want_r)
            assert dones[i] == (term or trunc)
            assert infos[i]["seated"] == want_info["seated"]
            if dones[i]:
                np.testing.assert_array_equal(infos[i]["terminal_observation"], want_obs)
                assert infos[i]["TimeLimit.truncated"] == (trunc and not term)
                ended[i] += 1
                next_obs, _ = env.reset(seed=base + i + 0x9E3779B9 * ended[i])
                np.testing.assert_array_equal(obs[i], next_obs)
            else:
                np.testing.assert_array_equal(obs[i], want_obs)


def test_sb3_ppo_trains_on_the_vector_env():
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor

    venv = VecMonitor(pnp_gym.PalletPnPVecEnv(4, "smooth", seed=0, episode_mode="fixed_horizon"))
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=2, seed=0, device="cpu")
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=512)
    assert model.num_timesteps == 512
    changed = sum(not torch.equal(a, b) for a, b in zip(before, model.policy.parameters()))
    assert changed == len(before), f"only {changed} of {len(before)} parameter tensors were updated"
    actions, _ = model.predict(venv.reset(), deterministic=True)
    assert actions.shape == (4, pnp_gym.ACT_DIM)


def test_the_extension_links_no_libtorch_and_torch_imports_beside_it():
    ldd = subprocess.run(["ldd", pnp_gym._core.__file__], check=True, capture_output=True, text=True).stdout
    assert "libtorch" not in ldd and "libc10" not in ldd, ldd
    # In a fresh process, the extension first and torch after it, as a user would.
    code = "import pnp_gym, torch; e = pnp_gym.PalletPnPEnv('smooth'); o, _ = e.reset(seed=0); print(float(torch.as_tensor(o).sum()))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    float(done.stdout)


def test_bad_input_is_refused_with_a_clear_error():
    with pytest.raises(ValueError, match="unknown scenario `nope`"):
        pnp_gym.PalletPnPEnv("nope")
    with pytest.raises(ValueError, match="unknown observation layout `pixels`"):
        pnp_gym.PalletPnPEnv("worn", layout="pixels")
    with pytest.raises(ValueError, match="action_mode must be one of"):
        pnp_gym.PalletPnPEnv("worn", action_mode="teleport")
    with pytest.raises(ValueError, match="reading scenario file"):
        pnp_gym.PalletPnPEnv(str(ROOT / "no/such/cell.toml"))
    env = pnp_gym.PalletPnPEnv("worn")
    with pytest.raises(RuntimeError, match="step before the first reset"):
        env.step(np.zeros(5, np.float32))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="expected 5"):
        env.step(np.zeros(4, np.float32))
    with pytest.raises(ValueError, match="not finite"):
        env.step(np.array([0, 0, np.nan, 0, 0], np.float32))
    with pytest.raises(ValueError, match=r"shape \[1, 5\], expected \[2, 5\]"):
        venv = pnp_gym.PalletPnPVecEnv(2, "worn")
        venv.reset()
        venv._cells.step(np.zeros((1, 5), np.float32))
