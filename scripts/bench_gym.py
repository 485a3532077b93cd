"""What stepping the workcell through Python costs, measured side by side in one run.

  python scripts/bench_gym.py --pnp target/release/pnp [--steps 20000] [--json]

- `pnp bench env`'s expert figure (Rust, one workcell, episodes with seeds 5000, 5001, ...);
- the same episodes through `pnp_gym.PalletPnPEnv` and `pnp_gym.Expert` (one Python call per
  step), and the ratio;
- K workcells through `pnp_gym.PalletPnPVecEnv` driven by their experts (one call per K steps);
- Stable-Baselines3 PPO learning on that vector environment: env steps per second with its
  updates, at SB3's default sizes and at the thesis's ([256, 256] nets).
"""

import argparse
import json
import subprocess
import time

import pnp_gym


def expert_single(scenario, steps):
    env = pnp_gym.PalletPnPEnv(scenario)
    expert = pnp_gym.Expert(env)
    done, episode = 0, 0
    t0 = time.perf_counter()
    while done < steps:
        obs, _ = env.reset(seed=5000 + episode)
        episode += 1
        while True:
            obs, _, terminated, truncated, _ = env.step(expert(obs))
            done += 1
            if terminated or truncated:
                break
    return done / (time.perf_counter() - t0)


def expert_vec(scenario, steps, k):
    venv = pnp_gym.PalletPnPVecEnv(k, scenario, seed=5000)
    expert = pnp_gym.Expert(venv)
    obs = venv.reset()
    rounds = max(1, steps // k)
    t0 = time.perf_counter()
    for _ in range(rounds):
        venv.step_async(expert(obs))
        obs, _, _, _ = venv.step_wait()
    return rounds * k / (time.perf_counter() - t0)


def sb3_ppo(scenario, k, total, net_arch):
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor

    torch.set_num_threads(2)
    venv = VecMonitor(pnp_gym.PalletPnPVecEnv(k, scenario, seed=0, episode_mode="fixed_horizon"))
    kwargs = {} if net_arch is None else {"policy_kwargs": {"net_arch": net_arch}}
    model = PPO("MlpPolicy", venv, n_steps=2048 // k, batch_size=64, seed=0, device="cpu", **kwargs)
    t0 = time.perf_counter()
    model.learn(total_timesteps=total)
    return model.num_timesteps / (time.perf_counter() - t0)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--pnp", default="target/release/pnp")
    p.add_argument("--scenario", default="worn")
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--k", type=int, default=8)
    p.add_argument("--ppo-steps", type=int, default=8192)
    p.add_argument("--json", action="store_true")
    a = p.parse_args()

    rust = json.loads(subprocess.run([a.pnp, "bench", "env", "--scenario", a.scenario, "--steps", str(a.steps), "--json"], check=True, capture_output=True, text=True).stdout)
    # `pnp bench env` runs the expert for half its steps.
    single = expert_single(a.scenario, a.steps // 2)
    vec = expert_vec(a.scenario, a.steps // 2, a.k)
    out = {
        "scenario": a.scenario,
        "rust_expert_env_steps_per_sec": rust["expert_env_steps_per_sec"],
        "python_expert_env_steps_per_sec": single,
        "python_vs_rust": single / rust["expert_env_steps_per_sec"],
        "vec_k": a.k,
        "python_vec_expert_env_steps_per_sec": vec,
        "sb3_ppo_env_steps_per_sec_default_sizes": sb3_ppo(a.scenario, a.k, a.ppo_steps, None),
        "sb3_ppo_env_steps_per_sec_thesis_sizes": sb3_ppo(a.scenario, a.k, a.ppo_steps, [256, 256]),
    }
    if a.json:
        print(json.dumps(out))
    else:
        for key, value in out.items():
            print(f"{key}: {value:.3f}" if isinstance(value, float) else f"{key}: {value}")


if __name__ == "__main__":
    main()
