"""BoxRefiner: recovery of a known linear problem, a closed-form reference, incremental fits."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from wsl_gym.data.boxes import clip_boxes, decode_deltas, encode_deltas, paired_box_iou
from wsl_gym.detector.falkon import NotFittedError
from wsl_gym.detector.refine import STD_FLOOR, BoxRefiner

DELTA_STD = np.array([0.1, 0.1, 0.15, 0.15])


def boxes_from_deltas(gt: np.ndarray, deltas: np.ndarray) -> np.ndarray:
    """RoI boxes ``b`` with ``encode_deltas(b, gt) == deltas`` (VOC inclusive pixels)."""
    w_g, h_g = gt[:, 2] - gt[:, 0] + 1, gt[:, 3] - gt[:, 1] + 1
    cx_g, cy_g = gt[:, 0] + 0.5 * w_g, gt[:, 1] + 0.5 * h_g
    w, h = w_g / np.exp(deltas[:, 2]), h_g / np.exp(deltas[:, 3])
    cx, cy = cx_g - deltas[:, 0] * w, cy_g - deltas[:, 1] * h
    return np.stack([cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w - 1, cy + 0.5 * h - 1], axis=1)


def make_problem(n: int = 3000, d: int = 16, n_classes: int = 3, seed: int = 0,
                 noise: float = 0.01):
    """Deltas linear in the features plus noise; RoIs made from ground truth and deltas.

    Returns ``features (n, d)`` (mean 1, std 5: the centring matters), ``boxes``, ``gt``,
    ``labels``, the true maps ``A (n_classes, d, 4)``, offsets ``(n_classes, 4)``, and the
    noiseless deltas ``(n, 4)``.
    """
    rng = np.random.default_rng(seed)
    X = 1.0 + 5.0 * rng.normal(size=(n, d))
    labels = rng.integers(n_classes, size=n)
    A = rng.normal(size=(n_classes, d, 4)) * DELTA_STD / (5.0 * np.sqrt(d))
    offsets = rng.normal(size=(n_classes, 4)) * 0.02
    clean = np.einsum("nd,ndk->nk", X - 1.0, A[labels]) + offsets[labels]
    deltas = clean + noise * rng.normal(size=(n, 4))
    size = rng.uniform(40, 200, size=(n, 2))
    corner = rng.uniform(0, 300, size=(n, 2))
    gt = np.concatenate([corner, corner + size - 1], axis=1)
    return X, boxes_from_deltas(gt, deltas), gt, labels, A, offsets, clean


def reference(X, boxes, gt, labels, n_classes, penalty=1000.0, min_iou=0.6):
    """Per class: the ridge normal equations with an appended, unpenalised bias column,
    on per-dimension whitened deltas, solved densely. ``{c: (W, b, mean, std)}``."""
    keep = paired_box_iou(boxes, gt) > min_iou
    out = {}
    for c in range(n_classes):
        sel = keep & (labels == c)
        if sel.sum() < 3:
            continue
        T = encode_deltas(boxes[sel], gt[sel])
        mean, std = T.mean(axis=0), np.maximum(T.std(axis=0), STD_FLOOR)
        Xa = np.hstack([X[sel], np.ones((sel.sum(), 1))])
        reg = np.diag(np.r_[np.full(X.shape[1], penalty), 0.0])
        sol = np.linalg.solve(Xa.T @ Xa + reg, Xa.T @ ((T - mean) / std))
        out[c] = (sol[:-1], sol[-1], mean, std)
    return out


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    """Largest absolute difference over the largest magnitude of ``b`` (0 when equal)."""
    diff = float(np.abs(a - b).max(initial=0.0))
    return 0.0 if diff == 0 else diff / float(np.abs(b).max())


def assert_same_model(a: BoxRefiner, b: BoxRefiner, tol: float = 1e-8) -> None:
    np.testing.assert_array_equal(a.n_pairs_, b.n_pairs_)
    np.testing.assert_array_equal(a.has_model_, b.has_model_)
    for name in ("coef_", "intercept_", "target_mean_", "target_std_", "feature_mean_",
                 "cross_scatter_", "target_scatter_"):
        assert rel_err(getattr(a, name), getattr(b, name)) <= tol, name
    for sa, sb in zip(a.feature_scatter_, b.feature_scatter_, strict=True):
        assert (sa is None) == (sb is None)
        if sa is not None:
            assert rel_err(sa, sb) <= tol


def test_recovers_linear_deltas_and_improves_iou():
    X, boxes, gt, labels, A, offsets, clean = make_problem(n=3600)
    train, test = slice(0, 3000), slice(3000, None)
    r = BoxRefiner().fit(X[train], boxes[train], gt[train], labels[train], 3)
    assert r.has_model_.all() and r.n_pairs_.sum() < 3000  # some pairs are below 0.6
    # the unwhitened coefficients are the true maps, up to the ridge's shrinkage
    for c in range(3):
        assert rel_err(r.coef_[c] * r.target_std_[c], A[c]) < 0.1
    refined = r.predict(X[test], boxes[test], labels[test])
    before = paired_box_iou(boxes[test], gt[test]).mean()
    after = paired_box_iou(refined, gt[test]).mean()
    assert 0.6 < before < 0.72 and after > 0.9, (before, after)
    # the predicted deltas are those of the noiseless model
    predicted = encode_deltas(boxes[test], refined)
    assert np.abs(predicted - clean[test]).mean() < 0.1 * np.abs(clean[test]).mean()


def test_matches_closed_form_reference():
    X, boxes, gt, labels, *_ = make_problem(n=900, d=12, n_classes=4, seed=1)
    r = BoxRefiner().fit(X, boxes, gt, labels, 4)
    ref = reference(X, boxes, gt, labels, 4)
    assert sorted(ref) == [0, 1, 2, 3]
    for c, (W, b, mean, std) in ref.items():
        assert rel_err(r.coef_[c], W) < 1e-8
        assert rel_err(r.intercept_[c], b) < 1e-8
        np.testing.assert_allclose(r.target_mean_[c], mean, rtol=1e-12)
        np.testing.assert_allclose(r.target_std_[c], std, rtol=1e-12)
    Xq, bq, _, lq, *_ = make_problem(n=200, d=12, n_classes=4, seed=2)
    expected = np.empty_like(bq)
    for c, (W, b, mean, std) in ref.items():
        sel = lq == c
        expected[sel] = decode_deltas(bq[sel], (Xq[sel] @ W + b) * std + mean)
    assert rel_err(r.predict(Xq, bq, lq), expected) < 1e-10
    # other penalties and thresholds follow the same formula
    r2 = BoxRefiner(penalty=10.0, min_iou=0.7).fit(X, boxes, gt, labels, 4)
    ref2 = reference(X, boxes, gt, labels, 4, penalty=10.0, min_iou=0.7)
    for c, (W, b, _, _) in ref2.items():
        assert rel_err(r2.coef_[c], W) < 1e-8 and rel_err(r2.intercept_[c], b) < 1e-8


@pytest.mark.parametrize("n_batches", [2, 7])
def test_partial_fit_equals_fit(n_batches):
    X, boxes, gt, labels, *_ = make_problem(n=1400, n_classes=4, seed=3)
    labels[:700][labels[:700] == 3] = 2  # class 3 appears only in the later batches
    full = BoxRefiner().fit(X, boxes, gt, labels, 4)
    inc = BoxRefiner()
    for i, part in enumerate(np.array_split(np.arange(len(X)), n_batches)):
        inc.partial_fit(X[part], boxes[part], gt[part], labels[part], 4 if i == 0 else None)
    assert_same_model(inc, full)
    Xq, bq, _, lq, *_ = make_problem(n=100, n_classes=4, seed=4)
    assert rel_err(inc.predict(Xq, bq, lq), full.predict(Xq, bq, lq)) < 1e-10
    # fit after partial_fit starts again
    half = BoxRefiner().fit(X[:700], boxes[:700], gt[:700], labels[:700], 4)
    assert_same_model(inc.fit(X[:700], boxes[:700], gt[:700], labels[:700], 4), half, 0.0)


def test_copy_is_independent():
    X, boxes, gt, labels, *_ = make_problem(n=1200, seed=5)
    a, b = slice(0, 600), slice(600, None)
    r = BoxRefiner().fit(X[a], boxes[a], gt[a], labels[a], 3)
    saved = pickle.loads(pickle.dumps(r))
    assert_same_model(saved, r, 0.0)
    c = r.copy()
    assert c.feature_scatter_[0] is r.feature_scatter_[0]  # shared until replaced
    c.partial_fit(X[b], boxes[b], gt[b], labels[b])
    assert_same_model(r, saved, 0.0)
    assert_same_model(c, BoxRefiner().fit(X, boxes, gt, labels, 3))
    after_c = pickle.loads(pickle.dumps(c))
    r.partial_fit(X[b][:50], boxes[b][:50], gt[b][:50], labels[b][:50])
    assert_same_model(c, after_c, 0.0)
    assert not np.array_equal(r.coef_, c.coef_)


def test_pairs_below_min_iou_are_ignored():
    X, boxes, gt, labels, *_ = make_problem(n=600, seed=6)
    r = BoxRefiner().fit(X, boxes, gt, labels, 3)
    rng = np.random.default_rng(7)
    m = 300
    junk_gt = gt[:m]
    w = junk_gt[:, 2] - junk_gt[:, 0] + 1
    shift = (0.3 + 0.5 * rng.random(m)) * w  # IoU = (w - shift) / (w + shift) <= 0.54
    junk_boxes = junk_gt + np.stack([shift, 0 * shift, shift, 0 * shift], axis=1)
    assert (paired_box_iou(junk_boxes, junk_gt) < 0.6).all()
    junk_X = 1e3 * rng.normal(size=(m, X.shape[1]))
    order = rng.permutation(len(X) + m)
    r2 = BoxRefiner().fit(np.vstack([X, junk_X])[order], np.vstack([boxes, junk_boxes])[order],
                          np.vstack([gt, junk_gt])[order],
                          np.r_[labels, rng.integers(3, size=m)][order], 3)
    ref = BoxRefiner().fit(*(a[np.sort(order[order < len(X)])] for a in (X, boxes, gt, labels)),
                           3)
    assert_same_model(r2, ref, 1e-12)
    assert_same_model(r2, r, 1e-10)
    # IoU must be strictly above min_iou: identical boxes pass 1 - 1e-12, disjoint ones fail 0
    assert BoxRefiner(min_iou=1 - 1e-12).fit(X, gt, gt, labels, 3).has_model_.all()
    assert not BoxRefiner(min_iou=0.0).fit(X[:1], junk_boxes[:1] + 1e4, gt[:1], labels[:1],
                                           3).n_pairs_.any()


def test_class_with_too_few_pairs_passes_through():
    X, boxes, gt, labels, *_ = make_problem(n=600, n_classes=3, seed=8)
    labels[labels == 2] = 1
    good = np.flatnonzero(paired_box_iou(boxes, gt) > 0.6)
    labels[good[:2]] = 2  # two usable pairs of class 2
    rest = np.ones(len(X), bool)
    rest[good[2]] = False  # added later
    r = BoxRefiner().fit(X[rest], boxes[rest], gt[rest], labels[rest], 4)
    assert r.n_pairs_[2] == 2 and r.n_pairs_[3] == 0
    np.testing.assert_array_equal(r.has_model_, [True, True, False, False])
    lq = np.array([2, 3, 0, 2])
    out = r.predict(X[:4], boxes[:4], lq)
    np.testing.assert_array_equal(out[[0, 1, 3]], boxes[[0, 1, 3]])
    assert not np.array_equal(out[2], boxes[2])
    assert r.feature_scatter_[3] is None and not r.coef_[2].any()
    # one more pair gives class 2 a model, the same as fitting all three at once
    r.partial_fit(X[good[2:3]], boxes[good[2:3]], gt[good[2:3]], [2])
    labels[good[2]] = 2
    assert r.has_model_[2]
    assert_same_model(r, BoxRefiner().fit(X, boxes, gt, labels, 4))
    # a constant target dimension is whitened with the floor, not divided by zero
    same = BoxRefiner().fit(X[:5], gt[:5], gt[:5], np.zeros(5, int), 1)
    np.testing.assert_array_equal(same.target_std_[0], STD_FLOOR)
    np.testing.assert_allclose(same.predict(X[:5], gt[:5], np.zeros(5, int)), gt[:5],
                               atol=1e-9)


def test_float16_and_torch_features_and_clipping():
    X, boxes, gt, labels, *_ = make_problem(n=600, seed=9)
    X16 = X.astype(np.float16)
    r16 = BoxRefiner().fit(X16, boxes, gt, labels, 3)
    r64 = BoxRefiner().fit(X16.astype(np.float64), boxes, gt, labels, 3)
    assert r16.coef_.dtype == np.float64
    assert_same_model(r16, r64, 0.0)
    np.testing.assert_array_equal(r16.predict(X16, boxes, labels),
                                  r64.predict(X16.astype(np.float64), boxes, labels))
    rt = BoxRefiner().fit(torch.from_numpy(X16), boxes, gt, labels, 3)
    assert_same_model(rt, r64, 0.0)
    big = boxes * 3  # boxes that spill over a 300 x 200 image
    clipped = r64.predict(X, big, labels, width=300, height=200)
    np.testing.assert_array_equal(clipped, clip_boxes(r64.predict(X, big, labels), 300, 200))
    assert clipped[:, [0, 2]].max() <= 299 and clipped[:, [1, 3]].max() <= 199
    assert r64.predict(X[:0], boxes[:0], labels[:0]).shape == (0, 4)


def test_errors():
    X, boxes, gt, labels, *_ = make_problem(n=10, seed=10)
    r = BoxRefiner()
    with pytest.raises(NotFittedError, match="not fitted"):
        r.predict(X, boxes, labels)
    with pytest.raises(ValueError, match=r"features and boxes must have the same number of "
                                         r"rows \(found 10 and 9\)"):
        r.fit(X, boxes[:9], gt, labels, 3)
    with pytest.raises(ValueError, match=r"features and gt_boxes .* \(found 10 and 8\)"):
        r.fit(X, boxes, gt[:8], labels, 3)
    with pytest.raises(ValueError, match=r"features and labels .* \(found 10 and 7\)"):
        r.fit(X, boxes, gt, labels[:7], 3)
    bad = X.copy()
    bad[4, 2] = np.nan
    with pytest.raises(ValueError, match="features contains NaN or infinity .*row 4"):
        r.fit(bad, boxes, gt, labels, 3)
    nan_boxes = boxes.copy()
    nan_boxes[3, 0] = np.nan
    with pytest.raises(ValueError, match="boxes must be finite .* at row 3"):
        r.fit(X, nan_boxes, gt, labels, 3)
    with pytest.raises(ValueError, match=r"labels must be in \[0, 3\) \(found 3 at row 0\)"):
        r.fit(X, boxes, gt, np.r_[3, labels[1:]], 3)
    with pytest.raises(ValueError, match=r"labels must be in \[0, 3\) \(found -1"):
        r.fit(X, boxes, gt, np.r_[-1, labels[1:]], 3)
    with pytest.raises(ValueError, match="labels must be integers"):
        r.fit(X, boxes, gt, labels + 0.5, 3)
    with pytest.raises(ValueError, match="features must be a 2-D array"):
        r.fit(X[0], boxes, gt, labels, 3)
    with pytest.raises(ValueError, match="boxes: expected shape"):
        r.fit(X, boxes[:, :3], gt, labels, 3)
    with pytest.raises(ValueError, match="n_classes must be an integer >= 1"):
        r.fit(X, boxes, gt, labels, 0)
    with pytest.raises(ValueError, match="n_classes is required"):
        r.partial_fit(X, boxes, gt, labels)
    for params, pattern in [({"penalty": 0.0}, "penalty must be > 0"),
                            ({"min_iou": 1.0}, r"min_iou must be in \[0, 1\)"),
                            ({"min_pairs": 0}, "min_pairs must be an integer >= 1")]:
        with pytest.raises(ValueError, match=pattern):
            BoxRefiner(**params).fit(X, boxes, gt, labels, 3)
    assert not hasattr(r, "coef_")  # nothing was learned by the failed calls
    r.fit(X, boxes, gt, labels, 3)
    with pytest.raises(ValueError, match="features has 5 columns, but BoxRefiner was "
                                         "fitted with 16"):
        r.predict(X[:, :5], boxes, labels)
    with pytest.raises(ValueError, match="features has 5 columns"):
        r.partial_fit(X[:, :5], boxes, gt, labels)
    with pytest.raises(ValueError, match=r"n_classes does not match .* \(found 4, fitted "
                                         r"with 3\)"):
        r.partial_fit(X, boxes, gt, labels, 4)
    with pytest.raises(ValueError, match="width and height must be given together"):
        r.predict(X, boxes, labels, width=100)
    with pytest.raises(ValueError, match=r"labels must be in \[0, 3\)"):
        r.predict(X, boxes, np.full(10, 5))
