"""AIRL parity: imitation 1.0.1's AIRL trainer (with a Stable-Baselines3 PPO generator) on the
inputs the Rust test wrote. Usage: airl_parity.py IN.safetensors OUT.safetensors

For each case: the generator rewards before the update (`reward_train.predict_processed`),
one `AIRL.train_disc(expert_samples=..., gen_samples=...)` (its logits, its statistics, the
gradients and the weights after the Adam step), then the generator rewards and `reward_test`
(g) after it.
"""
import sys
import warnings

import gymnasium as gym
import numpy as np
import torch as th
from imitation.algorithms.adversarial.airl import AIRL
from imitation.data import types
from imitation.rewards.reward_nets import BasicRewardNet, BasicShapedRewardNet
from imitation.util import logger as imit_logger
from imitation.util.networks import RunningNorm
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from common import imitation_reward_name, load, meta_json, save, sb3_name

warnings.filterwarnings("ignore")
th.set_num_threads(1)
inp, outp = sys.argv[1], sys.argv[2]
t, meta = load(inp)
out = {}
for case in meta_json(meta, "cases"):
    c = case["name"]
    od, ad = case["obs_dim"], case["act_dim"]
    obs_space = gym.spaces.Box(-np.inf, np.inf, (od,), np.float32)
    act_space = gym.spaces.Box(-1.0, 1.0, (ad,), np.float32)

    class Spaces(gym.Env):
        observation_space = obs_space
        action_space = act_space

        def reset(self, seed=None, options=None):
            return np.zeros(od, np.float32), {}

        def step(self, a):
            return np.zeros(od, np.float32), 0.0, False, False, {}

    venv = DummyVecEnv([Spaces])
    gen_algo = PPO("MlpPolicy", venv, n_steps=64, batch_size=64,
                   policy_kwargs=dict(net_arch=dict(pi=case["pi_hidden"], vf=case["vf_hidden"]), activation_fn=th.nn.Tanh),
                   device="cpu", seed=0)
    pol = dict(gen_algo.policy.named_parameters())
    norm = RunningNorm if case["normalize_input"] else None
    if case["kind"] == "shaped":
        reward_net = BasicShapedRewardNet(obs_space, act_space, reward_hid_sizes=case["reward_hidden"],
                                          potential_hid_sizes=case["potential_hidden"], use_state=True,
                                          use_action=case["use_action"], use_next_state=False, use_done=False,
                                          discount_factor=case["gamma"], normalize_input_layer=norm)
    else:
        reward_net = BasicRewardNet(obs_space, act_space, hid_sizes=case["reward_hidden"], use_state=True,
                                    use_action=case["use_action"], use_next_state=False, use_done=False,
                                    normalize_input_layer=norm)
    rsd = reward_net.state_dict()

    def rname(ours):
        return imitation_reward_name(ours, case["kind"], case["reward_hidden"], case["potential_hidden"])

    with th.no_grad():
        for k, v in t.items():
            if k.startswith(f"{c}/w_policy/"):
                pol[sb3_name(k.split("/", 2)[2])].copy_(v)
            elif k.startswith(f"{c}/w_reward/"):
                key = rname(k.split("/", 2)[2])
                rsd[key].copy_(v.to(rsd[key].dtype))

    def samples(which):
        return {
            "obs": t[f"{c}/{which}/obs"].numpy(),
            "acts": t[f"{c}/{which}/acts"].numpy(),
            "next_obs": t[f"{c}/{which}/next_obs"].numpy(),
            "dones": t[f"{c}/{which}/dones"].numpy() > 0.5,
            "infos": np.array([{}] * len(t[f"{c}/{which}/dones"])),
        }

    expert, gen = samples("expert"), samples("gen")
    n = len(expert["obs"])
    demos = types.Transitions(obs=expert["obs"], acts=expert["acts"], infos=expert["infos"],
                              next_obs=expert["next_obs"], dones=expert["dones"])
    airl = AIRL(demonstrations=demos, demo_batch_size=n, venv=venv, gen_algo=gen_algo, reward_net=reward_net,
                disc_opt_kwargs={"lr": case["disc_learning_rate"]}, allow_variable_horizon=True,
                custom_logger=imit_logger.configure(format_strs=[]))

    def gen_reward():
        return th.as_tensor(airl.reward_train.predict_processed(gen["obs"], gen["acts"], gen["next_obs"], gen["dones"]))

    out[f"{c}/gen_reward_before"] = gen_reward()

    captured = {}
    orig_logits = airl.logits_expert_is_high

    def recording_logits(*a, **k):
        r = orig_logits(*a, **k)
        captured["logits"] = r.detach().clone()
        return r

    airl.logits_expert_is_high = recording_logits
    orig_step = airl._disc_opt.step

    def recording_step(*a, **k):
        for name, p in reward_net.named_parameters():
            captured["grad/" + name] = p.grad.detach().clone()
        return orig_step(*a, **k)

    airl._disc_opt.step = recording_step
    with th.enable_grad():
        reward_net.train()
        stats = airl.train_disc(expert_samples=expert, gen_samples=gen)
    out[f"{c}/logits"] = captured["logits"]
    for k, v in stats.items():
        out[f"{c}/stats/{k}"] = th.tensor([float(v)])
    rsd = reward_net.state_dict()
    for k in t:
        if k.startswith(f"{c}/w_reward/"):
            ours = k.split("/", 2)[2]
            if "norm" not in ours:
                out[f"{c}/grad/{ours}"] = captured["grad/" + rname(ours)]
            out[f"{c}/after/{ours}"] = rsd[rname(ours)].detach().float()
    out[f"{c}/gen_reward_after"] = gen_reward()
    held = t[f"{c}/heldout/obs"].numpy()
    held_acts = t[f"{c}/heldout/acts"].numpy()
    out[f"{c}/g_heldout"] = th.as_tensor(airl.reward_test.predict_processed(held, held_acts, held, np.zeros(len(held), bool)))

save(outp, {k: v.float() for k, v in out.items()})
