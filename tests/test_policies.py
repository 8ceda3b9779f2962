"""Each paper policy's rule on hand-made streams (no detector needed)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from baselines.policies import (
    AdaptiveWindow,
    CoinFlip,
    Combined,
    FixedWindow,
    KMeans,
    SSBaseline,
    SSPositives,
    Supervised,
    UniformRandom,
)
from wsl_gym.envs import Action, StreamPool
from wsl_gym.envs.stream_labeling import OBSERVATION_NAMES


def fake_env(n=60, budget=5, seed=0):
    rng = np.random.default_rng(seed)
    pool = StreamPool(rng.normal(size=(n, 8)).astype(np.float32),
                      rng.uniform(-1, 1, size=n).astype(np.float32),
                      tuple(f"f{i}" for i in range(n)))
    inner = SimpleNamespace(budget=budget, config=SimpleNamespace(score_threshold=0.0),
                            _frames=np.arange(n),
                            pool=lambda: pool)
    return SimpleNamespace(unwrapped=inner)


def obs(al=False, civ=False):
    o = np.zeros(len(OBSERVATION_NAMES), np.float32)
    o[OBSERVATION_NAMES.index("al_candidate")] = al
    o[OBSERVATION_NAMES.index("civ_passed")] = civ
    return o


def run(policy, env, al, civ=None, budget=5):
    """Actions of ``policy`` over a stream with these AL / CIV flags, budget enforced."""
    policy.reset(env)
    civ = np.zeros(len(al), bool) if civ is None else civ
    actions, left = [], budget
    for i, (a, c) in enumerate(zip(al, civ, strict=True)):
        act = policy.predict(obs(a, c), {"frame_index": i, "budget_left": left})
        left -= act == Action.QUERY
        actions.append(act)
    return np.array(actions)


def test_fixed_window_never_queries_within_delta():
    al = np.ones(60, bool)
    acts = run(FixedWindow(delta=6), fake_env(), al, budget=60)
    q = np.flatnonzero(acts == Action.QUERY)
    assert len(q) > 3 and np.diff(q).min() == 7


def test_adaptive_window_delta_is_n_alpha_over_k():
    p = AdaptiveWindow(alpha=0.5)
    p.reset(fake_env(n=60, budget=5))
    assert p.adaptive_delta == 60 * 0.5 / 5
    acts = run(p, fake_env(n=60, budget=5), np.ones(60, bool))
    q = np.flatnonzero(acts == Action.QUERY)
    assert np.diff(q).min() > 6 and len(q) == 5


def test_coin_flip_queries_only_al_candidates():
    al = np.arange(200) % 3 == 0
    acts = run(CoinFlip(p=0.5, seed=1), fake_env(n=200), al, budget=200)
    q = acts == Action.QUERY
    assert q.any() and not q[~al].any()
    assert 0.3 < q[al].mean() < 0.7


def test_kmeans_queries_k_distinct_frames_and_uniform_respects_the_threshold():
    env = fake_env(n=60, budget=7)
    km = KMeans(seed=0)
    km.reset(env)
    assert len(km.chosen) == 7
    ur = UniformRandom(threshold=0.0, seed=0)
    ur.reset(env)
    scores = env.unwrapped.pool().seed_max_scores
    assert len(ur.chosen) == 7 and all(scores[i] < 0.0 for i in ur.chosen)
    acts = run(ur, env, np.zeros(60, bool), budget=7)
    assert set(np.flatnonzero(acts == Action.QUERY).tolist()) == ur.chosen


def test_ss_rules_and_combinations():
    civ = np.arange(30) % 4 == 0
    al = np.arange(30) % 4 == 1
    for ss, mode in ((SSBaseline(), "all"), (SSPositives(), "positives")):
        acts = run(ss, fake_env(n=30), al, civ)
        assert ((acts == Action.PSEUDO_LABEL) == civ).all() and ss.pseudo_label == mode
    both = Combined(FixedWindow(delta=0), SSPositives())
    acts = run(both, fake_env(n=30), al, civ, budget=30)
    assert ((acts == Action.QUERY) == al).all()
    assert ((acts == Action.PSEUDO_LABEL) == civ).all()
    assert both.pseudo_label == "positives" and both.name == "fixed-window+ss-positives"
    assert (run(Supervised(), fake_env(n=30), al, civ) == Action.SKIP).all()


@pytest.mark.parametrize("policy", [CoinFlip(seed=3), UniformRandom(seed=3), KMeans(seed=3)])
def test_policies_are_deterministic_by_seed(policy):
    al = np.ones(60, bool)
    first = run(policy, fake_env(), al)
    policy._episode = 0
    assert (first == run(policy, fake_env(), al)).all()
