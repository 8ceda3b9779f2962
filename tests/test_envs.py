"""StreamLabelingEnv under check_env, SB3, determinism, pickling and bad input (rendering:
test_rendering.py)."""

from __future__ import annotations

import functools
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch
from civ_settings import FEW_TRIALS
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import wsl_gym
from wsl_gym.envs import Action, StreamLabelingEnv
from wsl_gym.envs.stream_labeling import OBSERVATION_NAMES, V1_NAMES
from wsl_gym.testing import check_stream_env

SETTINGS = {"budget": 5, "retrain_every": 10, "window": 30, "civ": FEW_TRIALS}


@pytest.fixture(scope="module")
def root(tiny_features):
    return tiny_features[0].root


def make(root, **kwargs):
    return gym.make(wsl_gym.ENV_IDS[0], scenario=root, **{**SETTINGS, **kwargs})


def rollout(env, actions, seed=0):
    obs, info = env.reset(seed=seed)
    out = [(obs, 0.0, info)]
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        out.append((obs, reward, info))
        if terminated or truncated:
            break
    return out


@pytest.mark.parametrize("env_id", wsl_gym.ENV_IDS, ids=lambda i: i.removeprefix("wsl_gym/"))
def test_registered_ids_pass_check_stream_env(env_id, root):
    """Both checkers, the reward identity (at a label cost and scale of their own), masks,
    determinism (a twin from the spec) and pickling, over random actions; v0's with CIV: a
    retrain at frame 10, CIV by both models (the others without, for time). Every reset
    plays the same 12 frames, so the checkers' resets reuse CIV's stitched images."""
    env = gym.make(env_id, scenario=root, **{**SETTINGS, "budget": 3, "window": 12,
                                             "stream_range": (0, 12), "label_cost": 0.3,
                                             "reward_scale": 10.0,
                                             "cross_validate": env_id == wsl_gym.ENV_IDS[0]})
    check_stream_env(env, seed=3)
    assert env.observation_space.dtype == np.float32


def test_detections_are_those_of_the_current_model(root):
    """The env predicts a retrain interval's frames in one batch (the seed's once for all
    episodes): each step's detections are the current model's of that frame, bit for bit."""
    env = make(root, cross_validate=False).unwrapped
    rng = np.random.default_rng(0)
    for seed in (0, 1):
        env.reset(seed=seed)
        terminated = False
        while not terminated:
            now = env.detector.predict(env._stream, int(env._frames[env._t]))
            for key in ("boxes", "scores", "labels", "rois"):
                np.testing.assert_array_equal(getattr(env._detections, key), getattr(now, key))
            _, _, terminated, _, _ = env.step(int(rng.choice(np.flatnonzero(env.action_masks()))))


def test_episode_end_reports_the_test_map_within_the_budget(root):
    """(The rewards' identity is check_stream_env's, above.)"""
    env = make(root, label_cost=0.3, reward_scale=10.0, cross_validate=False)
    rng = np.random.default_rng(0)
    _, info = env.reset(seed=1)
    terminated = False
    while not terminated:
        _, _, terminated, _, info = env.step(int(rng.integers(3)))
    assert 0.0 <= info["map_test"] <= 1.0
    assert info["queries_used"] <= SETTINGS["budget"]


def test_an_env_that_never_reports_test_map_never_computes_the_seed_s_test_rows(
        root, tmp_path):
    fresh = shutil.copytree(root, tmp_path / "tiny",  # no seed caches: made here
                            ignore=lambda _, names: [n for n in names if n.startswith("seed-")])
    test_rows = lambda: list((fresh / "features").glob("seed-detector-*.test.*.npy"))  # noqa: E731
    for report_test in (False, True):
        env = make(fresh, report_test=report_test, cross_validate=False)
        env.reset(seed=0)
        terminated = False
        while not terminated:
            _, _, terminated, _, info = env.step(Action.SKIP)
        assert ("map_test" in info) is report_test
        assert bool(test_rows()) is report_test


def test_info_carries_the_next_action_mask(root):
    env = make(root, budget=2)
    _, info = env.reset(seed=0)
    np.testing.assert_array_equal(info["action_mask"], [True, True, True])
    for _ in range(2):
        _, _, _, _, info = env.step(Action.QUERY)
    np.testing.assert_array_equal(info["action_mask"], env.unwrapped.action_masks())
    np.testing.assert_array_equal(info["action_mask"], [True, False, True])


def test_budget_masks_and_invalid_queries(root):
    env = make(root, budget=2)
    env.reset(seed=0)
    u = env.unwrapped
    assert u.action_masks().tolist() == [True, True, True]
    for _ in range(2):
        _, reward, _, _, info = env.step(Action.QUERY)
        assert not info["invalid_action"]
    assert u.action_masks().tolist() == [True, False, True]
    _, _, _, _, info = env.step(Action.QUERY)
    assert info["invalid_action"] and info["queries_used"] == 2 and info["budget_left"] == 0


def test_query_only_masks_pseudo_label_and_treats_it_as_skip(root):
    env = make(root, allow_pseudo_label=False, cross_validate=False, report_test=False)
    env.reset(seed=0)
    u = env.unwrapped
    assert u.action_masks().tolist() == [True, True, False]
    n_rows = u.detector.n_rows_
    for _ in range(3):
        _, _, _, _, info = env.step(Action.PSEUDO_LABEL)
        assert info["invalid_action"] and info["pseudo_labeled"] == 0
    assert u.detector.n_rows_ == n_rows and not u.detector._pending_rows
    terminated = False
    while not terminated:
        _, _, terminated, _, info = env.step(Action.SKIP)
    assert "map_test" not in info  # report_test off
    env.reset(seed=0, options={"allow_pseudo_label": True})
    assert u.action_masks().tolist() == [True, True, True]


def test_reset_options_set_this_episode_only(root):
    env = make(root, budget=2)
    u = env.unwrapped
    _, info = env.reset(seed=0, options={"budget": 4, "cross_validate": False})
    assert u.budget == 4 and info["budget_left"] == 4
    for _ in range(4):
        obs, _, _, _, info = env.step(Action.QUERY)
        assert not info["invalid_action"] and obs[4] == obs[5] == 0  # no CIV
    assert u.action_masks().tolist() == [True, False, True]
    _, info = env.reset(seed=0)
    assert u.budget == 2 and info["budget_left"] == 2
    with pytest.raises(ValueError, match="budget"):
        env.reset(seed=0, options={"budget": -1})
    with pytest.raises(ValueError, match="pseudo_label"):
        env.reset(seed=0, options={"pseudo_label": "some"})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(seed=0, options={"windw": 3})


def test_stream_range_keeps_every_window_inside_it(root):
    env = make(root, window=10, stream_range=(40, 60), cross_validate=False)
    for seed in range(8):
        _, info = env.reset(seed=seed)
        frames = env.unwrapped._frames
        assert frames[0] >= 40 and frames[-1] < 60 and len(frames) == 10
        assert info["frame_index"] == frames[0]
    with pytest.raises(ValueError, match=r"options\['start'\] must be in \[40, 50\]"):
        env.reset(seed=0, options={"start": 30})
    with pytest.raises(ValueError, match="stream_range"):
        make(root, stream_range=(20, 10))
    with pytest.raises(ValueError, match="goes past"):
        make(root, stream_range=(0, 61))


def test_bad_actions_raise(root):
    env = make(root)
    env.reset(seed=0)
    for bad in (3, -1, 1.5, "1", np.array([0, 1])):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    env.step(np.int64(0))  # numpy integers are fine


def test_bad_scenarios_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        gym.make(wsl_gym.ENV_IDS[0], scenario=tmp_path / "nowhere")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "scenario.json").write_text("{not json")
    with pytest.raises(Exception, match="scenario.json"):
        gym.make(wsl_gym.ENV_IDS[0], scenario=broken)
    with pytest.raises(TypeError, match="unknown StreamLabelingEnv settings"):
        gym.make(wsl_gym.ENV_IDS[0], scenario=tmp_path, bugdet=3)
    for device in ("gpu0", "tpu", *(() if torch.cuda.is_available() else ("cuda",))):
        with pytest.raises(ValueError, match="device"):
            gym.make(wsl_gym.ENV_IDS[0], scenario=tmp_path, device=device)


def test_vectorised_envs(root):
    factory = functools.partial(make, root, cross_validate=False)
    for vec in (DummyVecEnv([factory, factory]),
                SubprocVecEnv([factory, factory], start_method="forkserver")):
        vec.seed(0)
        obs = vec.reset()
        assert obs.shape == (2, 11)
        for _ in range(12):
            obs, rewards, dones, infos = vec.step(np.array([0, 2]))
        assert np.isfinite(rewards).all()
        masks = vec.env_method("action_masks")
        assert len(masks) == 2
        vec.close()


def test_pool_is_read_only_and_covers_the_stream(root):
    env = make(root).unwrapped
    pool = env.pool()
    assert len(pool.seed_max_scores) == len(env.scenario.stream)
    with pytest.raises(ValueError):
        pool.image_features[0, 0] = 1.0


def test_query_teaches_the_detector(root):
    """Querying every frame of the window ends above the seed (the oracle direction)."""
    env = make(root, budget=30, retrain_every=30, label_cost=0.0, cross_validate=False)
    env.reset(seed=0, options={"start": 0})
    total, terminated = 0.0, False
    while not terminated:
        _, reward, terminated, _, info = env.step(Action.QUERY)
        total += reward
    assert info["map_val"] > env.unwrapped._seed_map_val
    assert total > 0
    assert isinstance(env.unwrapped, StreamLabelingEnv)


def _iou(a, b):
    """IoU of two xyxy boxes, VOC inclusive pixels (a naive reference)."""
    w = min(a[2], b[2]) - max(a[0], b[0]) + 1
    h = min(a[3], b[3]) - max(a[1], b[1]) + 1
    inter = max(w, 0) * max(h, 0)
    area = (a[2] - a[0] + 1) * (a[3] - a[1] + 1) + (b[2] - b[0] + 1) * (b[3] - b[1] + 1)
    return inter / (area - inter)


def test_pseudo_label_diagnostics_count_correct_boxes_and_objects(root):
    """info's pseudo-label precision counts agree with a loop over the boxes each
    pseudo-label added and the frames' hidden ground truth."""
    env = make(root, cross_validate=False, score_threshold=-1.0, window=12)
    base = env.unwrapped
    env.reset(seed=0, options={"start": 0})
    boxes = correct = objects = 0
    terminated = False
    while not terminated:
        d, frame = base._detections, base._stream.frames[base._t]
        keep = d.scores >= -1.0
        _, _, terminated, _, info = env.step(Action.PSEUDO_LABEL)
        if keep.any():
            boxes += int(keep.sum())
            objects += len(frame.boxes)
            correct += sum(any(_iou(b, g) > 0.5 and c == k
                               for g, k in zip(frame.boxes, frame.labels, strict=True))
                           for b, c in zip(d.boxes[keep], d.labels[keep], strict=True))
    assert boxes > 0 and 0 < correct < boxes
    assert (info["pseudo_boxes"], info["pseudo_boxes_correct"], info["pseudo_objects"]) == (
        boxes, correct, objects)
    assert set(info["test_errors"]) >= {"correct", "background", "n_boxes"}


def test_pseudo_label_negatives_on_and_near_objects_against_a_loop(root):
    env = make(root, cross_validate=False, score_threshold=-1.0, window=12, pseudo_label="all")
    base = env.unwrapped
    env.reset(seed=0, options={"start": 0})
    on = near = total = labeled = 0
    terminated = False
    while not terminated:
        i = int(base._frames[base._t])
        _, _, terminated, _, info = env.step(Action.PSEUDO_LABEL)
        if info["pseudo_labeled"] == labeled:  # nothing confident: nothing added
            continue
        labeled = info["pseudo_labeled"]
        frame, added = base._stream.frames[i], base.detector.last_added_negatives_
        for roi in added:
            best = max((_iou(base._stream.proposals(i)[0][roi], g) for g in frame.boxes),
                       default=0.0)
            on, near = on + (best >= 0.5), near + (0.1 <= best < 0.5)
        total += len(added)
    assert total > 0 and near > 0
    assert (info["pseudo_negatives"], info["pseudo_negatives_on_objects"],
            info["pseudo_negatives_near_objects"]) == (total, on, near)


def test_observation_v1_extends_v0_with_coverage_entries_as_a_replay_gives(root):
    """v1's first 11 entries are v0's; entries 11-17 follow a loop over the episode's
    added frames (the human's non-difficult boxes, or the confident detections), its
    retrains and its budget."""
    actions = [1, 2, 0, 2, 1, 0, 0, 2, 1, 2, 0, 1] * 3
    settings = {"cross_validate": False, "score_threshold": -0.5}
    v0 = rollout(make(root, **settings), actions, seed=4)
    env = gym.make("wsl_gym/StreamLabeling-v1", scenario=root, **{**SETTINGS, **settings})
    base = env.unwrapped
    assert env.observation_space.shape == (len(OBSERVATION_NAMES) + len(V1_NAMES),) == (18,)
    obs, info = env.reset(seed=4)
    length, every, budget = len(base._frames), SETTINGS["retrain_every"], SETTINGS["budget"]
    counts, added, pending, last_gain = np.zeros(4), [], False, 0.0
    for t, action in enumerate(actions):
        np.testing.assert_array_equal(obs[:11], v0[t][0])
        d, frame = base._detections, base._stream.frames[int(base._frames[t])]
        top = np.minimum(counts[d.labels[:5]] / 10, 1.0)
        x = base._image_features[info["frame_index"]].astype(np.float64)
        novelty = 1.0
        if added:
            features = base._image_features[added].astype(np.float64)
            novelty -= (features @ x / (np.linalg.norm(features, axis=1)
                                        * np.linalg.norm(x))).max()
        expected = [top[0] if len(top) else 0.0, top.mean() if len(top) else 0.0,
                    (counts > 0).mean(), novelty, np.clip(10 * last_gain, -1, 1),
                    base._queries / budget - t / length,
                    (min(length, (t // every + 1) * every) - t) / every]
        np.testing.assert_allclose(obs[11:], expected, atol=1e-5)
        queried = action == 1 and info["budget_left"] > 0
        confident = d.labels[d.scores >= -0.5]
        if queried:
            counts += np.bincount(frame.labels[~frame.difficult], minlength=4)
        elif action == 2 and len(confident):
            counts += np.bincount(confident, minlength=4)
        if queried or (action == 2 and len(confident)):
            added.append(info["frame_index"])
            pending = True
        obs, reward, terminated, _, info = env.step(action)
        if pending and (t + 1) % every == 0:
            last_gain, pending = info["ap_gain"], False
        if terminated:
            break
    assert len(added) > 3 and last_gain != 0.0 and (counts > 0).all()


def test_budgets_draw_each_episode_s_budget_and_v2_shows_it(root):
    """With ``budgets``, each episode's budget is one of them, drawn from the episode's
    seed after its window (the same windows as without); ``options["budget"]`` still fixes
    it; v2's last two entries are the budget and the queries left, / 100, after v1's 18."""
    plain = make(root, observation="v1")
    env = gym.make("wsl_gym/StreamLabeling-v2", scenario=root,
                   **{**SETTINGS, "budgets": [2, 7]})
    assert env.observation_space.shape == (20,)
    drawn = set()
    for seed in range(8):
        obs, info = env.reset(seed=seed)
        plain_obs, plain_info = plain.reset(seed=seed)
        budget = env.unwrapped.budget
        drawn.add(budget)
        assert info["frame_index"] == plain_info["frame_index"]  # the same window
        assert env.unwrapped.action_masks()[1] and info["budget_left"] == budget
        np.testing.assert_allclose(obs[18:], [budget / 100, budget / 100])
        np.testing.assert_array_equal(obs[:11], plain_obs[:11])
        env.reset(seed=seed)
        assert env.unwrapped.budget == budget  # the seed's draw
    assert drawn == {2, 7}
    obs, _ = env.reset(seed=0, options={"budget": 30})
    assert env.unwrapped.budget == 30
    obs, *_ = env.step(Action.QUERY)
    np.testing.assert_allclose(obs[18:], [0.30, 0.29], atol=1e-6)
    for bad in ([], [3, -1], [2.5]):
        with pytest.raises(ValueError, match="budgets must be integers >= 0"):
            make(root, budgets=bad)
