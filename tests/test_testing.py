"""wsl_gym.testing: check_stream_env passes a correct env, wrapped or driven by a policy, and
fails each kind of broken one naming the check that caught it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import wsl_gym
from baselines.policies import CoinFlip
from wsl_gym.envs import PacingShaping, StreamLabelingEnv
from wsl_gym.testing import check_stream_env

SETTINGS = {"budget": 1, "retrain_every": 4, "window": 8, "cross_validate": False,
            "report_test": False}


@pytest.fixture(scope="module")
def root(tiny_features):
    return tiny_features[0].root


def test_a_wrapped_env_under_a_policy_passes_the_fixture(root, stream_env_checker):
    def make():
        return PacingShaping(gym.make(wsl_gym.ENV_IDS[2], scenario=root, **SETTINGS))

    stream_env_checker(make(), make_env=make, seed=1, policy=CoinFlip(p=0.5, seed=0))
    assert stream_env_checker is check_stream_env


class BonusForPseudoLabels(StreamLabelingEnv):
    """Rewards pseudo-labels beyond the val mAP gain: the return is no longer the gain."""

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward + 0.01 * (int(action) == 2), terminated, truncated, info


class Jitter(StreamLabelingEnv):
    """Novelty jittered by numpy's global (unseeded) generator from the third frame on,
    past what Gymnasium's checker steps."""

    def _observe(self):
        super()._observe()
        if self._t >= 2:
            self._obs[7] = np.clip(self._obs[7] - 1e-3 * np.random.random(), 0, 1)


class Float64(StreamLabelingEnv):
    """Observations in float64 against the float32 space."""

    def reset(self, **kwargs):
        obs, info = super().reset(**kwargs)
        return obs.astype(np.float64), info

    def step(self, action):
        obs, *rest = super().step(action)
        return obs.astype(np.float64), *rest


class StaleInfoMask(StreamLabelingEnv):
    """``info["action_mask"]`` always allows a query, unlike ``action_masks()``."""

    def _info(self, gain, invalid):
        return {**super()._info(gain, invalid), "action_mask": np.ones(3, dtype=bool)}


class NeverInvalid(StreamLabelingEnv):
    """Queries past the budget are refused (skips) but not flagged."""

    def _info(self, gain, invalid):
        return super()._info(gain, False)


class Shifted(gym.ObservationWrapper):
    """``max_score`` moved past its bound (2): a wrapper, so past the checkers too."""

    def observation(self, obs):
        obs = obs.copy()
        obs[0] += 3 * (obs[-1] > 0)  # from the first step on
        return obs


@pytest.mark.parametrize(("env_class", "match"), [
    (BonusForPseudoLabels, r"reward check failed at step \d+: reward vs reward_scale"),
    (Jitter, r"determinism check failed at step 2: observation differs"),
    (Float64, r"env_checker check failed: .*not within the observation space"),
    (StaleInfoMask, r"action_mask check failed before step \d+: action_masks\(\) = "
                    r"\[True, False, True\] but info\['action_mask'\] = \[True, True, True\]"),
    (NeverInvalid, r"action_mask check failed at step \d+: action 1 with mask "
                   r"\[True, False, True\] gave info\['invalid_action'\] = False"),
], ids=lambda x: x.__name__ if isinstance(x, type) else "")
def test_broken_envs_fail_naming_the_check(root, env_class, match):
    with pytest.raises(AssertionError, match=match):
        check_stream_env(env_class(scenario=root, **SETTINGS), seed=0)


def test_a_wrapper_s_out_of_bounds_observation_fails_with_its_entry(root):
    env = Shifted(gym.make(wsl_gym.ENV_IDS[0], scenario=root, **SETTINGS))
    with pytest.raises(AssertionError, match=r"observation check failed at step 1: entries "
                                             r"\[0\] = \[.*\] are outside \[\[-2\.0\], \[2\.0\]\]"):
        check_stream_env(env)
    with pytest.raises(TypeError, match="StreamLabelingEnv"):
        check_stream_env(gym.make("CartPole-v1"))
