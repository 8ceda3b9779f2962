"""Minibootstrap's rule against a naive re-implementation with a linear ridge classifier."""

from __future__ import annotations

import numpy as np
import pytest

from wsl_gym.detector.minibootstrap import MinibootstrapConfig, minibootstrap


def ridge_fit(x, y, penalty=1e-2):
    xb = np.hstack([x, np.ones((len(x), 1))])
    return np.linalg.solve(xb.T @ xb + penalty * np.eye(xb.shape[1]), xb.T @ y)


def ridge_score(w, x):
    return np.hstack([x, np.ones((len(x), 1))]) @ w


def data(seed=0, n_pos=40, n_neg=900, d=5):
    rng = np.random.default_rng(seed)
    pos = rng.normal(1.5, 1.0, (n_pos, d))
    neg = rng.normal(-1.0, 1.5, (n_neg, d))
    return pos, neg


def naive(pos, neg, order, config):
    """The rule written out: batches from ``order``, drop easy, add hard, retrain."""
    batches = [list(order[k * config.batch_size:(k + 1) * config.batch_size])
               for k in range(config.iterations)]
    batches = [b for b in batches if b]
    kept = list(batches[0])

    def train(k):
        return ridge_fit(np.vstack([pos, neg[k]]), np.r_[np.ones(len(pos)), -np.ones(len(k))])

    w = train(kept)
    for batch in batches[1:]:
        kept = [i for i in kept if ridge_score(w, neg[[i]])[0] >= config.easy]
        kept += [i for i in batch if ridge_score(w, neg[[i]])[0] > config.hard]
        w = train(kept)
    return w, kept


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_the_rule_written_out(seed):
    pos, neg = data(seed)
    config = MinibootstrapConfig(batch_size=200, iterations=4)
    w, kept = minibootstrap(pos, neg, ridge_fit, ridge_score, np.random.default_rng(seed), config)
    order = np.random.default_rng(seed).permutation(len(neg))
    w_ref, kept_ref = naive(pos, neg, order, config)
    np.testing.assert_allclose(w, w_ref, atol=1e-10)
    assert kept.tolist() == kept_ref


def test_keeps_hard_negatives_and_never_looks_past_the_last_batch():
    pos, neg = data(3, n_neg=2000)
    config = MinibootstrapConfig(batch_size=100, iterations=5)
    w, kept = minibootstrap(pos, neg, ridge_fit, ridge_score, np.random.default_rng(0), config)
    seen = np.random.default_rng(0).permutation(len(neg))[:500]
    assert set(kept.tolist()) <= set(seen.tolist())
    assert len(kept) < 500  # easy negatives were dropped
    assert np.median(ridge_score(w, neg[kept])) > np.median(ridge_score(w, neg[seen]))


def test_same_generator_same_model_and_validation():
    pos, neg = data(4)
    a = minibootstrap(pos, neg, ridge_fit, ridge_score, np.random.default_rng(7))
    b = minibootstrap(pos, neg, ridge_fit, ridge_score, np.random.default_rng(7))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    with pytest.raises(ValueError, match="same D"):
        minibootstrap(pos, neg[:, :3], ridge_fit, ridge_score, np.random.default_rng(0))
    with pytest.raises(ValueError, match="easy"):
        MinibootstrapConfig(easy=-0.5, hard=-0.7)
