"""`PalletPnPVecEnv`: K workcells as a Stable-Baselines3 `VecEnv`, stepped in Rust."""

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from pnp_gym._core import ACT_DIM, VecCell


class PalletPnPVecEnv(VecEnv):
    """K workcells stepped together in one call, with the GIL released.

    Same-step autoreset as SB3 expects: where an episode ends, the returned observation is the
    next episode's first, and ``infos[i]`` holds ``terminal_observation`` and
    ``TimeLimit.truncated``. Episode j of workcell i runs with seed
    ``seed + i + 0x9E3779B9 * j``, as pnp's actors seed theirs (``seed(s)`` sets ``seed`` for the
    next ``reset()``). Wrap it in `VecMonitor` for episode
    returns and SB3's success rate (``is_success``).
    """

    def __init__(self, num_envs, scenario="worn", seed=0, layout=None, action_mode=None, episode_mode=None, expert="expert"):
        self._cells = VecCell(num_envs, scenario, seed, layout, action_mode, episode_mode, expert)
        self.render_mode = None
        d = self._cells.obs_dim
        super().__init__(
            num_envs,
            spaces.Box(-np.inf, np.inf, (d,), np.float32),
            spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32),
        )
        self._actions = None

    def reset(self):
        seed = self._seeds[0] if self._seeds and self._seeds[0] is not None else None
        obs = self._cells.reset(seed)
        self.reset_infos = [{} for _ in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions):
        self._actions = np.ascontiguousarray(actions, dtype=np.float32).reshape(self.num_envs, ACT_DIM)

    def step_wait(self):
        obs, rewards, terminated, truncated, final_obs, infos = self._cells.step(self._actions)
        dones = terminated | truncated
        for i in np.flatnonzero(dones):
            infos[i]["terminal_observation"] = final_obs[i]
            infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        return obs, rewards, dones, infos

    def expert_actions(self):
        """The rule-based experts' actions [K, 5] (see `pnp_gym.Expert`)."""
        return self._cells.expert_actions()

    def close(self):
        pass

    def get_attr(self, attr_name, indices=None):
        return [getattr(self, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name, value, indices=None):
        setattr(self, attr_name, value)

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        raise AttributeError(f"PalletPnPVecEnv has no per-workcell method {method_name!r}")

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._indices(indices))

    def _indices(self, indices):
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return indices
