"""PacingShaping: a potential-based reward shaping that teaches a budget's pacing.

The env's reward (val mAP gain at each retrain, minus the label cost) is sparse: a query
pays off only at the next retrain, through a noisy mAP. This wrapper adds
``Phi(s') - Phi(s)`` to each reward, with the potential

    Phi(s) = -weight * |budget_left(s) - (1 - progress(s))|

(both fractions of the observation), 0 when the spent share of the budget matches the
elapsed share of the episode, and ``Phi = 0`` at the terminal state. The added terms
telescope: over an episode they sum to ``Phi(terminal) - Phi(s_0) = 0 - 0``, so the
episode's return is unchanged (the env's identity ``reward_scale * (final - seed val mAP)
- label_cost * queries`` still holds) and, as potential-based shaping (Ng et al., 1999),
it leaves the optimal policy as it was, while each query is told at once whether it
keeps the budget on schedule.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from wsl_gym.envs.stream_labeling import OBSERVATION_NAMES

__all__ = ["PacingShaping"]

BUDGET_LEFT = OBSERVATION_NAMES.index("budget_left")
PROGRESS = OBSERVATION_NAMES.index("progress")


def pacing_potential(obs: np.ndarray, weight: float) -> float:
    """``-weight * |budget_left - (1 - progress)|`` of an observation."""
    return -weight * abs(float(obs[BUDGET_LEFT]) - (1.0 - float(obs[PROGRESS])))


class PacingShaping(gym.Wrapper):
    """Adds ``Phi(s') - Phi(s)`` (module docstring) to a StreamLabelingEnv's rewards;
    ``info["unshaped_reward"]`` keeps the env's own. ``weight``: reward units (mAP points
    at the default ``reward_scale``) for being a whole budget off schedule."""

    def __init__(self, env: gym.Env, weight: float = 5.0) -> None:
        super().__init__(env)
        if not weight >= 0:
            raise ValueError(f"weight must be >= 0 (found {weight})")
        self.weight = float(weight)

    def _phi(self, obs: np.ndarray) -> float:
        # no budget, no schedule (budget_left reads 0 then, which is not "all spent")
        return pacing_potential(obs, self.weight) if self.env.unwrapped.budget else 0.0

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._potential = self._phi(obs)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        potential = 0.0 if terminated else self._phi(obs)
        info["unshaped_reward"] = reward
        shaped = reward + potential - self._potential
        self._potential = potential
        return obs, float(shaped), terminated, truncated, info
