"""StreamLabelingEnv.render() and the episode strip (wsl_gym.envs.rendering)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from civ_settings import FEW_TRIALS

import wsl_gym
import wsl_gym.envs.stream_labeling as stream_labeling
from wsl_gym.envs import Action
from wsl_gym.envs.rendering import episode_strip

SETTINGS = {"budget": 3, "retrain_every": 10, "window": 16, "civ": FEW_TRIALS}


@pytest.fixture(scope="module")
def root(tiny_features):
    return tiny_features[0].root


def make(root, **kwargs):
    return gym.make(wsl_gym.ENV_IDS[0], scenario=root, render_mode="rgb_array",
                    **{**SETTINGS, **kwargs})


def luminance(image: np.ndarray) -> np.ndarray:
    return image.astype(np.float64) @ np.array([0.299, 0.587, 0.114])


def caption_rows(image: np.ndarray) -> np.ndarray:
    """Rows of the caption: dark on average (< 60) yet holding bright text (> 200)."""
    y = luminance(image)
    return np.flatnonzero((y.mean(1) < 60) & ((y > 200).sum(1) >= 3))


def test_render_shows_the_frame(root):
    env = make(root)
    env.reset(seed=0)
    image = env.render()
    frame = env.unwrapped.scenario.stream[env.unwrapped._frames[0]]
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    assert image.shape[1] == max(480, frame.width)
    # the frame (upscaled) lies below the caption band
    band = image.shape[0] - round(frame.height * image.shape[1] / frame.width)
    assert band > 0 and luminance(image[:band]).mean() < 60
    env.step(Action.SKIP)
    again = make(root)
    again.reset(seed=0)
    again.step(Action.SKIP)
    assert np.array_equal(env.render(), again.render())  # deterministic


@pytest.mark.parametrize("width", [320, 250])
def test_render_upscales_narrow_frames_to_480_with_a_dark_caption(root, monkeypatch, width):
    """A frame narrower than 480 px whose width does not divide 480 (large-shift's 320 x
    240), all white like the table top: the render is >= 480 wide and its caption is
    bright text on a dark band, readable on the white frame."""
    height = width * 3 // 4
    white = np.full((height, width, 3), 255, np.uint8)
    monkeypatch.setattr(stream_labeling, "read_image", lambda path: white.copy())
    env = make(root)
    env.reset(seed=0)
    image = env.render()
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    assert image.shape[1] >= 480
    rows = caption_rows(image)
    assert len(rows) >= 20  # two lines of text
    band = image[rows.min():rows.max() + 1]
    assert luminance(band).mean() < 60
    assert (luminance(band) > 200).sum() > 300  # the text's pixels


def test_render_needs_rgb_array_mode_and_a_reset(root):
    env = make(root)
    with pytest.raises(RuntimeError):
        env.unwrapped.render()
    plain = gym.make(wsl_gym.ENV_IDS[0], scenario=root, **SETTINGS)
    plain.reset(seed=0)
    assert plain.render() is None


class Scripted:
    """Query, pseudo-label and skip by turns, with CIV on (a policy in baselines' shape)."""

    def episode_options(self):
        return {"pseudo_label": "positives", "cross_validate": True,
                "allow_pseudo_label": True}

    def reset(self, env):
        self.t = 0

    def predict(self, obs, info):
        self.t += 1
        return [Action.SKIP, Action.QUERY, Action.PSEUDO_LABEL][self.t % 3]


def test_episode_strip_tiles_frames_of_every_action(root):
    env = make(root, window=9)
    image, summary = episode_strip(env, Scripted(), seed=0, n_frames=6, columns=3,
                                   title="tiny")
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[1] <= 1600
    assert summary["steps"] == 9 and len(summary["picked"]) == 6
    assert set(summary["actions"]) >= {"QUERY", "SKIP"}
    again, _ = episode_strip(make(root, window=9), Scripted(), seed=0, n_frames=6,
                             columns=3, title="tiny")
    assert np.array_equal(image, again)
    small, _ = episode_strip(make(root, window=9), Scripted(), seed=0, n_frames=6,
                             columns=3, max_width=900)
    assert small.shape[1] <= 900


def test_episode_strip_needs_a_rendering_env(root):
    env = gym.make(wsl_gym.ENV_IDS[0], scenario=root, **SETTINGS)
    with pytest.raises(ValueError):
        episode_strip(env, Scripted())
