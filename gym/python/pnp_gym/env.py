"""`PalletPnPEnv`: one workcell as a `gymnasium.Env`."""

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from pnp_gym._core import ACT_DIM, Cell

_SEED_SPACE = 2**63


class PalletPnPEnv(gym.Env):
    """One workcell: pick the active pallet from its stack and seat it on the place stack.

    Observation: float32, the layout's features (``feature_names``; WORKCELL.md).
    Action: float32 in [-1, 1]^5, the flange target x, y, z, phi and the grip (> 0 closes),
    normalised with the thesis's eq. 3.5 in the scenario's action mode; the cell clips to
    [-1, 1] and refuses non-finite values.

    Seeding: ``reset(seed=s)`` starts the episode with seed ``s``; each later ``reset()`` takes
    the next seed (``s + 1``, ...), so episodes ``s, s + 1, ...`` are those of
    ``pnp eval --seed s``. An episode ends (``terminated``) when the seat has been checked, or is
    ``truncated`` at the horizon. ``info`` carries ``picked``, ``placed``, ``seated``,
    ``is_success`` (seated), contact and gripper forces, safety violations and grip failures.

    ``options={"start": "holding"}`` starts with the pallet already held above the pick (the
    place phase's episodes).
    """

    metadata = {"render_modes": []}

    def __init__(self, scenario="worn", layout=None, action_mode=None, episode_mode=None, expert="expert", render_mode=None):
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r}: pnp_gym renders nothing (use `pnp render` for pictures)")
        self._cell = Cell(scenario, layout, action_mode, episode_mode, expert)
        self.render_mode = None
        self.observation_space = spaces.Box(-np.inf, np.inf, (self._cell.obs_dim,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)
        self._next_seed = None

    @property
    def feature_names(self):
        return tuple(self._cell.feature_names)

    @property
    def layout(self):
        return self._cell.layout

    @property
    def layout_hash(self):
        return self._cell.layout_hash

    @property
    def scenario(self):
        return self._cell.scenario

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._next_seed = int(seed)
        elif self._next_seed is None:
            self._next_seed = int(self.np_random.integers(_SEED_SPACE))
        start = (options or {}).get("start", "home")
        episode_seed = self._next_seed
        obs = self._cell.reset(episode_seed, start)
        self._next_seed = (episode_seed + 1) % 2**64
        info = self._cell.info()
        info["seed"] = episode_seed
        return obs, info

    def step(self, action):
        action = np.ascontiguousarray(action, dtype=np.float32).reshape(-1)
        return self._cell.step(action)

    def expert_action(self):
        """The rule-based expert's action for the current state (see `pnp_gym.Expert`)."""
        return self._cell.expert_action()
