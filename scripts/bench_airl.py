"""AIRL's training loop: pnp's cluster against imitation's `AIRL` on `pnp_gym`, the same phase.

  python scripts/bench_airl.py --pnp target/release/pnp [--steps 20480] [--seed 1] [--runs DIR] [--json]

Both run the main job's airl-pick phase (`assets/runs/default.toml`: smooth pallets, layout
`sensing:scaled`, residual actions, episodes of the full horizon, from home) from the same
behaviour clone and the same 20 pick demonstrations (`pnp train` records them; imitation reads
them through `pnp_gym.datasets.to_imitation`), with the same sizes: PPO rollouts of 2048 steps
from one workcell, minibatch 256, 10 epochs, [256, 256] tanh nets; the shaped reward net of
eq. 2.21-2.23 with g [32] and h [32, 32] on the observations alone, input normalisation, 4
discriminator updates of 256 demonstration and 256 generated samples per round, a replay of
50,000 generated transitions. What differs, and is named so: imitation's reward net has no
learned logit offset (`airl.learn_offset`), which costs nothing measurable.

Printed: the phase's env steps per second on each side (pnp: between its first and last update
in `logs/scalars.csv`, so the start-up is not counted; imitation: `AIRL.train`'s clock less its
first round, the same measure), and pnp's discriminator accuracies at the phase's end. What
each side learns in the phase is not compared here.
"""

import argparse
import csv
import glob
import json
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_learning import CLONE_SECTIONS, load_pnp_nets  # noqa: E402

SPEC = """# scripts/bench_airl.py: the main job's demos, clone and airl-pick.
name = "bench-airl"
phases = ["demos", "bc", "airl-pick"]
observation_layout = "sensing"
observation_scaling = true
action_mode = "residual"

[scenario]
demos = "smooth"
bc = "smooth"
airl-pick = "smooth"

""" + CLONE_SECTIONS + """
[airl]
learn_offset = true
n_disc_updates_per_round = 4
normalize_input = true
total_timesteps_pick = {steps}

[ppo]
learning_rate = 2e-4
target_kl = 0.02
"""


def pnp_side(pnp, runs, steps, seed):
    spec = os.path.join(runs, "bench-airl.toml")
    with open(spec, "w") as f:
        f.write(SPEC.format(seed=seed, steps=steps))
    with open(os.path.join(runs, "pnp-train.log"), "w") as out:
        subprocess.run([pnp, "train", spec, "--runs", runs], check=True, stdout=out, stderr=subprocess.STDOUT)
    (run,) = glob.glob(os.path.join(runs, "*-bench-airl"))
    wall, last = {}, {}
    with open(os.path.join(run, "logs", "scalars.csv")) as f:
        for row in csv.DictReader(f):
            if row["tag"].startswith("airl-pick/"):
                step = int(row["step"])
                wall[step] = min(float(row["wall_time_s"]), wall.get(step, float("inf")))
                last[row["tag"].split("/", 1)[1]] = float(row["value"])
    points = sorted(wall.items())
    (s0, w0), (s1, w1) = points[0], points[-1]
    acc = {k: v for k, v in last.items() if "acc" in k}
    return run, (s1 - s0) / (w1 - w0), acc


def imitation_side(run, steps, seed):
    import torch
    from imitation.algorithms.adversarial.airl import AIRL
    from imitation.rewards.reward_nets import BasicShapedRewardNet
    from imitation.util import logger as imit_logger
    from imitation.util.networks import RunningNorm
    from stable_baselines3 import PPO

    import pnp_gym
    from pnp_gym import datasets

    torch.set_num_threads(2)
    venv = pnp_gym.PalletPnPVecEnv(1, "smooth", seed=7_000_000_000 + seed, layout="sensing:scaled", action_mode="residual", episode_mode="fixed_horizon")
    gen = PPO(
        "MlpPolicy",
        venv,
        learning_rate=2e-4,
        n_steps=2048,
        batch_size=256,
        n_epochs=10,
        target_kl=0.02,
        policy_kwargs={"net_arch": {"pi": [256, 256], "vf": [256, 256]}, "activation_fn": torch.nn.Tanh},
        seed=seed,
        device="cpu",
    )
    load_pnp_nets(gen, os.path.join(run, "bc", "policy.pt"))
    reward_net = BasicShapedRewardNet(
        venv.observation_space,
        venv.action_space,
        use_action=False,
        reward_hid_sizes=(32,),
        potential_hid_sizes=(32, 32),
        normalize_input_layer=RunningNorm,
    )
    log = imit_logger.configure(format_strs=[])
    airl = AIRL(
        demonstrations=datasets.to_imitation(os.path.join(run, "demos", "pick.safetensors")),
        demo_batch_size=256,
        n_disc_updates_per_round=4,
        gen_replay_buffer_capacity=50_000,
        venv=venv,
        gen_algo=gen,
        reward_net=reward_net,
        allow_variable_horizon=True,
        custom_logger=log,
    )
    rounds = []
    t0 = time.perf_counter()
    airl.train(steps, callback=lambda r: rounds.append(time.perf_counter()))
    per_round = 2048
    # The first round carries the start-up (the replay's first fill, lazy initialisation), as
    # pnp's first update does; both are measured from the end of the first round.
    sps = per_round * (len(rounds) - 1) / (rounds[-1] - rounds[0])
    return sps, time.perf_counter() - t0


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pnp", default="target/release/pnp")
    p.add_argument("--steps", type=int, default=20480)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--runs", default=None)
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    runs = a.runs or tempfile.mkdtemp(prefix="pnp-bench-airl-")
    os.makedirs(runs, exist_ok=True)
    run, pnp_sps, pnp_acc = pnp_side(a.pnp, runs, a.steps, a.seed)
    imit_sps, imit_wall = imitation_side(run, a.steps, a.seed)
    out = {
        "steps": a.steps,
        "seed": a.seed,
        "pnp_airl_env_steps_per_s": pnp_sps,
        "imitation_airl_env_steps_per_s": imit_sps,
        "pnp_over_imitation": pnp_sps / imit_sps,
        "imitation_train_wall_s": imit_wall,
        "pnp_last_disc": pnp_acc,
    }
    print(json.dumps(out) if a.json else "\n".join(f"{k}: {v}" for k, v in out.items()))


if __name__ == "__main__":
    main()
