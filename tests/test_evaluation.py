"""The shared evaluation loop runs the paper's policies on the real env, reproducibly."""

from __future__ import annotations

import gymnasium as gym
import pytest
from civ_settings import FEW_TRIALS

import wsl_gym
from baselines.evaluation import run_episode
from baselines.policies import AdaptiveWindow, Combined, KMeans, SSPositives, Supervised


@pytest.fixture(scope="module")
def env(tiny_features):
    return gym.make(wsl_gym.ENV_IDS[0], scenario=tiny_features[0].root, budget=4,
                    retrain_every=10, window=20, civ=FEW_TRIALS)


def test_supervised_keeps_the_seed(env):
    policy = Supervised()
    row = run_episode(policy, env, seed=0, options=policy.episode_options())
    assert row["queries_used"] == 0 and row["map_val"] == env.unwrapped._seed_map_val
    assert row["return"] == 0.0


@pytest.mark.parametrize("make_policy", [lambda: KMeans(seed=0),
                                         lambda: Combined(AdaptiveWindow(0.5), SSPositives())])
def test_policies_spend_at_most_the_budget_and_repeat(env, make_policy):
    a, b = make_policy(), make_policy()
    a = run_episode(a, env, seed=1, options=a.episode_options())  # CIV for SS policies only
    b = run_episode(b, env, seed=1, options=b.episode_options())
    assert a["queries_used"] <= 4 and len(a["queried_frames"]) == a["queries_used"]
    for key in ("map_val", "map_test", "queries_used", "queried_frames", "return"):
        assert a[key] == b[key]
