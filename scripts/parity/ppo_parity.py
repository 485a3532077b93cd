"""PPO parity: Stable-Baselines3's own RolloutBuffer (GAE) and PPO.train() on the inputs the
Rust test wrote. Usage: ppo_parity.py IN.safetensors OUT.safetensors

The only SB3 logic retyped here is the one-liner of `PPO.collect_rollouts` that bootstraps a
time-limit truncation by adding gamma * V(final obs) to the reward; everything else (GAE,
losses, clipping, Adam step) runs inside stable_baselines3.
"""
import sys

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

from common import load, meta_json, save, sb3_name

inp, outp = sys.argv[1], sys.argv[2]
t, meta = load(inp)
cfg = meta_json(meta, "config")
th.set_num_threads(1)

obs = t["obs"].numpy()  # [T, E, od]
T, E, od = obs.shape
ad = t["actions"].shape[-1]


class Spaces(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (od,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (ad,), np.float32)

    def reset(self, seed=None, options=None):
        return np.zeros(od, np.float32), {}

    def step(self, a):
        return np.zeros(od, np.float32), 0.0, False, False, {}


venv = DummyVecEnv([Spaces for _ in range(E)])
model = PPO(
    "MlpPolicy",
    venv,
    learning_rate=cfg["learning_rate"],
    n_steps=T,
    batch_size=cfg.get("batch_size", T * E),
    n_epochs=cfg.get("n_epochs", 1),
    target_kl=cfg.get("target_kl"),
    gamma=cfg["gamma"],
    gae_lambda=cfg["gae_lambda"],
    clip_range=cfg["clip_coef"],
    clip_range_vf=cfg["clip_coef_vf"],
    normalize_advantage=True,
    ent_coef=cfg["ent_coef"],
    vf_coef=cfg["vf_coef"],
    max_grad_norm=cfg["max_grad_norm"],
    policy_kwargs=dict(net_arch=dict(pi=cfg["pi_hidden"], vf=cfg["vf_hidden"]), activation_fn=th.nn.Tanh),
    device="cpu",
    seed=0,
)
model.set_logger(configure(None, []))
params = dict(model.policy.named_parameters())
with th.no_grad():
    for k, v in t.items():
        if k.startswith("w/"):
            params[sb3_name(k[2:])].copy_(v)

policy = model.policy
rewards = t["rewards"].numpy().copy()
terminated = t["terminated"].numpy() > 0.5
truncated = t["truncated"].numpy() > 0.5
next_obs = t["next_obs"].numpy()
with th.no_grad():
    # PPO.collect_rollouts: `rewards[idx] += self.gamma * terminal_value` on time-limit ends.
    for s in range(T):
        for e in range(E):
            if truncated[s, e] and not terminated[s, e]:
                v = policy.predict_values(th.as_tensor(next_obs[s, e][None]))[0].item()
                rewards[s, e] += cfg["gamma"] * v
    last_values = policy.predict_values(th.as_tensor(t["last_obs"]))

buf = model.rollout_buffer
buf.reset()
dones = terminated | truncated
for s in range(T):
    episode_start = np.ones(E, np.float32) if s == 0 else dones[s - 1].astype(np.float32)
    buf.add(obs[s], t["actions"][s].numpy(), rewards[s], episode_start, t["values"][s], t["log_probs"][s])
buf.compute_returns_and_advantage(last_values=last_values, dones=dones[-1])
# Copies: PPO.train() flattens the buffer's arrays in place (env-major).
advantages, returns = buf.advantages.copy(), buf.returns.copy()

captured = {}
orig_step = policy.optimizer.step


def capturing_step(*a, **k):
    for name, p in policy.named_parameters():
        captured[name] = p.grad.detach().clone()
    return orig_step(*a, **k)


policy.optimizer.step = capturing_step
if "permutations" in t:
    # The minibatch order pnp drew (mapped to SB3's env-major flattening): RolloutBuffer.get
    # draws one np.random.permutation per epoch.
    perms = [p.numpy().astype(np.int64) for p in t["permutations"].long()]
    np.random.permutation = lambda n: perms.pop(0)
model.train()
logged = model.logger.name_to_value

out = {
    "advantages": th.as_tensor(advantages),
    "returns": th.as_tensor(returns),
    "policy_loss": th.tensor([logged["train/policy_gradient_loss"]]),
    "value_loss": th.tensor([logged["train/value_loss"]]),
    "entropy_loss": th.tensor([logged["train/entropy_loss"]]),
    "approx_kl": th.tensor([logged["train/approx_kl"]]),
    "clip_fraction": th.tensor([logged["train/clip_fraction"]]),
    "loss": th.tensor([logged["train/loss"]]),
    "explained_variance": th.tensor([float(logged["train/explained_variance"])]),
}
params = dict(policy.named_parameters())
for k in t:
    if k.startswith("w/"):
        ours = k[2:]
        if sb3_name(ours) in captured:  # absent when target_kl stopped before any step
            out["grad/" + ours] = captured[sb3_name(ours)]
        out["after/" + ours] = params[sb3_name(ours)].detach()
save(outp, {k: v.float() for k, v in out.items()})
