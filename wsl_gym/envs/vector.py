"""Several StreamLabelingEnvs in one process over one loaded scenario, stepped together.

:class:`StreamLabelingVectorEnv` is the ``vector_entry_point`` of the registered ids::

    envs = gym.make_vec("wsl_gym/StreamLabeling-v0", num_envs=4,
                        vectorization_mode="vector_entry_point", window=300, budget=10)

Its members share the banks of kernel rows, the seed and its detections, and the CIV
caches (one copy in memory, not one per process). What they cannot share, each model's
coefficients, they still use together: when several members retrain in the same step,
their val frames are scored in one product (the kernel rows read once for all models),
and so are the test frames of those that end an episode then. Each model's numbers are
the same bits as in a separate env (a column block of a product is summed as its own
product). The rest of a step (refinement, NMS, CIV, the observation) runs member by
member. :class:`SB3VecEnv` adapts it to Stable-Baselines3's ``VecEnv`` (with
``action_masks`` for MaskablePPO).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.spaces import Discrete
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from stable_baselines3.common.vec_env import VecEnv

from wsl_gym.detector.online import predict_stacked_together
from wsl_gym.envs.stream_labeling import StreamLabelingEnv
from wsl_gym.metrics.voc import evaluate_stacked

__all__ = ["SB3VecEnv", "StreamLabelingVectorEnv"]


class StreamLabelingVectorEnv(VectorEnv):
    """``num_envs`` :class:`~wsl_gym.envs.StreamLabelingEnv` members over one scenario
    (module docstring); ``settings`` are theirs (``scenario``, ``budget``, ...).

    Member ``k`` is seeded ``seed + k`` by ``reset(seed=seed)``. ``autoreset_mode``:
    Gymnasium's ``NEXT_STEP`` (default: the step after an episode's last one resets that
    member and ignores its action) or ``SAME_STEP`` (the last step resets it at once and
    returns the final observation and info under ``infos["final_obs"]`` and
    ``infos["final_info"]``). ``action_masks()``: ``(num_envs, 3)`` bool.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 2, autoreset_mode: AutoresetMode | str =
                 AutoresetMode.NEXT_STEP, **settings: Any) -> None:
        if not (isinstance(num_envs, int | np.integer) and num_envs >= 1):
            raise ValueError(f"num_envs must be an integer >= 1 (found {num_envs!r})")
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        if self.autoreset_mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(f"autoreset_mode must be NEXT_STEP or SAME_STEP (found "
                             f"{self.autoreset_mode})")
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        settings.pop("max_episode_steps", None)  # episodes end with their window
        first = StreamLabelingEnv(**settings)
        self.envs = [first] + [first._sibling() for _ in range(int(num_envs) - 1)]
        self.num_envs = int(num_envs)
        self.single_observation_space = first.observation_space
        self.single_action_space = first.action_space
        self.observation_space = batch_space(first.observation_space, self.num_envs)
        self.action_space = batch_space(first.action_space, self.num_envs)
        self._ended = np.zeros(self.num_envs, dtype=bool)

    def reset(self, *, seed: int | Sequence[int | None] | None = None,
              options: dict | None = None) -> tuple[np.ndarray, dict]:
        if seed is None or isinstance(seed, int | np.integer):
            seeds = [None if seed is None else int(seed) + k for k in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset got {len(seeds)} seeds for {self.num_envs} envs")
        if seed is not None:
            self._np_random, self._np_random_seed = None, None
        infos: dict = {}
        obs = []
        for k, (env, s) in enumerate(zip(self.envs, seeds, strict=True)):
            o, info = env.reset(seed=s, options=options)
            obs.append(o)
            infos = self._add_info(infos, info, k)
        self._ended[:] = False
        return np.stack(obs), infos

    def action_masks(self) -> np.ndarray:
        """Valid actions of every member now, ``(num_envs, 3)`` bool."""
        return np.stack([env.action_masks() for env in self.envs])

    def step_members(self, actions: np.ndarray, active: np.ndarray
                     ) -> list[tuple[np.ndarray, float, bool, bool, dict] | None]:
        """One :meth:`StreamLabelingEnv.step` of each ``active`` member, their val and
        test scoring done together; ``None`` for the others."""
        retrained = [bool(a) and env._act(action)
                     for env, action, a in zip(self.envs, actions, active, strict=True)]
        maps = dict(zip(np.flatnonzero(retrained).tolist(), (
            evaluate_stacked(det, self.envs[0]._val.annotations).map
            for det in predict_stacked_together(
                [env.detector for env, r in zip(self.envs, retrained, strict=True) if r],
                self.envs[0]._val)), strict=True))
        reporting = [k for k in np.flatnonzero(active) if self.envs[k]._wants_test_report()]
        tests = dict(zip(reporting, predict_stacked_together(
            [self.envs[k].detector for k in reporting], self.envs[0]._test), strict=True))
        return [env._finish(maps.get(k), tests.get(k)) if active[k] else None
                for k, env in enumerate(self.envs)]

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs,):
            raise ValueError(f"actions must have shape ({self.num_envs},) (found "
                             f"{actions.shape})")
        active = ~self._ended if self.autoreset_mode == AutoresetMode.NEXT_STEP \
            else np.ones(self.num_envs, dtype=bool)
        results = self.step_members(actions, active)
        obs = np.zeros((self.num_envs, *self.single_observation_space.shape), np.float32)
        rewards = np.zeros(self.num_envs)
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.zeros(self.num_envs, dtype=bool)
        infos: dict = {}
        for k, (env, result) in enumerate(zip(self.envs, results, strict=True)):
            if result is None:  # NEXT_STEP: this member ended last step, it resets now
                obs[k], info = env.reset()
            else:
                obs[k], rewards[k], terminated[k], truncated[k], info = result
                if terminated[k] and self.autoreset_mode == AutoresetMode.SAME_STEP:
                    final_obs, final_info = obs[k].copy(), info
                    obs[k], info = env.reset()
                    info = {**info, "final_obs": final_obs, "final_info": final_info}
            infos = self._add_info(infos, info, k)
        self._ended = terminated | truncated
        return obs, rewards, terminated, truncated, infos


class SB3VecEnv(VecEnv):
    """:class:`StreamLabelingVectorEnv` as a Stable-Baselines3 ``VecEnv``: SB3's
    same-step autoreset (the final observation in ``info["terminal_observation"]``) and
    ``env_method("action_masks")`` for MaskablePPO, without crossing a process."""

    def __init__(self, vector_env: StreamLabelingVectorEnv) -> None:
        self.vector_env = vector_env
        super().__init__(vector_env.num_envs, vector_env.single_observation_space,
                         vector_env.single_action_space)
        if not isinstance(self.action_space, Discrete):
            raise TypeError("SB3VecEnv needs a Discrete action space")
        self._seeds: list[int | None] = [None] * self.num_envs
        self._actions = np.zeros(self.num_envs, dtype=np.int64)

    def reset(self) -> np.ndarray:
        obs = []
        for k, env in enumerate(self.vector_env.envs):
            o, self.reset_infos[k] = env.reset(seed=self._seeds[k])
            obs.append(o)
        self._seeds = [None] * self.num_envs
        return np.stack(obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs)

    def step_wait(self):
        results = self.vector_env.step_members(self._actions,
                                               np.ones(self.num_envs, dtype=bool))
        obs, rewards, dones, infos = [], [], [], []
        for k, (env, (o, r, term, trunc, info)) in enumerate(
                zip(self.vector_env.envs, results, strict=True)):
            done = term or trunc
            info["TimeLimit.truncated"] = trunc and not term
            if done:
                info["terminal_observation"] = o
                o, self.reset_infos[k] = env.reset()
            obs.append(o)
            rewards.append(r)
            dones.append(done)
            infos.append(info)
        return np.stack(obs), np.array(rewards, dtype=np.float32), np.array(dones), infos

    def seed(self, seed: int | None = None) -> list[int | None]:
        self._seeds = [None if seed is None else seed + k for k in range(self.num_envs)]
        return self._seeds

    def close(self) -> None:
        self.vector_env.close()

    def _members(self, indices) -> list[StreamLabelingEnv]:
        return [self.vector_env.envs[k] for k in self._get_indices(indices)]

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(env, attr_name) for env in self._members(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        for env in self._members(indices):
            setattr(env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs
                   ) -> list[Any]:
        return [getattr(env, method_name)(*method_args, **method_kwargs)
                for env in self._members(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._members(indices)]
