"""Steps gymnasium's Pendulum-v1 from given states with given torques.
Usage: pendulum_dynamics.py IN.safetensors OUT.safetensors
IN: `states` [K, 2] (theta, theta_dot), `torques` [K, S] in N m.
OUT: `obs` [K, S, 3] after each step, `rewards` [K, S]."""
import sys

import gymnasium as gym
import numpy as np
import torch as th

from common import load, save

t, _ = load(sys.argv[1])
states = t["states"].double().numpy()
torques = t["torques"].numpy()
env = gym.make("Pendulum-v1").unwrapped
env.reset(seed=0)
K, S = torques.shape
obs = np.zeros((K, S, 3), np.float32)
rew = np.zeros((K, S), np.float64)
for k in range(K):
    env.state = states[k].copy()
    for s in range(S):
        o, r, terminated, truncated, _ = env.step(np.array([torques[k, s]], np.float32))
        obs[k, s] = o
        rew[k, s] = r
save(sys.argv[2], {"obs": th.as_tensor(obs), "rewards": th.as_tensor(rew)})
