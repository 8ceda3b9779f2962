"""The shared evaluation loop runs the paper's policies on the real env, reproducibly."""

from __future__ import annotations

import gymnasium as gym
import pytest

import wsl_gym
from baselines.evaluation import run_episode
from baselines.policies import AdaptiveWindow, Combined, KMeans, SSPositives, Supervised


@pytest.fixture(scope="module")
def env(tiny_features):
    return gym.make(wsl_gym.ENV_IDS[0], scenario=tiny_features[0].root, budget=4,
                    retrain_every=20)


def test_supervised_keeps_the_seed(env):
    row = run_episode(Supervised(), env, seed=0)
    assert row["queries_used"] == 0 and row["map_val"] == env.unwrapped._seed_map_val
    assert row["return"] == 0.0


@pytest.mark.parametrize("make_policy", [lambda: KMeans(seed=0),
                                         lambda: Combined(AdaptiveWindow(0.5), SSPositives())])
def test_policies_spend_at_most_the_budget_and_repeat(env, make_policy):
    a = run_episode(make_policy(), env, seed=1)
    b = run_episode(make_policy(), env, seed=1)
    assert a["queries_used"] <= 4 and len(a["queried_frames"]) == a["queries_used"]
    for key in ("map_val", "map_test", "queries_used", "queried_frames", "return"):
        assert a[key] == b[key]
