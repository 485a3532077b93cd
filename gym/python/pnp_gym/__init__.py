"""The pnp pallet pick-and-place workcell (rapier3d, in Rust) as gymnasium environments.

    import gymnasium as gym, pnp_gym
    env = gym.make("pnp/PalletPnP-worn-v0")
    expert = pnp_gym.Expert(env)
    obs, info = env.reset(seed=1)
    obs, reward, terminated, truncated, info = env.step(expert(obs))

`pnp_gym.PalletPnPVecEnv` is a Stable-Baselines3 `VecEnv` of K workcells stepped in Rust with
the GIL released. The extension links no libtorch, so `import torch` works beside it.
"""

from pnp_gym._core import ACT_DIM, __version__, layouts as _layouts
from pnp_gym.env import PalletPnPEnv
from pnp_gym.expert import Expert

#: The scenario presets, each registered as ``pnp/PalletPnP-<name>-v0``.
SCENARIOS = ("smooth", "worn", "harsh")
#: The observation layouts by name: their feature names, in observation order.
LAYOUTS = {name: tuple(features) for name, features in _layouts()}

__all__ = ["ACT_DIM", "LAYOUTS", "SCENARIOS", "Expert", "PalletPnPEnv", "PalletPnPVecEnv", "__version__"]


def __getattr__(name):
    # The SB3 vector environment needs stable-baselines3, an optional dependency.
    if name == "PalletPnPVecEnv":
        from pnp_gym.vector import PalletPnPVecEnv

        return PalletPnPVecEnv
    raise AttributeError(f"module 'pnp_gym' has no attribute {name!r}")


def _register():
    from gymnasium.envs.registration import register, registry

    for scenario in SCENARIOS:
        env_id = f"pnp/PalletPnP-{scenario}-v0"
        if env_id not in registry:
            register(id=env_id, entry_point="pnp_gym.env:PalletPnPEnv", kwargs={"scenario": scenario})
    # Any scenario file: gym.make("pnp/PalletPnP-v0", scenario="my_cell.toml").
    if "pnp/PalletPnP-v0" not in registry:
        register(id="pnp/PalletPnP-v0", entry_point="pnp_gym.env:PalletPnPEnv")


_register()
