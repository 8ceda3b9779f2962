"""OnlineDetector: incremental updates equal a refit, Minibootstrap, refinement, prediction."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg
import torch
from reference import detect_reference

from wsl_gym.data.boxes import box_iou, paired_box_iou
from wsl_gym.detector import (
    DetectorConfig,
    Falkon,
    MinibootstrapConfig,
    NotFittedError,
    OnlineDetector,
    minibootstrap,
)
from wsl_gym.detector.bank import ground_truth_examples
from wsl_gym.detector.protocol import oracle_detector, seed_detector, stream_report

CONFIG = DetectorConfig(n_centers=300, minibootstrap=MinibootstrapConfig(500, 4),
                        refine_dims=64)


@pytest.fixture(scope="module")
def seeded(tiny_features):
    scenario, feats = tiny_features
    return scenario, feats, seed_detector(scenario, feats, CONFIG)


@pytest.fixture(scope="module")
def stream(seeded):
    scenario, feats, det = seeded
    return det.bank(feats["stream"], scenario.stream)


def _updated(det, stream, frames):
    """A copy of ``det`` with queries, SS-baseline and positives-only pseudo-labels added."""
    new = det.copy()
    for k, i in enumerate(frames):
        if k % 3 == 0:
            new.add(stream.ground_truth(i))
        else:
            pseudo = stream.pseudo(i, det.predict(stream, i), threshold=-0.5)
            new.add(pseudo, mode="all" if k % 3 == 1 else "positives")
    return new.retrain()


def test_incremental_updates_equal_a_refit_from_scratch(seeded, stream):
    scenario, feats, det = seeded
    new = _updated(det, stream, range(0, 30))
    X, Y = new.training_set()
    assert len(X) == new.n_rows_ > det.n_rows_
    ref = Falkon(CONFIG.sigma, penalty=CONFIG.penalty, maxiter=300).fit(
        X, Y, centers=new.basis_.centers)
    probe = det.basis_.normalise(feats["val"].proposals(0)[2][:50])
    expected = ref.predict(probe)
    got = new.score_rows(new.basis_.phi_normalised(probe)).astype(np.float64)
    scale = np.abs(expected).max()
    np.testing.assert_allclose(got, expected, atol=1e-4 * scale)
    # the stored model is the refit's to rounding of the kernel rows (float32 vs float64)
    assert np.linalg.norm(new.alpha_ - ref.alpha_) <= 1e-3 * np.linalg.norm(ref.alpha_)
    # and the exact Nystrom solution by a dense solve from scratch, in plain numpy
    C = new.basis_.centers.astype(np.float64)

    def gauss(A, B):
        d = (A * A).sum(1)[:, None] + (B * B).sum(1)[None] - 2 * A @ B.T
        return np.exp(-np.maximum(d, 0) / (2 * CONFIG.sigma**2))

    M = len(C)
    T = np.linalg.cholesky(gauss(C, C) + 1e-13 * M * np.eye(M)).T
    phi = scipy.linalg.solve_triangular(T, gauss(X.astype(np.float64), C).T, trans="T").T
    beta = np.linalg.solve(phi.T @ phi + CONFIG.penalty * len(X) * np.eye(M), phi.T @ Y)
    dense = gauss(probe.astype(np.float64), C) @ scipy.linalg.solve_triangular(T, beta)
    np.testing.assert_allclose(got, dense, atol=1e-4 * scale)


def test_update_does_not_depend_on_the_order_of_frames(seeded, stream):
    _, _, det = seeded
    frames = list(range(10, 22))
    a = _updated(det, stream, frames)
    b = det.copy()
    for k, i in reversed(list(enumerate(frames))):
        if k % 3 == 0:
            b.add(stream.ground_truth(i))
        else:
            pseudo = stream.pseudo(i, det.predict(stream, i), threshold=-0.5)
            b.add(pseudo, mode="all" if k % 3 == 1 else "positives")
    b.retrain()
    np.testing.assert_allclose(a.alpha_, b.alpha_, rtol=1e-9,
                               atol=1e-9 * np.abs(a.alpha_).max())
    # the refiner's sums are float32 products: the order moves their last bits
    np.testing.assert_allclose(a.refiner_.coef_, b.refiner_.coef_, rtol=1e-4,
                               atol=1e-6 * np.abs(a.refiner_.coef_).max())


def test_added_negatives_are_the_hard_ones_of_the_last_retrain(seeded, stream):
    _, _, det = seeded
    ex = stream.ground_truth(3)
    scores = det.score_rows(ex.negative_rows(det.basis_)).max(1)  # whitened rows
    new = det.copy().add(ex)
    assert new.n_negatives_ - det.n_negatives_ == int((scores > -0.7).sum())
    assert new.n_positives_ - det.n_positives_ == len(ex.positive_labels)
    positives_only = det.copy().add(ex, mode="positives")
    assert positives_only.n_negatives_ == det.n_negatives_


def test_seed_minibootstrap_matches_the_reference_loop(tiny_features):
    """The shared-system Minibootstrap keeps the negatives and gives the model that the
    reference :func:`minibootstrap` gives with the same batches, centres and joint rule."""
    scenario, feats = tiny_features
    det = seed_detector(scenario, feats, CONFIG)
    examples = ground_truth_examples(feats["labeled"], scenario.labeled)
    P = np.concatenate([e.positives for e in examples]).astype(np.float32)
    labels = np.concatenate([e.positive_labels for e in examples])
    rng = np.random.default_rng(CONFIG.seed)
    from wsl_gym.detector.online import _sample_negatives

    mb = CONFIG.minibootstrap
    N = _sample_negatives(examples, mb.batch_size * mb.iterations, rng)
    Pn, Nn = det.basis_.normalise(P), det.basis_.normalise(N)
    k = len(scenario.class_names)

    def fit(x, y):
        Y = -np.ones((len(x), k))
        Y[np.arange(len(Pn)), labels] = 1.0
        return Falkon(CONFIG.sigma, penalty=CONFIG.penalty, maxiter=300).fit(
            x, Y, centers=det.basis_.centers)

    class InOrder:
        def permutation(self, n):
            return np.arange(n)

    model, kept = minibootstrap(Pn, Nn, fit, lambda m, x: m.predict(x).max(1), InOrder(), mb)
    X, _ = det.training_set()
    np.testing.assert_allclose(X[len(Pn):], Nn[kept])
    assert np.linalg.norm(det.alpha_ - model.alpha_) <= 1e-3 * np.linalg.norm(model.alpha_)


def test_refinement_moves_held_out_rois_toward_their_boxes(seeded):
    scenario, feats, det = seeded
    bank = det.bank(feats["test"], scenario.test)
    before, after = [], []
    for i, frame in enumerate(scenario.test):
        boxes, X = bank.proposals(i)
        if not len(frame.boxes):
            continue
        iou = box_iou(boxes, frame.boxes)
        best = iou.argmax(1)
        sel = np.flatnonzero((iou.max(1) > 0.4) & (iou.max(1) < 0.8))
        if not len(sel):
            continue
        target = frame.boxes[best[sel]]
        refined = det.refiner_.predict(bank.refine_features(i)[sel], boxes[sel],
                                       frame.labels[best[sel]])
        before.append(paired_box_iou(boxes[sel], target))
        after.append(paired_box_iou(refined, target))
    before, after = np.concatenate(before), np.concatenate(after)
    assert len(before) > 50
    assert after.mean() > before.mean() + 0.03
    assert (after > before).mean() > 0.6


def test_predict_is_nms_ed_capped_and_sorted(seeded, stream):
    _, _, det = seeded
    for i in range(0, len(stream), 7):
        d = det.predict(stream, i)
        assert 0 < len(d) <= CONFIG.max_detections
        assert np.all(np.diff(d.scores) <= 0)
        frame = stream.frames[i]
        assert (d.boxes[:, :2] >= 0).all() and (d.boxes[:, 2] <= frame.width - 1).all()
        for c in np.unique(d.labels):
            b = d.boxes[d.labels == c]
            iou = box_iou(b, b) - np.eye(len(b))
            assert iou.max(initial=0) <= CONFIG.nms_iou
        scores = det.scores(stream, i)
        np.testing.assert_allclose(d.scores, scores[d.rois, d.labels], rtol=1e-6)


def _by_pair(d):
    """A frame's detections as ((roi, label) pairs, scores, boxes), sorted by pair."""
    order = np.lexsort((d.labels, d.rois))
    return np.stack([d.rois, d.labels], 1)[order], d.scores[order], d.boxes[order]


def test_batched_prediction_matches_the_per_frame_reference(seeded, stream):
    """predict / predict_many / predict_all (one product, one refinement, one compiled
    NMS for many frames) give the straightforward per-frame path's detections (float64
    refinement, one frame at a time), and one frame has the same bits alone or batched."""
    _, _, det = seeded
    updated = _updated(det, stream, range(0, 30, 2))
    frames = np.array([5, 1, 17, 3, 3])
    near_ties = 0
    for d in (det, updated):
        batched = d.predict_all(stream)
        picked = d.predict_many(stream, frames)
        for i in range(len(stream)):
            ref = _by_pair(detect_reference(d, stream, i))
            alone = d.predict(stream, i)
            for key in ("boxes", "scores", "labels", "rois"):
                np.testing.assert_array_equal(getattr(batched[i], key), getattr(alone, key))
            got = _by_pair(alone)
            # the reference's float64 products sum in another order (~1e-5 apart), which
            # may swap two near-equal scores: compare the sets of detections, unless NMS
            # kept the other of two overlapping near-equal ones (and so on down the list)
            if len(got[0]) != len(ref[0]) or (got[0] != ref[0]).any():
                assert _near_tie(got, ref, d.config.nms_iou), f"frame {i}"
                near_ties += 1
                continue
            np.testing.assert_array_equal(got[0], ref[0])
            np.testing.assert_allclose(got[1], ref[1], rtol=0, atol=1e-4)
            np.testing.assert_allclose(got[2], ref[2], rtol=0, atol=1e-3)
        for got, i in zip(picked, frames, strict=True):
            np.testing.assert_array_equal(got.boxes, batched[i].boxes)
    assert near_ties <= 2, f"{near_ties} frames differ from the reference"


def _near_tie(got, ref, nms_iou: float) -> bool:
    """Whether a detection found only by one path and one found only by the other are of
    one class, overlap above ``nms_iou`` and score within 1e-4 (NMS's choice between
    them rests on rounding)."""
    ours = {tuple(p): k for k, p in enumerate(got[0])}
    theirs = {tuple(p): k for k, p in enumerate(ref[0])}
    for a in ours.keys() - theirs.keys():
        for b in theirs.keys() - ours.keys():
            ka, kb = ours[a], theirs[b]
            if (a[1] == b[1] and abs(got[1][ka] - ref[1][kb]) < 1e-4
                    and box_iou(got[2][ka:ka + 1], ref[2][kb:kb + 1])[0, 0] > nms_iou):
                return True
    return False


def test_kernel_row_cache_is_written_once_and_mapped_after(seeded, tmp_path):
    scenario, feats, det = seeded
    plain = det.bank(feats["val"], scenario.val).precompute()
    first = det.bank(feats["val"], scenario.val, cache=tmp_path / "seed.val").precompute()
    assert sorted(p.name for p in tmp_path.glob("*.npy")) == ["seed.val.kernel.npy",
                                                              "seed.val.refine.npy"]
    again = det.bank(feats["val"], scenario.val, cache=tmp_path / "seed.val")
    assert again._ready.all()  # mapped from disk, nothing computed
    for bank in (first, again):
        for i in (0, len(bank) - 1):
            np.testing.assert_array_equal(bank.kernel(i), plain.kernel(i))
            np.testing.assert_array_equal(bank.refine_features(i), plain.refine_features(i))
    assert not list(tmp_path.glob(".*.tmp"))
    other = seed_detector(scenario, feats, replace(CONFIG, n_centers=200))
    with pytest.raises(ValueError, match="delete it to rebuild"):
        other.bank(feats["val"], scenario.val, cache=tmp_path / "seed.val")


def test_oracle_beats_the_seed_and_copies_are_independent(seeded, stream):
    scenario, feats, det = seeded
    test = det.bank(feats["test"], scenario.test)
    before = det.evaluate(test).map
    oracle = oracle_detector(det, stream, progress=False)
    assert det.evaluate(test).map == before  # the seed was not touched
    assert oracle.evaluate(test).map > before
    report = stream_report(det, stream)
    assert report.objects == sum(int((~f.difficult).sum()) for f in scenario.stream)
    assert 0 <= report.missed <= report.objects


def test_same_seed_same_model_other_seed_other_centres(tiny_features, seeded):
    scenario, feats, det = seeded
    again = seed_detector(scenario, feats, CONFIG)
    np.testing.assert_array_equal(again.alpha_, det.alpha_)
    other = seed_detector(scenario, feats, replace(CONFIG, seed=1))
    assert not np.array_equal(other.basis_.centers, det.basis_.centers)


def test_scores_on_a_device_copy_equal_the_host_products(seeded):
    """The ``device`` path of a bank (its rows copied to the device once, indexed and
    multiplied there) run on the CPU, against the host path; and kernel rows computed
    with an explicit device equal the default ones."""
    scenario, feats, det = seeded
    bank = det.bank(feats["val"], scenario.val).precompute()
    for frames in (np.arange(len(bank)), np.array([3, 0, 3])):
        np.testing.assert_allclose(bank._device_scores(frames, det._beta32),
                                   bank.scores_block(frames, det._beta32), rtol=0, atol=1e-5)
    X = bank.proposals(0)[1]
    np.testing.assert_array_equal(det.basis_.phi(X, "cpu"), det.basis_.phi(X))
    with pytest.raises(ValueError, match="device"):
        det.bank(feats["val"], scenario.val, device="nonsense")


def test_raw_kernel_rows_times_alpha_are_the_whitened_scores(seeded, stream):
    """CIV's scores ``K alpha`` equal the banks' ``Phi beta`` up to the float32 rounding of
    ``Phi``, and the same rows ``Phi = K T^-1`` computed in float64 from the same ``K``
    agree with ``K alpha`` to float64 rounding; both ways normalise and project alike."""
    scenario, feats, det = seeded
    updated = _updated(det, stream, range(0, 30, 2))
    X = np.concatenate([stream.proposals(i)[1] for i in (0, 5)])
    basis = updated.basis_
    K, R = basis.scoring_rows(X, whiten=False)
    Phi, R_whitened = basis.scoring_rows(X)
    np.testing.assert_array_equal(R, R_whitened)
    np.testing.assert_array_equal(R, basis.refine_features(X))
    np.testing.assert_array_equal(Phi, basis.phi(X))
    phi64 = torch.linalg.solve_triangular(basis.T, torch.from_numpy(K.astype(np.float64)),
                                          upper=True, left=False)
    beta = (basis.T @ torch.from_numpy(updated.alpha_)).numpy()
    for c in range(updated.alpha_.shape[1]):
        scores = updated.kernel_scores(K, c)
        assert scores.dtype == np.float64
        np.testing.assert_allclose(scores, updated.score_rows(Phi)[:, c], rtol=0, atol=1e-5)
        np.testing.assert_allclose(scores, phi64.numpy() @ beta[:, c], rtol=0, atol=1e-9)


def test_kernel_top_is_the_float64_argmax_and_max_of_every_roi(seeded, stream):
    """``kernel_top`` (a float32 product, float64 near the top) gives the row and score of
    ``kernel_scores`` (every RoI in float64), ties included (the first row wins)."""
    scenario, feats, det = seeded
    updated = _updated(det, stream, range(0, 30, 2))
    rng = np.random.default_rng(0)
    for i in (0, 5, 9):
        K, _ = updated.basis_.scoring_rows(stream.proposals(i)[1], whiten=False)
        tied = np.concatenate([K[rng.permutation(len(K))[:5]], K])  # each top row twice
        for rows in (K, tied, K[:1]):
            for c in range(updated.alpha_.shape[1]):
                full = updated.kernel_scores(rows, c)
                top, score = updated.kernel_top(rows, c)
                assert top == int(np.argmax(full))
                assert score == pytest.approx(full[top], rel=0, abs=1e-12)


def test_refine_of_a_batch_is_each_box_refined_alone(seeded, stream):
    scenario, feats, det = seeded
    updated = _updated(det, stream, range(0, 30, 2))
    boxes, X = stream.proposals(3)
    R = updated.basis_.refine_features(X[:12])
    labels = np.arange(12) % updated.alpha_.shape[1]
    widths, heights = np.full(12, 320) - np.arange(12) * 20, np.full(12, 240)
    batch = updated.refine(R, boxes[:12], labels, widths, heights)
    for j in range(12):
        np.testing.assert_array_equal(batch[j], updated.refine(
            R[j:j + 1], boxes[j:j + 1], int(labels[j]), int(widths[j]), int(heights[j]))[0])
    assert (batch[:, 2] <= widths - 1).all()


def test_bad_inputs_are_named(seeded, stream, tiny_features):
    scenario, feats, det = seeded
    with pytest.raises(NotFittedError):
        OnlineDetector(4).add(stream.ground_truth(0))
    with pytest.raises(ValueError, match="mode"):
        det.copy().add(stream.ground_truth(0), mode="negatives")
    other = seed_detector(scenario, feats, replace(CONFIG, seed=2))
    with pytest.raises(ValueError, match="another seed model"):
        det.predict(other.bank(feats["stream"], scenario.stream), 0)
    with pytest.raises(IndexError, match="out of range"):
        det.predict(stream, len(stream))
    with pytest.raises(ValueError, match="cover"):
        det.bank(feats["val"], scenario.stream)
    with pytest.raises(ValueError, match="n_classes"):
        OnlineDetector(0)
    with pytest.raises(ValueError, match="at least one frame"):
        OnlineDetector(4, CONFIG).fit([])
