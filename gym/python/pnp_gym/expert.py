"""The rule-based expert (the demonstrator, `pnp eval --policy expert`) as a policy."""

import numpy as np


class Expert:
    """``expert(obs) -> action`` for a `PalletPnPEnv` (also inside wrappers) or a
    `PalletPnPVecEnv` ([K, 5] actions).

    The expert is a state machine that reads the cell's state, not the observation: it follows
    the environment it was made for, and must be called once per step, after that
    environment's reset. The variant (``expert``, ``expert-sensing``, ``expert-vision``) is
    the environment's ``expert=`` argument.
    """

    def __init__(self, env):
        base = getattr(env, "unwrapped", env)
        if hasattr(base, "expert_action"):
            self._act = base.expert_action
        elif hasattr(base, "expert_actions"):
            self._act = base.expert_actions
        else:
            raise TypeError(f"Expert needs a pnp_gym environment, got {type(env).__name__}")

    def __call__(self, obs=None):
        return self._act()

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """Stable-Baselines3's policy interface (for `evaluate_policy`)."""
        return np.asarray(self._act()), state
