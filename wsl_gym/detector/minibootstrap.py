"""Minibootstrap: approximate hard-negative mining for one binary classifier.

As in Maiettini et al. (on-line detection): the negatives are shuffled and split into
``iterations`` batches of at most ``batch_size``; the classifier is trained on the
positives + batch 0; then, for every further batch, the negatives kept so far that now
score below ``easy`` are dropped, the batch's negatives scoring above ``hard`` are added,
and the classifier is retrained. Scores are in the ±1 target scale of the classifier.
Negatives beyond ``iterations * batch_size`` are never looked at.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

Fit = Callable[[np.ndarray, np.ndarray], Any]
Score = Callable[[Any, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class MinibootstrapConfig:
    """The paper's constants: 10 batches of 2,000 negatives, drop < -0.9, add > -0.7."""

    batch_size: int = 2000
    iterations: int = 10
    easy: float = -0.9
    hard: float = -0.7

    def __post_init__(self) -> None:
        if self.batch_size < 1 or self.iterations < 1:
            raise ValueError(f"batch_size and iterations must be >= 1 (found "
                             f"{self.batch_size} and {self.iterations})")
        if not self.easy <= self.hard:
            raise ValueError(f"easy ({self.easy}) must not exceed hard ({self.hard})")


def minibootstrap(
    positives: np.ndarray, negatives: np.ndarray, fit: Fit, score: Score,
    rng: np.random.Generator, config: MinibootstrapConfig = MinibootstrapConfig(),
) -> tuple[Any, np.ndarray]:
    """Train ``fit(X, y)`` (y = +1 for positives, -1 for negatives) with Minibootstrap.

    positives: (P, D); negatives: (N, D); ``score(model, X) -> (n,)``. Returns the last
    model and the indices into ``negatives`` of the negatives it was trained on.
    """
    positives = np.asarray(positives)
    negatives = np.asarray(negatives)
    if positives.ndim != 2 or negatives.ndim != 2 or positives.shape[1] != negatives.shape[1]:
        raise ValueError(f"positives and negatives must be (n, D) with the same D (found "
                         f"{positives.shape} and {negatives.shape})")
    order = rng.permutation(len(negatives))
    bs = config.batch_size
    batches = [order[k * bs:(k + 1) * bs] for k in range(config.iterations)]
    batches = [b for b in batches if len(b)] or [order[:0]]

    def train(kept: np.ndarray) -> Any:
        x = np.concatenate([positives, negatives[kept]])
        y = np.concatenate([np.ones(len(positives)), -np.ones(len(kept))])
        return fit(x, y)

    kept = batches[0]
    model = train(kept)
    for batch in batches[1:]:
        if len(kept):
            kept = kept[np.asarray(score(model, negatives[kept])) >= config.easy]
        hard = batch[np.asarray(score(model, negatives[batch])) > config.hard]
        kept = np.concatenate([kept, hard])
        model = train(kept)
    return model, kept
