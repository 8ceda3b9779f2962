"""PacingShaping: the shaped episode return equals the env's, step terms are Phi' - Phi."""

import gymnasium as gym
import numpy as np
import pytest

import wsl_gym
from wsl_gym.envs import Action, PacingShaping

SETTINGS = {"budget": 4, "retrain_every": 10, "window": 30, "cross_validate": False,
            "report_test": False}


@pytest.fixture(scope="module")
def env(tiny_features):
    return PacingShaping(gym.make(wsl_gym.ENV_IDS[0], scenario=tiny_features[0].root,
                                  **SETTINGS), weight=5.0)


def test_shaping_telescopes_and_each_term_is_the_potential_difference(env):
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=3)
    shaped = unshaped = 0.0
    terminated = False
    while not terminated:
        before = obs
        obs, reward, terminated, _, info = env.step(int(rng.choice([0, 0, 0, 1])))
        phi = 0.0 if terminated else -5.0 * abs(obs[9] - (1 - obs[10]))
        phi_before = -5.0 * abs(before[9] - (1 - before[10]))
        assert reward - info["unshaped_reward"] == pytest.approx(phi - phi_before, abs=1e-6)
        shaped += reward
        unshaped += info["unshaped_reward"]
    assert shaped == pytest.approx(unshaped, abs=1e-9)


def test_a_query_on_schedule_is_rewarded_and_one_ahead_of_it_is_not(env):
    env.reset(seed=0)
    for _ in range(15):  # half the episode without a query: behind schedule
        env.step(Action.SKIP)
    _, reward, _, _, info = env.step(Action.QUERY)
    assert reward - info["unshaped_reward"] > 0
    env.reset(seed=0)
    _, reward, _, _, info = env.step(Action.QUERY)  # spends 1/4 of the budget in 1/30
    assert reward - info["unshaped_reward"] < 0


def test_no_budget_no_shaping(env):
    env.reset(seed=0, options={"budget": 0})
    for _ in range(5):
        _, reward, _, _, info = env.step(Action.SKIP)
        assert reward == info["unshaped_reward"]
    with pytest.raises(ValueError, match="weight"):
        PacingShaping(env.env, weight=-1)
