"""The paper's selection policies as agents with one interface (:class:`Policy`).

Observation entries are read by name from
:data:`wsl_gym.envs.stream_labeling.OBSERVATION_NAMES`. A policy of your own joins the
benchmark by its import path or an entry point (:func:`baselines.benchmark.policy_factory`).
"""

from __future__ import annotations

import numpy as np

from wsl_gym.envs import Action
from wsl_gym.envs.stream_labeling import OBSERVATION_NAMES

__all__ = [
    "AdaptiveWindow", "CoinFlip", "Combined", "FixedWindow", "KMeans", "Policy",
    "SSBaseline", "SSPositives", "Supervised", "UniformRandom",
]

AL_CANDIDATE = OBSERVATION_NAMES.index("al_candidate")
CIV_PASSED = OBSERVATION_NAMES.index("civ_passed")


class Policy:
    """The policy contract, and the Supervised policy (skip everything: the seed model stays
    as it is).

    For each episode the evaluation loop (:func:`baselines.evaluation.run_episode`) calls
    ``env.reset(seed=..., options={"budget": ..., **policy.episode_options()})``, then
    ``policy.reset(env)``, then ``policy.predict(obs, info)`` once per stream frame until the
    episode ends. A policy needs only these three methods (subclass this one for their
    defaults):

    - ``reset(env)``: per-episode state; pool-based policies may read the whole stream
      there (``env.unwrapped.pool()``), stream-based ones must not.
    - ``predict(obs, info) -> int``: the frame's :class:`~wsl_gym.envs.Action` (0 skip,
      1 query, 2 pseudo-label); ``info`` holds ``frame_index``, ``budget_left``,
      ``map_val``, ... (:class:`~wsl_gym.envs.StreamLabelingEnv`). A masked action (a
      query past the budget, a pseudo-label where not allowed) is a skip flagged
      ``info["invalid_action"]``.
    - ``episode_options() -> dict``: the env settings it runs with: ``pseudo_label``
      (``"all"`` or ``"positives"``: what a pseudo-label adds), ``cross_validate`` (CIV in
      the observation) and ``allow_pseudo_label`` (False masks action 2). By default they
      follow ``pseudo_label``: ``"all"`` (the SS baseline), ``"positives"`` (SS
      positives-only) or ``None`` (no SS, so no CIV and no pseudo-label action either).

    ``name`` names its episodes' rows (the benchmark names them by the name it was given).
    """

    name = "supervised"
    pseudo_label: str | None = None

    def reset(self, env) -> None:
        """Start an episode of ``env`` (after ``env.reset``)."""

    def episode_options(self) -> dict:
        """The env's ``reset`` options this policy runs with: its pseudo-label mode, CIV
        only for SS policies, and no pseudo-label action for the others."""
        ss = self.pseudo_label is not None
        return {"pseudo_label": self.pseudo_label or "positives", "cross_validate": ss,
                "allow_pseudo_label": ss}

    def predict(self, obs: np.ndarray, info: dict) -> int:
        """The action on the frame of ``obs`` and ``info``."""
        return int(Action.SKIP)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


Supervised = Policy


def _window(env) -> np.ndarray:
    """Stream indices of the current episode's frames."""
    return np.asarray(env.unwrapped._frames)


class UniformRandom(Policy):
    """Pool-based: ``budget`` frames drawn uniformly among those whose seed top score is
    below ``threshold`` (default: the env's ``score_threshold``; all frames when fewer
    qualify)."""

    name = "uniform-random"

    def __init__(self, threshold: float | None = None, seed: int = 0) -> None:
        self.threshold, self.seed = threshold, seed
        self._episode = 0

    def reset(self, env) -> None:
        pool = env.unwrapped.pool()
        frames = _window(env)
        budget = env.unwrapped.budget
        threshold = (env.unwrapped.config.score_threshold if self.threshold is None
                     else self.threshold)
        low = frames[pool.seed_max_scores[frames] < threshold]
        candidates = low if len(low) >= budget else frames
        rng = np.random.default_rng((self.seed, self._episode))
        self._episode += 1
        self.chosen = set(rng.choice(candidates, min(budget, len(candidates)),
                                     replace=False).tolist())

    def predict(self, obs: np.ndarray, info: dict) -> int:
        return int(Action.QUERY if info["frame_index"] in self.chosen else Action.SKIP)


class KMeans(UniformRandom):
    """Pool-based: k-means (k = budget) on the episode's image-level features; query the
    frame nearest each centre (k distinct frames)."""

    name = "k-means"

    def __init__(self, seed: int = 0) -> None:
        super().__init__(seed=seed)

    def reset(self, env) -> None:
        pool = env.unwrapped.pool()
        frames = _window(env)
        k = min(env.unwrapped.budget, len(frames))
        self.chosen = set()
        if k == 0:
            return
        from sklearn.cluster import KMeans as _KMeans  # 6 s of imports: here, not at start

        X = pool.image_features[frames].astype(np.float64)
        km = _KMeans(n_clusters=k, n_init=3, random_state=self.seed).fit(X)
        d = ((X[:, None, :] - km.cluster_centers_[None]) ** 2).sum(-1)
        taken: set[int] = set()
        for c in np.argsort(d.min(0)):
            order = np.argsort(d[:, c])
            pick = next(int(j) for j in order if int(j) not in taken)
            taken.add(pick)
        self.chosen = {int(frames[j]) for j in taken}


class CoinFlip(Policy):
    """Stream-based: query an AL candidate (no detection >= threshold) with probability
    ``p``."""

    name = "coin-flip"

    def __init__(self, p: float = 0.5, seed: int = 0) -> None:
        self.p, self.seed = p, seed
        self._episode = 0

    def reset(self, env) -> None:
        self.rng = np.random.default_rng((self.seed, self._episode))
        self._episode += 1

    def predict(self, obs: np.ndarray, info: dict) -> int:
        if obs[AL_CANDIDATE] > 0.5 and info["budget_left"] > 0 and self.rng.random() < self.p:
            return int(Action.QUERY)
        return int(Action.SKIP)


class FixedWindow(Policy):
    """Stream-based: query an AL candidate unless a frame within ``delta`` frames before
    it was queried (so no two queries are closer than ``delta + 1``)."""

    name = "fixed-window"

    def __init__(self, delta: int = 6) -> None:
        self.delta = delta

    def reset(self, env) -> None:
        self.last: int | None = None
        self.position = 0

    def _delta(self) -> float:
        return self.delta

    def predict(self, obs: np.ndarray, info: dict) -> int:
        t = self.position
        self.position += 1
        free = self.last is None or t - self.last > self._delta()
        if obs[AL_CANDIDATE] > 0.5 and info["budget_left"] > 0 and free:
            self.last = t
            return int(Action.QUERY)
        return int(Action.SKIP)


class AdaptiveWindow(FixedWindow):
    """Stream-based: the fixed window with ``delta = n_U * alpha / k`` (n_U: frames in the
    episode, k: budget)."""

    name = "adaptive-window"

    def __init__(self, alpha: float = 0.5) -> None:
        super().__init__(delta=0)
        self.alpha = alpha

    def reset(self, env) -> None:
        super().reset(env)
        k = max(env.unwrapped.budget, 1)
        self.adaptive_delta = len(_window(env)) * self.alpha / k

    def _delta(self) -> float:
        return self.adaptive_delta


class SSBaseline(Policy):
    """SS: pseudo-label every CIV-passing frame with its positives and its background RoIs
    as negatives (needs the env's ``pseudo_label="all"``)."""

    name = "ss-baseline"
    pseudo_label = "all"

    def predict(self, obs: np.ndarray, info: dict) -> int:
        return int(Action.PSEUDO_LABEL if obs[CIV_PASSED] > 0.5 else Action.SKIP)


class SSPositives(SSBaseline):
    """SS positives-only: pseudo-label CIV-passing frames with their positives only."""

    name = "ss-positives"
    pseudo_label = "positives"


class Combined(Policy):
    """An AL policy and an SS policy: query what the AL rule queries, else pseudo-label
    what the SS rule pseudo-labels."""

    def __init__(self, al: Policy, ss: SSBaseline) -> None:
        self.al, self.ss = al, ss
        self.name = f"{al.name}+{ss.name}"
        self.pseudo_label = ss.pseudo_label

    def reset(self, env) -> None:
        self.al.reset(env)
        self.ss.reset(env)

    def predict(self, obs: np.ndarray, info: dict) -> int:
        action = self.al.predict(obs, info)
        return action if action == Action.QUERY else self.ss.predict(obs, info)

    def __repr__(self) -> str:
        return f"Combined({self.al!r}, {self.ss!r})"
