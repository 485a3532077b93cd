"""Stable-Baselines3 PPO on gymnasium's Pendulum-v1 (actions rescaled to [-1, 1]) with the
settings of pnp's `tasks::pendulum::ppo_config`; wall-clock time until the episodes that
finished in one rollout average at least `target` (checked after that rollout's update, as
pnp's loop does). Usage: pendulum_sb3.py JSON_ARGS; prints one JSON object."""
import json
import sys
import time
import warnings

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium.wrappers import RescaleAction
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

warnings.filterwarnings("ignore")
args = json.loads(sys.argv[1])
th.set_num_threads(args["threads"])
venv = make_vec_env(lambda: RescaleAction(gym.make("Pendulum-v1"), -1.0, 1.0), n_envs=4, seed=args["seed"])
model = PPO("MlpPolicy", venv, n_steps=1024, batch_size=64, n_epochs=10, gamma=0.9, gae_lambda=0.95,
            learning_rate=1e-3, clip_range=0.2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
            policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=th.nn.Tanh),
            device="cpu", seed=args["seed"])


class Target(BaseCallback):
    def __init__(self):
        super().__init__()
        self.t0 = time.perf_counter()
        self.rollout_returns = []
        self.last = float("nan")
        self.reached = None
        self.stop = False

    def _on_rollout_start(self):
        # Called after the previous rollout's update.
        if self.rollout_returns:
            self.last = float(np.mean(self.rollout_returns))
            print(f"sb3 {self.num_timesteps:>7} {self.last:>8.1f} {time.perf_counter() - self.t0:.1f}s", file=sys.stderr)
            if self.last >= args["target"] and self.reached is None:
                self.reached = (time.perf_counter() - self.t0, self.num_timesteps)
                self.stop = True
        self.rollout_returns = []

    def _on_step(self):
        for info in self.locals["infos"]:
            if "episode" in info:
                self.rollout_returns.append(info["episode"]["r"])
        return not self.stop


cb = Target()
model.learn(total_timesteps=args["max_steps"], callback=cb)
cb._on_rollout_start()
print(json.dumps({
    "seconds_to_target": cb.reached[0] if cb.reached else None,
    "steps_to_target": cb.reached[1] if cb.reached else None,
    "last_rollout_mean_return": cb.last,
    "total_seconds": time.perf_counter() - cb.t0,
}))
