"""Behaviour cloning of a paper policy as a warm start (baselines.imitation)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from sb3_contrib import MaskablePPO

import wsl_gym
from baselines.agents import TrainConfig, load_agent, train
from baselines.evaluation import run_episode
from baselines.imitation import clone, demonstrations, returns_to_go
from baselines.policies import Policy
from wsl_gym.envs import Action
from wsl_gym.envs.stream_labeling import OBSERVATION_NAMES

MAX_SCORE = OBSERVATION_NAMES.index("max_score")
ENV = {"window": 20, "budget": 6, "cross_validate": False, "allow_pseudo_label": False,
       "observation": "v1"}


class LowScoreQueries(Policy):
    """A policy of the observation alone: query a frame whose top score is below 1.2."""

    name = "low-score"

    def predict(self, obs, info):
        return int(Action.QUERY if obs[MAX_SCORE] < 1.2 else Action.SKIP)


@pytest.fixture(scope="module")
def root(tiny_features):
    return tiny_features[0].root


@pytest.fixture(scope="module")
def env(root):
    return gym.make(wsl_gym.ENV_IDS[0], scenario=root, **ENV)


def test_returns_to_go_are_the_discounted_sums_of_the_rewards_after():
    rewards = np.array([1.0, -0.5, 0.0, 2.0, 0.25])
    for gamma in (1.0, 0.9, 0.0):
        naive = [sum(gamma ** (k - t) * rewards[k] for k in range(t, len(rewards)))
                 for t in range(len(rewards))]
        np.testing.assert_allclose(returns_to_go(rewards, gamma), naive)


def test_demonstrations_record_what_the_env_applied(env):
    demos = demonstrations(LowScoreQueries(), env, episodes=3, seed=5, gamma=0.9)
    assert demos.observations.shape == (60, 18) and demos.masks.shape == (60, 3)
    queries = demos.actions == Action.QUERY
    # a query past the budget is the skip the env made of it, and is then masked
    assert queries.reshape(3, 20).sum(1).max() <= ENV["budget"]
    assert demos.masks[queries, 1].all()
    assert not demos.masks[:, 2].any()  # query-only: pseudo-label never valid
    # the undiscounted return of an episode is the sum of its rewards: at gamma 1 the
    # first return-to-go of each episode
    again = demonstrations(LowScoreQueries(), env, episodes=3, seed=5, gamma=1.0)
    assert np.isclose(again.returns.reshape(3, 20)[:, 0].mean(), again.mean_return, atol=1e-4)
    np.testing.assert_array_equal(again.actions, demos.actions)  # the same seed


def test_a_cloned_policy_acts_as_the_policy_it_cloned(env):
    policy = LowScoreQueries()
    demos = demonstrations(policy, env, episodes=20, seed=0, gamma=1.0)
    assert 0.1 < (demos.actions == Action.QUERY).mean() < 0.9, "nothing to tell apart"
    model = MaskablePPO("MlpPolicy", env, seed=0, device="cpu")
    fit = clone(model, demos, epochs=150, batch_size=64)
    assert fit["agreement"] >= 0.95
    # on episodes it never saw, its most likely action is the policy's
    fresh = demonstrations(policy, env, episodes=5, seed=99, gamma=1.0)
    picks, _ = model.predict(fresh.observations, action_masks=fresh.masks,
                             deterministic=True)
    assert (picks == fresh.actions).mean() >= 0.9
    # the critic learned the returns-to-go: better than their mean as a constant guess
    assert fit["value_mse"] < demos.returns.var()


def test_training_from_a_clone_records_the_demonstrations(root, tmp_path):
    config = TrainConfig(scenario=str(root), timesteps=64, n_envs=1, env=ENV, eval_every=64,
                         eval_episodes=1, hyperparameters={"n_steps": 64, "batch_size": 32},
                         imitate="uniform-random", imitate_episodes=2)
    record = train(config, tmp_path / "bc", progress=False)
    imitation = record["imitation"]
    assert imitation["policy"] == "uniform-random" and imitation["episodes"] == 2
    assert imitation["env_steps"] == 40 and sum(imitation["actions"]) == 40
    assert record["train_seconds"] > imitation["seconds"] > 0
    env = gym.make(wsl_gym.ENV_IDS[0], scenario=root, **ENV)
    assert run_episode(load_agent(tmp_path / "bc.zip", env), env, seed=0)["frames"] == 20


def test_imitation_needs_a_paper_policy_and_an_actor_critic():
    with pytest.raises(ValueError, match="paper policy"):
        TrainConfig(imitate="oracle")
    with pytest.raises(ValueError, match="actor-critic"):
        TrainConfig(algo="dqn", imitate="adaptive-window")
    with pytest.raises(ValueError, match="imitate_episodes"):
        TrainConfig(imitate="adaptive-window", imitate_episodes=0)
