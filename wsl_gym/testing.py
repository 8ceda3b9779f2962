"""Checks for a user's StreamLabelingEnv: one call, or one pytest fixture.

Whoever subclasses or configures the env, wraps it, or writes a policy for it can run the
checks the project's own tests make with :func:`check_stream_env`:

```python
import gymnasium as gym

import wsl_gym  # registers the ids
from wsl_gym.testing import check_stream_env

env = gym.make("wsl_gym/StreamLabeling-v1", scenario="tiny", budget=3, window=12,
               retrain_every=10, cross_validate=False)
check_stream_env(env, seed=0)  # AssertionError naming the failed check and the step
```

The checks, each named in the message of the ``AssertionError`` it raises:

- ``env_checker``: Gymnasium's ``check_env`` on ``env.unwrapped`` (the render check
  included); any warning it emits fails.
- ``sb3_env_checker``: Stable-Baselines3's ``check_env`` on ``env.unwrapped``; any
  warning fails.
- ``observation``: every observation of the rollout (through ``env``'s wrappers) has
  the space's dtype and shape, and is finite and inside its bounds.
- ``reward``: each step's reward is ``reward_scale * info["ap_gain"] - label_cost`` per
  counted query (``info["unshaped_reward"]`` where a wrapper such as
  :class:`~wsl_gym.envs.PacingShaping` keeps it), and the sum of a named
  ``info["rewards"]`` where there is one; the return so far is always
  ``reward_scale * (map_val - map_val at reset) - label_cost * queries_used``, the
  env's documented identity, and at the episode's end also the return as wrapped.
- ``action_mask``: ``action_masks()`` is a method returning a bool array of
  ``(action_space.n,)``, skip (0) always valid, equal to the previous step's
  ``info["action_mask"]``, and a step flags ``info["invalid_action"]`` exactly when its
  action was masked.
- ``determinism``: a twin env, reset with the same seed and given the same actions, gives
  the same observations, rewards, flags and infos (bit for bit).
- ``pickle``: ``pickle`` and ``copy.deepcopy`` clones of the twin taken mid-episode step on
  exactly as the original did.

In pytest, enable the ``stream_env_checker`` fixture (which is :func:`check_stream_env`)
with ``pytest_plugins = ["wsl_gym.testing"]`` in the root ``conftest.py``.
"""

from __future__ import annotations

import contextlib
import copy
import inspect
import math
import pickle
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env as gym_check_env
from gymnasium.utils.passive_env_checker import env_render_passive_checker

from wsl_gym.envs.stream_labeling import Action, StreamLabelingEnv

__all__ = ["CHECKS", "StreamPolicy", "check_stream_env", "stream_env_checker"]

CHECKS = ("env_checker", "sb3_env_checker", "observation", "reward", "action_mask",
          "determinism", "pickle")
"""The names of :func:`check_stream_env`'s checks, as its failures name them."""

PICKLE_STEPS = 3
"""Steps the pickled and deep-copied clones take after the copy, compared to the original."""

_EXPECTED_WARNINGS = (r".*The environment wsl_gym/StreamLabeling\w*-v[01] is out of date",)
"""Warnings the env checkers may emit without failing (v0 and v1 are supported ids)."""


class StreamPolicy(Protocol):
    """The project's policy contract (:mod:`baselines.policies`)."""

    def reset(self, env: gym.Env) -> None: ...

    def predict(self, obs: np.ndarray, info: dict) -> Any: ...


@dataclass
class _Rollout:
    """An episode's record: index 0 is the reset (reward ``None``), ``t`` the ``t``-th step."""

    options: dict | None
    actions: list[Any] = field(default_factory=list)
    steps: list[tuple[np.ndarray, float | None, bool, bool, dict]] = field(default_factory=list)


def check_stream_env(env: gym.Env, *, make_env: Callable[[], gym.Env] | None = None,
                     seed: int = 0, steps: int = 40, policy: StreamPolicy | None = None
                     ) -> None:
    """Run the project's env checks (module docstring) on ``env``.

    Args:
        env: A :class:`~wsl_gym.envs.StreamLabelingEnv` (a subclass, or either wrapped),
            e.g. from ``gym.make``. It is reset and stepped.
        make_env: Builds a twin of ``env`` for the determinism and pickle checks. Without
            it the twin is ``gym.make(env.spec)`` (where ``env`` has a spec that
            ``gym.make`` can rebuild, its wrappers included), else ``copy.deepcopy(env)``
            before the rollout.
        seed: The episode's seed (and the random actions').
        steps: At most this many steps (fewer when the episode ends first).
        policy: Chooses the actions (``policy.reset(env)`` after each reset, then
            ``policy.predict(obs, info)``; ``policy.episode_options()``, where it has one,
            are the reset's options) instead of uniformly random ones, masked ones included.

    Raises:
        AssertionError: A check failed; the message names it (one of :data:`CHECKS`) and
            where (the step, the info key). Errors the env raises get a note naming the
            check they came up in.
    """
    if not isinstance(env.unwrapped, StreamLabelingEnv):
        raise TypeError(f"check_stream_env checks StreamLabelingEnvs (found "
                        f"{type(env.unwrapped).__name__})")
    spec = env.spec
    if make_env is None and (spec is None or any(w.kwargs is None
                                                 for w in spec.additional_wrappers)):
        fresh = copy.deepcopy(env)  # before the checks step it
        make_env = lambda: fresh  # noqa: E731
    elif make_env is None:
        make_env = lambda: gym.make(spec)  # noqa: E731
    _env_checkers(env.unwrapped)
    options = policy.episode_options() if hasattr(policy, "episode_options") else None
    record = _rollout(env, seed, steps, options, policy=policy)
    twin = make_env()
    clone_at = max(0, min(len(record.actions) - PICKLE_STEPS, len(record.actions) // 2))
    clones = _rollout(twin, seed, steps, options, replay=record, clone_at=clone_at)
    for name, clone in clones:
        _replay_from(clone, record, clone_at, name)


@contextlib.contextmanager
def _checking(check: str, where: str = "") -> Iterator[None]:
    """Name ``check`` (and ``where``) in the AssertionError of the block, or in a note on
    any other error it raises."""
    at = f" {where}" if where else ""
    try:
        yield
    except AssertionError as e:
        raise AssertionError(f"check_stream_env: {check} check failed{at}: {e}") from e
    except Exception as e:
        e.add_note(f"check_stream_env: raised in the {check} check{at}")
        raise


@contextlib.contextmanager
def _no_warnings(check: str) -> Iterator[None]:
    """Fail ``check`` if its block emits a warning (other than the expected ones)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for message in _EXPECTED_WARNINGS:
            warnings.filterwarnings("ignore", message=message, category=DeprecationWarning)
        yield
    if caught:
        lines = "\n".join(f"  {w.category.__name__}: {w.message}" for w in caught)
        raise AssertionError(f"check_stream_env: {check} check failed: it warned\n{lines}")


def _env_checkers(base: gym.Env) -> None:
    """Gymnasium's and SB3's checkers on the unwrapped env."""
    with _no_warnings("env_checker"), _checking("env_checker"):
        # without a spec, Gymnasium can only render the env's own render_mode (and warns)
        gym_check_env(base, skip_render_check=base.spec is None)
        if base.spec is None and base.render_mode is not None:
            env_render_passive_checker(base)
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with _no_warnings("sb3_env_checker"), _checking("sb3_env_checker"):
        sb3_check_env(base, warn=True)


def _rollout(env: gym.Env, seed: int, steps: int, options: dict | None, *,
             policy: StreamPolicy | None = None, replay: _Rollout | None = None,
             clone_at: int = 0) -> Any:
    """Without ``replay``: an episode of ``env`` under the per-step checks, its record
    returned. With it: ``replay``'s actions, each step compared to ``replay``'s, and the
    ``(name, clone)`` pairs of ``env`` pickled and deep-copied after ``clone_at`` steps."""
    record, clones = _Rollout(options), []
    obs, info = env.reset(seed=seed, options=options)
    record.steps.append((obs, None, False, False, info))
    if replay is not None:
        _compare(replay.steps[0], record.steps[0], "determinism", "at reset")
    else:
        _check_observation(env, obs, "at reset")
        if policy is not None:
            policy.reset(env)
        env.action_space.seed(seed)
        base = env.unwrapped
        scale, cost = base.config.reward_scale, base.config.label_cost
        map_0, total, unshaped_total = info["map_val"], 0.0, 0.0
    for t in range(1, (steps if replay is None else len(replay.actions)) + 1):
        if replay is not None:
            action = replay.actions[t - 1]
            if t - 1 == clone_at:
                with _checking("pickle", f"at step {clone_at}"):
                    clones = [("pickle", pickle.loads(pickle.dumps(env))),
                              ("deepcopy", copy.deepcopy(env))]
        else:
            mask = _check_mask(env, info, f"before step {t}")
            action = env.action_space.sample() if policy is None else policy.predict(obs, info)
        queries = info["queries_used"]
        obs, reward, terminated, truncated, info = env.step(action)
        record.actions.append(action)
        record.steps.append((obs, reward, terminated, truncated, info))
        where = f"at step {t}"
        if replay is not None:
            _compare(replay.steps[t], record.steps[t], "determinism", where)
            continue
        _check_observation(env, obs, where)
        with _checking("action_mask", where):
            assert info["invalid_action"] == (not mask[int(action)]), (
                f"action {int(action)} with mask {mask.tolist()} gave "
                f"info['invalid_action'] = {info['invalid_action']}")
        unshaped = info.get("unshaped_reward", reward)
        total, unshaped_total = total + reward, unshaped_total + unshaped
        with _checking("reward", where):
            if "rewards" in info:
                _close(reward, sum(info["rewards"].values()), scale,
                       "reward vs the sum of info['rewards']")
            _close(unshaped, scale * info["ap_gain"] - cost * (info["queries_used"] - queries),
                   scale, "reward vs reward_scale * info['ap_gain'] - label_cost * queries")
            gain = scale * (info["map_val"] - map_0) - cost * info["queries_used"]
            _close(unshaped_total, gain, scale, "return so far vs reward_scale * "
                   "(info['map_val'] - map_val at reset) - label_cost * info['queries_used']")
            if terminated:
                _close(total, gain, scale, "episode return vs reward_scale * (final "
                       "info['map_val'] - map_val at reset) - label_cost * queries")
        if terminated or truncated:
            break
    return record if replay is None else clones


def _replay_from(clone: gym.Env, record: _Rollout, start: int, name: str) -> None:
    """Step ``clone`` (a copy after ``start`` steps) on, comparing it to ``record``."""
    for t in range(start + 1, min(start + PICKLE_STEPS, len(record.actions)) + 1):
        got = clone.step(record.actions[t - 1])
        _compare(record.steps[t], got, "pickle", f"of the {name} clone at step {t}")


def _check_observation(env: gym.Env, obs: Any, where: str) -> None:
    space = env.observation_space
    with _checking("observation", where):
        assert isinstance(obs, np.ndarray), f"observation is a {type(obs).__name__}"
        assert obs.dtype == space.dtype, f"dtype {obs.dtype}, the space's is {space.dtype}"
        assert obs.shape == space.shape, f"shape {obs.shape}, the space's is {space.shape}"
        outside = np.flatnonzero(~np.isfinite(obs) | (obs < space.low) | (obs > space.high))
        assert not len(outside), (
            f"entries {outside.tolist()} = {obs[outside].tolist()} are outside "
            f"[{space.low[outside].tolist()}, {space.high[outside].tolist()}]")


def _check_mask(env: gym.Env, info: dict, where: str) -> np.ndarray:
    """The mask ``action_masks()`` gives now, checked."""
    with _checking("action_mask", where):
        method = env.get_wrapper_attr("action_masks")
        assert inspect.ismethod(method), (
            f"action_masks must be a method (found a {type(method).__name__})")
        mask = method()
        n = env.action_space.n
        assert isinstance(mask, np.ndarray) and mask.dtype == bool and mask.shape == (n,), (
            f"action_masks() must return a bool array of shape ({n},) (found {mask!r})")
        assert mask[Action.SKIP], f"skip must always be valid (mask {mask.tolist()})"
        assert np.array_equal(mask, info["action_mask"]), (
            f"action_masks() = {mask.tolist()} but info['action_mask'] = "
            f"{np.asarray(info['action_mask']).tolist()}")
    return mask


def _close(got: float, expected: float, scale: float, what: str) -> None:
    assert math.isclose(got, expected, rel_tol=1e-9, abs_tol=1e-9 * max(1.0, abs(scale))), (
        f"{what}: {got!r} != {expected!r}")


_STEP_NAMES = ("observation", "reward", "terminated", "truncated", "info")


def _compare(a: Sequence[Any], b: Sequence[Any], check: str, where: str) -> None:
    """Two steps' ``(obs, reward, terminated, truncated, info)``, the same bits."""
    with _checking(check, where):
        for name, x, y in zip(_STEP_NAMES, a, b, strict=True):
            _same(x, y, name)


def _same(x: Any, y: Any, key: str) -> None:
    if isinstance(x, dict) and isinstance(y, dict):
        assert x.keys() == y.keys(), f"{key} keys differ: {sorted(x.keys() ^ y.keys())}"
        for k in x:
            _same(x[k], y[k], f"{key}[{k!r}]")
    elif isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), (
            f"{key} differs: {x!r} vs {y!r}")
    else:
        assert x == y or (x != x and y != y), f"{key} differs: {x!r} vs {y!r}"


try:
    import pytest
except ImportError:  # pytest is a dev dependency: check_stream_env works without it
    pass
else:
    @pytest.fixture
    def stream_env_checker() -> Callable[..., None]:
        """:func:`check_stream_env`, as a fixture: ``stream_env_checker(env, ...)``. Enable
        it with ``pytest_plugins = ["wsl_gym.testing"]`` in the root ``conftest.py``."""
        return check_stream_env
