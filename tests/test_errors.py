"""The error kinds of the top detections, on hand-made images."""

from __future__ import annotations

import numpy as np
import pytest
from reference import top_detection_errors_loop

from wsl_gym.metrics import top_detection_errors


def det(boxes, labels, scores):
    return {"boxes": np.array(boxes, float).reshape(-1, 4), "labels": np.array(labels),
            "scores": np.array(scores, float)}


def gt(boxes, labels, difficult=None):
    n = len(labels)
    return {"boxes": np.array(boxes, float).reshape(-1, 4), "labels": np.array(labels),
            "difficult": np.zeros(n, bool) if difficult is None else np.array(difficult)}


def test_each_kind_once():
    """Class 0 has 5 boxes, so its 5 best detections are judged: one of each kind (the
    duplicate of a found box is a localisation error); the 6th is not judged."""
    truth = [gt([[0, 0, 9, 9], [20, 20, 29, 29], [40, 40, 49, 49], [60, 60, 69, 69],
                 [80, 80, 89, 89], [0, 60, 9, 69]], [0, 0, 0, 0, 0, 1])]
    dets = [det([[0, 0, 9, 9],        # correct
                 [1, 0, 10, 9],       # duplicate of the first: localisation
                 [20, 20, 29, 35],    # IoU 100/160 with [20, 20, 29, 29]: correct
                 [0, 60, 9, 69],      # on the class-1 box: confusion
                 [150, 150, 159, 159],  # nowhere: background
                 [40, 40, 49, 49]],   # 6th by score: not judged
                [0] * 6, [0.9, 0.8, 0.7, 0.6, 0.5, 0.1])]
    counts = top_detection_errors(dets, truth)
    assert counts == {"correct": 2, "localisation": 1, "confusion": 1, "background": 1,
                      "ignored": 0, "n_boxes": 6}


def test_poor_box_difficult_box_and_empty_image():
    truth = [gt([[0, 0, 9, 9], [50, 50, 59, 59]], [0, 0], difficult=[False, True]), gt([], [])]
    dets = [det([[50, 50, 59, 59], [0, 0, 19, 19]], [0, 0], [0.9, 0.8]),
            det([[0, 0, 9, 9]], [0], [0.95])]
    # one non-difficult box of class 0: only the top detection (image 2, no boxes) counts
    assert top_detection_errors(dets, truth)["background"] == 1
    dets[1] = det([], [], [])
    counts = top_detection_errors(dets, truth)
    assert counts["ignored"] == 1 and counts["n_boxes"] == 1  # on the difficult box
    dets[0] = det([[0, 0, 19, 19]], [0], [0.9])  # IoU 100/400 = 0.25: a poor box
    assert top_detection_errors(dets, truth)["localisation"] == 1


def test_kinds_sum_to_the_judged_detections():
    rng = np.random.default_rng(0)
    truth, dets = [], []
    for _ in range(20):
        xy = rng.uniform(0, 200, (4, 2))
        truth.append(gt(np.c_[xy, xy + 20], rng.integers(0, 3, 4)))
        xy = rng.uniform(0, 200, (6, 2))
        dets.append(det(np.c_[xy, xy + 20], rng.integers(0, 3, 6), rng.uniform(size=6)))
    counts = top_detection_errors(dets, truth)
    judged = sum(counts[k] for k in ("correct", "localisation", "confusion", "background",
                                      "ignored"))
    expected = sum(min(sum((t["labels"] == c).sum() for t in truth),
                       sum((d["labels"] == c).sum() for d in dets)) for c in range(3))
    assert counts["n_boxes"] == 80 and judged == expected


def test_mismatched_lists_are_refused():
    with pytest.raises(ValueError, match="same images"):
        top_detection_errors([det([], [], [])], [])


@pytest.mark.parametrize("seed", range(4))
def test_matches_a_one_detection_at_a_time_loop(seed):
    """Random scenes with duplicates, near misses, difficult boxes and empty images:
    the vectorised judge counts what a loop over the detections counts."""
    rng = np.random.default_rng(seed)
    truth, dets = [], []
    for _ in range(30):
        n = int(rng.integers(0, 5))
        xy = rng.uniform(0, 100, (n, 2))
        truth.append(gt(np.c_[xy, xy + rng.uniform(10, 40, (n, 2))], rng.integers(0, 3, n),
                        rng.uniform(size=n) < 0.2))
        m = int(rng.integers(0, 8))
        near = truth[-1]["boxes"][rng.integers(0, max(n, 1), m)] if n else np.zeros((m, 4))
        boxes = near + rng.normal(0, 6, (m, 4)) * (rng.uniform(size=(m, 1)) < 0.7)
        boxes[:, 2:] = np.maximum(boxes[:, 2:], boxes[:, :2] + 1)
        dets.append(det(boxes, rng.integers(0, 3, m), rng.uniform(size=m)))
    assert top_detection_errors(dets, truth) == top_detection_errors_loop(dets, truth)
