"""Wall time to the same success: pnp's PPO against Stable-Baselines3's PPO on `pnp_gym`.

  python scripts/bench_learning.py --pnp target/release/pnp [--steps 307200] [--eval-episodes 100]
      [--eval-seed 90000] [--seed 1] [--runs DIR] [--json]

Both learn stage 2 of `assets/runs/experiments/no-airl.toml` (the main job without its AIRL
phases): a residual policy over the blind expert, worn pallets, the environment's reward, from
the same behaviour clone, with the same settings:

- environment: `worn`, layout `sensing:scaled`, action mode `residual`, episodes that end when
  the seat is checked (what `pnp train` gives stage 2; `PalletPnPVecEnv` with the same options);
- start: the clone `pnp train` makes (`bc/policy.pt`: [256, 256] tanh policy and value nets,
  the per-dimension log_std), loaded into SB3's `MlpPolicy` of the same shape;
- PPO: 2048 steps per rollout from one workcell, minibatch 256, 10 epochs, learning rate 2e-4,
  target_kl 0.02, gamma 0.99, GAE lambda 0.95, clip 0.2, vf_coef 0.5, max_grad_norm 0.5, no
  entropy bonus, advantages normalised, and independent exploration noise
  (`ppo.noise_correlation = 0`; SB3 has no correlated noise, so pnp's default for the main job,
  0.95, is set aside here);
- two libtorch threads each (pnp: its actor and learner processes on the machine's cores).

Every 10 updates (20,480 steps) each side's policy is kept (pnp: the learner's checkpoint
`stage2/ppo-000010.ckpt`, ...; SB3: the policy's state), with the training wall time at that
point (pnp: from the run's `logs/scalars.csv`, the phase's start taken one update interval before
its first update; SB3: `learn`'s clock, less the time spent keeping policies). After training,
every kept policy is evaluated the same way: the deterministic mean action on the episodes with
seeds `eval-seed`, `eval-seed + 1`, ... (disjoint from both trainings' seeds), pnp's through
`pnp eval`, SB3's through `PalletPnPEnv` (whose episode with seed s is `pnp eval`'s; at the
clone's weights the two give the same outcome on every seed). The
printed figures: env steps per second of each training, the seat rate (with its 95% Wilson
interval) at every kept point, and the wall time each needs to reach the same seat rate: the
highest that both reach.
"""

import argparse
import copy
import csv
import glob
import json
import math
import os
import struct
import subprocess
import sys
import tempfile
import time

import numpy as np

# The main job's demonstrations and clone (`assets/runs/default.toml`) on one synchronous actor,
# the start of both this benchmark and `bench_airl.py` (a format string: `{seed}`).
CLONE_SECTIONS = """[seeds]
base = {seed}

[cluster]
actors = 1
workcells_per_actor = 1
transport = "iceoryx2"
mode = "sync"

[demos]
pick_episodes = 20
place_episodes = 20

[demos.noise]
action_sigma = [0.0821, 0.0821, 0.3012, 0.0498]
near_fraction = 1.0
grip_sigma = 0.0821

[bc]
gradient_steps = 2_000
log_std_init = [-2.5, -2.5, -1.2, -3.0, -2.5]
"""

SPEC = """# scripts/bench_learning.py: stage 2 of no-airl.toml with independent exploration noise.
name = "bench-learning"
phases = ["demos", "bc", "stage2"]
observation_layout = "sensing"
observation_scaling = true
action_mode = "residual"

[scenario]
demos = "smooth"
bc = "smooth"
stage2 = "worn"
eval = "worn"

""" + CLONE_SECTIONS + """
[stage2]
total_timesteps = {steps}
w_airl_pick = 0.0
w_airl_place = 0.0

[ppo]
learning_rate = 2e-4
n_steps = 2048
batch_size = 256
n_epochs = 10
gamma = 0.99
gae_lambda = 0.95
clip_range = 0.2
ent_coef = 0.0
vf_coef = 0.5
max_grad_norm = 0.5
target_kl = 0.02
noise_correlation = 0.0
"""

KEEP_EVERY = 10  # updates; the learner's checkpoint interval
ENV = {"scenario": "worn", "layout": "sensing:scaled", "action_mode": "residual", "episode_mode": "terminate_on_success"}


def wilson(k, n, z=1.96):
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (c - h, c + h)


def read_safetensors(path):
    """A safetensors file's tensors (float32 only, as pnp's net files hold) and its metadata."""
    with open(path, "rb") as f:
        raw = f.read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    meta = header.pop("__metadata__", {})
    body = raw[8 + n :]
    out = {}
    for name, t in header.items():
        if t["dtype"] != "F32":
            raise ValueError(f"{path}: tensor {name} is {t['dtype']}, expected F32")
        a, b = t["data_offsets"]
        out[name] = np.frombuffer(body[a:b], dtype="<f4").reshape(t["shape"]).copy()
    return out, meta


# ------------------------------------------------------------------------------------------------
# pnp


def train_pnp(pnp, runs, steps, seed):
    spec = os.path.join(runs, "bench-learning.toml")
    with open(spec, "w") as f:
        f.write(SPEC.format(seed=seed, steps=steps))
    log = os.path.join(runs, "pnp-train.log")
    t0 = time.perf_counter()
    with open(log, "w") as out:
        subprocess.run([pnp, "train", spec, "--runs", runs], check=True, stdout=out, stderr=subprocess.STDOUT)
    wall = time.perf_counter() - t0
    (run,) = [d for d in glob.glob(os.path.join(runs, "*-bench-learning")) if os.path.isdir(d)]
    return run, wall


def pnp_stage2_times(run):
    """(env steps, training seconds since stage 2 began) after each stage-2 update."""
    wall = {}
    with open(os.path.join(run, "logs", "scalars.csv")) as f:
        for row in csv.DictReader(f):
            if row["tag"].startswith("stage2/"):
                step = int(row["step"])
                wall[step] = min(float(row["wall_time_s"]), wall.get(step, math.inf))
    points = sorted(wall.items())
    if len(points) < 2:
        raise RuntimeError(f"{run}: fewer than two stage-2 updates in logs/scalars.csv")
    start = points[0][1] - (points[1][1] - points[0][1])
    return [(s, w - start) for s, w in points]


def eval_pnp(pnp, policy, episodes, seed):
    out = subprocess.run(
        [pnp, "eval", "--policy", policy, "--scenario", "worn", "--episodes", str(episodes), "--seed", str(seed), "--json"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    r = json.loads(out)
    return {"pick": r["pick"], "place": r["place"], "seated": r["seated"]}


# ------------------------------------------------------------------------------------------------
# Stable-Baselines3


def load_pnp_nets(model, path):
    """A pnp actor-critic net file's weights into an SB3 `MlpPolicy` of the same shape."""
    import torch

    tensors, _ = read_safetensors(path)
    # pnp's nets -> SB3's: latent layer i -> mlp_extractor.*_net.(2 i), the mean and value heads,
    # the free log_std. pnp's stage 2 starts from both of the clone's nets, so SB3 does too.
    names = {
        "mlp_extractor.policy_net.0": "pi.latent.0",
        "mlp_extractor.policy_net.2": "pi.latent.1",
        "action_net": "pi.action_net",
        "mlp_extractor.value_net.0": "vf.latent.0",
        "mlp_extractor.value_net.2": "vf.latent.1",
        "value_net": "vf.value_net",
    }
    state = model.policy.state_dict()
    for sb3, ours in names.items():
        for p in ("weight", "bias"):
            key = f"{ours}.{p}"
            if key not in tensors:
                raise KeyError(f"{path}: no tensor `{key}` (has {sorted(tensors)})")
            if tuple(state[f"{sb3}.{p}"].shape) != tensors[key].shape:
                raise ValueError(f"{key}: shape {tensors[key].shape}, SB3's {sb3}.{p} is {tuple(state[f'{sb3}.{p}'].shape)}")
            state[f"{sb3}.{p}"] = torch.from_numpy(tensors[key])
    state["log_std"] = torch.from_numpy(tensors["pi.log_std"])
    model.policy.load_state_dict(state)


def sb3_model(venv, bc_policy, seed):
    import torch
    from stable_baselines3 import PPO

    model = PPO(
        "MlpPolicy",
        venv,
        learning_rate=2e-4,
        n_steps=2048,
        batch_size=256,
        n_epochs=10,
        gamma=0.99,
        gae_lambda=0.95,
        clip_range=0.2,
        ent_coef=0.0,
        vf_coef=0.5,
        max_grad_norm=0.5,
        target_kl=0.02,
        policy_kwargs={"net_arch": {"pi": [256, 256], "vf": [256, 256]}, "activation_fn": torch.nn.Tanh},
        seed=seed,
        device="cpu",
    )
    load_pnp_nets(model, bc_policy)
    return model


def train_sb3(bc_policy, steps, seed):
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    import pnp_gym

    torch.set_num_threads(2)
    # Training episodes from seed 7e9 on: disjoint from pnp's and from the evaluation's.
    venv = pnp_gym.PalletPnPVecEnv(1, seed=7_000_000_000 + seed, **ENV)
    model = sb3_model(venv, bc_policy, seed)
    kept = []

    class Keep(BaseCallback):
        """After every KEEP_EVERY updates: the policy's state and the training time so far."""

        def __init__(self):
            super().__init__()
            self.rollouts = 0
            self.t0 = None
            self.aside = 0.0

        def _on_training_start(self):
            self.t0 = time.perf_counter()

        def _on_rollout_start(self):
            # Called before each rollout: the previous rollout's update is done.
            if self.rollouts > 0 and self.rollouts % KEEP_EVERY == 0:
                t = time.perf_counter()
                kept.append((self.model.num_timesteps, t - self.t0 - self.aside, copy.deepcopy(self.model.policy.state_dict())))
                self.aside += time.perf_counter() - t
            self.rollouts += 1

        def _on_step(self):
            return True

        def _on_training_end(self):
            t = time.perf_counter()
            kept.append((self.model.num_timesteps, t - self.t0 - self.aside, copy.deepcopy(self.model.policy.state_dict())))

    keep = Keep()
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, callback=keep)
    wall = time.perf_counter() - t0
    # The last rollout's update also runs through `_on_training_end`; drop a duplicate point.
    seen, points = set(), []
    for p in kept:
        if p[0] not in seen:
            seen.add(p[0])
            points.append(p)
    return model, points, wall, keep.aside


def eval_sb3(model, state, episodes, seed):
    """The deterministic policy on the episodes with seeds seed, seed + 1, ..., one observation
    at a time as `pnp eval` feeds it (a batched forward pass rounds differently, and episode
    outcomes are chaotic): at the clone's weights this gives `pnp eval`'s outcomes seed by seed."""
    import pnp_gym

    model.policy.load_state_dict(state)
    env = pnp_gym.PalletPnPEnv(ENV["scenario"], layout=ENV["layout"], action_mode=ENV["action_mode"])
    tally = {"picked": 0, "placed": 0, "seated": 0}
    for s in range(seed, seed + episodes):
        obs, _ = env.reset(seed=s)
        while True:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        for key in tally:
            tally[key] += int(bool(info[key]))
    return {"pick": tally["picked"] / episodes, "place": tally["placed"] / episodes, "seated": tally["seated"] / episodes}


# ------------------------------------------------------------------------------------------------


def time_to(curve, rate):
    """The first kept point's training seconds at which the seat rate reaches `rate`."""
    for p in curve:
        if p["seated"] >= rate - 1e-12:
            return p["train_s"]
    return None


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pnp", default="target/release/pnp")
    p.add_argument("--steps", type=int, default=307_200)
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--eval-seed", type=int, default=90_000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--runs", default=None, help="where pnp's run goes (default: a temporary folder)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    if a.steps % (2048 * KEEP_EVERY):
        sys.exit(f"--steps must be a multiple of {2048 * KEEP_EVERY}, got {a.steps}")
    runs = a.runs or tempfile.mkdtemp(prefix="pnp-bench-learning-")
    os.makedirs(runs, exist_ok=True)

    run, pnp_wall = train_pnp(a.pnp, runs, a.steps, a.seed)
    times = dict(pnp_stage2_times(run))
    pnp_curve = []
    for ckpt in sorted(glob.glob(os.path.join(run, "stage2", "ppo-*.ckpt"))):
        updates = int(os.path.basename(ckpt)[4:10])
        step = updates * 2048
        if updates == 0 or step not in times:
            continue
        r = eval_pnp(a.pnp, ckpt, a.eval_episodes, a.eval_seed)
        pnp_curve.append({"env_steps": step, "train_s": times[step], **r})
    bc_policy = os.path.join(run, "bc", "policy.pt")
    start = eval_pnp(a.pnp, bc_policy, a.eval_episodes, a.eval_seed)

    model, kept, sb3_wall, aside = train_sb3(bc_policy, a.steps, a.seed)
    sb3_curve = []
    for step, train_s, state in kept:
        sb3_curve.append({"env_steps": step, "train_s": train_s, **eval_sb3(model, state, a.eval_episodes, a.eval_seed)})

    for c in (pnp_curve, sb3_curve):
        for q in c:
            lo, hi = wilson(round(q["seated"] * a.eval_episodes), a.eval_episodes)
            q["seated_ci95"] = [lo, hi]
    pnp_steps_s = pnp_curve[-1]["train_s"]
    sb3_steps_s = sb3_curve[-1]["train_s"]
    common = min(max(q["seated"] for q in pnp_curve), max(q["seated"] for q in sb3_curve))
    t_pnp, t_sb3 = time_to(pnp_curve, common), time_to(sb3_curve, common)
    out = {
        "steps": a.steps,
        "eval_episodes": a.eval_episodes,
        "eval_seed": a.eval_seed,
        "seed": a.seed,
        "run": run,
        "start_seated": start["seated"],
        "pnp_stage2_env_steps_per_s": pnp_curve[-1]["env_steps"] / pnp_steps_s,
        "sb3_env_steps_per_s": sb3_curve[-1]["env_steps"] / sb3_steps_s,
        "pnp_train_wall_s": pnp_wall,
        "sb3_learn_wall_s": sb3_wall,
        "sb3_time_keeping_policies_s": aside,
        "common_seated": common,
        "pnp_s_to_common_seated": t_pnp,
        "sb3_s_to_common_seated": t_sb3,
        "sb3_over_pnp_time_to_common_seated": (t_sb3 / t_pnp) if t_pnp and t_sb3 else None,
        "pnp_curve": pnp_curve,
        "sb3_curve": sb3_curve,
    }
    if a.json:
        print(json.dumps(out))
    else:
        for key, value in out.items():
            if key.endswith("_curve"):
                print(f"{key}:")
                for q in value:
                    print(f"  {q['env_steps']:>7} steps  {q['train_s']:7.1f} s  seated {q['seated']:.3f} [{q['seated_ci95'][0]:.3f}, {q['seated_ci95'][1]:.3f}]  pick {q['pick']:.3f}  place {q['place']:.3f}")
            else:
                print(f"{key}: {value:.3f}" if isinstance(value, float) else f"{key}: {value}")


if __name__ == "__main__":
    main()
