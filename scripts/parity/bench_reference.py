"""Update throughput of the reference libraries, for `pnp bench learner`.
Usage: bench_reference.py JSON_ARGS   (obs_dim, act_dim, threads, repeats, ppo, airl, hidden,
minibatch_size, device, sb3_sizes, sb3_hidden, sb3_minibatch_size)
Prints one JSON object: seconds per PPO update (Stable-Baselines3 PPO.train with 2048 steps,
minibatch `minibatch_size` (256), 10 epochs, `hidden` ([256, 256]) tanh nets; with `sb3_sizes`
also at `sb3_hidden` / `sb3_minibatch_size`, SB3's defaults [64, 64] / 64, as
`ppo_update_seconds_sb3_sizes`) and per AIRL discriminator update (imitation AIRL.train_disc
with demo_batch_size 256 from a 50,000-transition replay buffer)."""
import json
import sys
import time
import warnings

import gymnasium as gym
import numpy as np
import torch as th

warnings.filterwarnings("ignore")
args = json.loads(sys.argv[1])
th.set_num_threads(args["threads"])
od, ad, repeats = args["obs_dim"], args["act_dim"], args["repeats"]
from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.logger import configure  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402


class Spaces(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (od,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (ad,), np.float32)

    def reset(self, seed=None, options=None):
        return np.zeros(od, np.float32), {}

    def step(self, a):
        return np.zeros(od, np.float32), 0.0, False, False, {}


venv = DummyVecEnv([Spaces])
device = args.get("device", "cpu")


def make_model(hidden, minibatch_size):
    m = PPO("MlpPolicy", venv, n_steps=2048, batch_size=minibatch_size, n_epochs=10,
            policy_kwargs=dict(net_arch=dict(pi=hidden, vf=hidden)), device=device, seed=0)
    m.set_logger(configure(None, []))
    return m


model = make_model(args.get("hidden", [256, 256]), args.get("minibatch_size", 256))
out = {"torch_threads": th.get_num_threads(), "torch_version": th.__version__}
rng = np.random.default_rng(0)


def time_update(m):
    """Median seconds of `repeats` `PPO.train()` calls on random rollouts, after one warm-up."""
    buf = m.rollout_buffer

    def fill():
        buf.reset()
        for s in range(2048):
            buf.add(rng.standard_normal((1, od)).astype(np.float32), rng.uniform(-1, 1, (1, ad)).astype(np.float32),
                    rng.standard_normal(1).astype(np.float32), np.zeros(1, np.float32),
                    th.as_tensor(rng.standard_normal(1), dtype=th.float32), th.as_tensor(rng.standard_normal(1) - 3.0, dtype=th.float32))
        buf.compute_returns_and_advantage(th.zeros(1), np.zeros(1, bool))

    times = []
    for r in range(repeats + 1):
        fill()
        t0 = time.perf_counter()
        m.train()
        if device == "cuda":
            th.cuda.synchronize()
        if r > 0:  # the first update warms up
            times.append(time.perf_counter() - t0)
    return float(np.median(times))


if args["ppo"]:
    out["ppo_update_seconds"] = time_update(model)
    out["ppo_update_samples_per_s"] = 2048 * 10 / out["ppo_update_seconds"]
    if args.get("sb3_sizes"):
        out["ppo_update_seconds_sb3_sizes"] = time_update(make_model(args["sb3_hidden"], args["sb3_minibatch_size"]))

if args["airl"]:
    from imitation.algorithms.adversarial.airl import AIRL
    from imitation.data import types
    from imitation.rewards.reward_nets import BasicShapedRewardNet
    from imitation.util import logger as imit_logger

    n_exp = 4096
    demos = types.Transitions(obs=rng.standard_normal((n_exp, od)).astype(np.float32),
                              acts=rng.uniform(-1, 1, (n_exp, ad)).astype(np.float32), infos=np.array([{}] * n_exp),
                              next_obs=rng.standard_normal((n_exp, od)).astype(np.float32), dones=np.zeros(n_exp, bool))
    reward_net = BasicShapedRewardNet(venv.observation_space, venv.action_space, use_action=False)
    airl = AIRL(demonstrations=demos, demo_batch_size=256, venv=venv, gen_algo=model, reward_net=reward_net,
                gen_replay_buffer_capacity=50_000, allow_variable_horizon=True,
                custom_logger=imit_logger.configure(format_strs=[]))
    n_gen = 50_000
    gen = types.TransitionsWithRew(obs=rng.standard_normal((n_gen, od)).astype(np.float32),
                                   acts=rng.uniform(-1, 1, (n_gen, ad)).astype(np.float32), infos=np.array([{}] * n_gen),
                                   next_obs=rng.standard_normal((n_gen, od)).astype(np.float32), dones=np.zeros(n_gen, bool),
                                   rews=np.zeros(n_gen, np.float32))
    airl._gen_replay_buffer.store(gen)
    for _ in range(5):
        airl.train_disc()
    n = 20 * repeats
    t0 = time.perf_counter()
    for _ in range(n):
        airl.train_disc()
    out["airl_disc_update_seconds"] = (time.perf_counter() - t0) / n
    out["airl_disc_updates_per_s"] = 1.0 / out["airl_disc_update_seconds"]
print(json.dumps(out))
