"""The in-process vector env (vector_entry_point) and its SB3 adapter: the same numbers as
separate envs, Gymnasium's autoreset modes, MaskablePPO on it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import wsl_gym
from wsl_gym.envs import SB3VecEnv, StreamLabelingVectorEnv

SETTINGS = {"budget": 4, "retrain_every": 5, "window": 12, "cross_validate": False}


@pytest.fixture(scope="module")
def root(tiny_features):
    return tiny_features[0].root


def make_vec(root, n, **kwargs):
    return gym.make_vec(wsl_gym.ENV_IDS[0], num_envs=n, vectorization_mode="vector_entry_point",
                        scenario=root, **{**SETTINGS, **kwargs})


def test_members_give_the_numbers_of_separate_envs(root):
    """Members retrain in the same steps (their val and test frames scored in one product):
    observations, rewards and test mAPs are those of separate envs, bit for bit, across
    an autoreset."""
    n = 3
    venv = make_vec(root, n)
    assert isinstance(venv.unwrapped, StreamLabelingVectorEnv)
    singles = [gym.make(wsl_gym.ENV_IDS[0], scenario=root, **SETTINGS) for _ in range(n)]
    obs, _ = venv.reset(seed=7)
    for k, env in enumerate(singles):
        np.testing.assert_array_equal(obs[k], env.reset(seed=7 + k)[0])
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(SETTINGS["window"] + 1):  # the last step autoresets every member
        masks = venv.unwrapped.action_masks()
        actions = np.array([rng.choice(np.flatnonzero(m)) for m in masks])
        obs, rewards, terminated, _, infos = venv.step(actions)
        for k, env in enumerate(singles):
            if not ends:
                o, r, t, _, info = env.step(int(actions[k]))
                np.testing.assert_array_equal(obs[k], o)
                assert rewards[k] == r and terminated[k] == t
                assert infos["map_val"][k] == info["map_val"]
                if t:
                    assert infos["map_test"][k] == info["map_test"]
        ends += int(terminated.any())
    assert ends == 1 and not terminated.any()  # NEXT_STEP: the step after the end resets
    np.testing.assert_array_equal(venv.unwrapped.action_masks()[:, 1], True)


def test_same_step_autoreset_returns_the_final_observation(root):
    venv = StreamLabelingVectorEnv(2, autoreset_mode="SameStep", scenario=root, **SETTINGS)
    venv.reset(seed=0)
    for _ in range(SETTINGS["window"]):
        obs, _, terminated, _, infos = venv.step(np.zeros(2, dtype=np.int64))
    assert terminated.all() and infos["_final_obs"].all()
    assert infos["final_info"]["queries_used"].tolist() == [0, 0]
    assert obs[:, -1].tolist() == [0.0, 0.0]  # progress of the fresh episodes
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros(3, dtype=np.int64))
    with pytest.raises(ValueError, match="num_envs"):
        StreamLabelingVectorEnv(0, scenario=root)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP


def test_sb3_adapter_trains_maskable_ppo(root):
    from sb3_contrib import MaskablePPO
    from sb3_contrib.common.maskable.utils import get_action_masks

    venv = SB3VecEnv(StreamLabelingVectorEnv(2, scenario=root, **SETTINGS))
    venv.seed(0)
    venv.reset()
    np.testing.assert_array_equal(get_action_masks(venv), venv.vector_env.action_masks())
    model = MaskablePPO("MlpPolicy", venv, n_steps=16, batch_size=16, n_epochs=1, seed=0,
                        device="cpu")
    model.learn(48)
    assert model.num_timesteps == 64
    dones = 0
    venv.reset()
    for _ in range(SETTINGS["window"]):
        _, _, done, infos = venv.step(np.zeros(2, dtype=np.int64))
        dones += int(done.sum())
    assert dones == 2 and all("terminal_observation" in i for i in infos)
