"""The episode loop the env benchmarks share: random valid actions (or skip only) from a seed.

Imported by the scripts beside it (``python benchmarks/NAME.py`` puts this folder first on
the import path).
"""

from __future__ import annotations

import numpy as np


def random_episode(env, seed: int, skip_only: bool = False) -> int:
    """One episode from ``env.reset(seed=seed)`` of random valid actions drawn from a
    generator of that seed (``skip_only``: action 0 throughout); returns its steps."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    steps, done = 0, False
    while not done:
        mask = env.unwrapped.action_masks()
        action = 0 if skip_only else int(rng.choice(np.flatnonzero(mask)))
        _, _, done, _, _ = env.step(action)
        steps += 1
    return steps
