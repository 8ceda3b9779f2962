"""The VOC detection metric against a plain brute-force version and hand-computed cases."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from reference import iou_loop

from wsl_gym.data.boxes import box_iou
from wsl_gym.metrics import DetectionMetrics, evaluate_detections

N_CASES = 300


# --- (a) brute force ------------------------------------------------------------------


def brute_force_ap(detections, annotations, iou_threshold, use_07_metric) -> dict[int, float]:
    """The devkit's loop, one detection at a time, with Python lists only."""
    positives: dict[int, int] = {}
    for ann in annotations:
        difficult = ann.get("difficult", [False] * len(ann["labels"]))
        for label, hard in zip(ann["labels"], difficult, strict=True):
            if not hard:
                positives[int(label)] = positives.get(int(label), 0) + 1
    ap = {}
    for c in sorted(positives):
        visits = []  # (score, image, box) in image order, then order within the image
        for i, det in enumerate(detections):
            for box, score, label in zip(det["boxes"], det["scores"], det["labels"], strict=True):
                if label == c:
                    visits.append((float(score), i, list(box)))
        visits.sort(key=lambda v: -v[0])  # list.sort is stable
        used = set()
        tp, fp = [], []
        for _, i, box in visits:
            image = annotations[i]
            difficult = image.get("difficult", [False] * len(image["labels"]))
            best, best_j = -math.inf, None
            for j, (gt_box, label) in enumerate(zip(image["boxes"], image["labels"], strict=True)):
                overlap = iou_loop(box, list(gt_box))
                if label == c and overlap > best:
                    best, best_j = overlap, j
            if best > iou_threshold and difficult[best_j]:
                outcome = (0, 0)  # ignored
            elif best > iou_threshold and (i, best_j) not in used:
                used.add((i, best_j))
                outcome = (1, 0)
            else:
                outcome = (0, 1)
            tp.append(outcome[0])
            fp.append(outcome[1])
        recall, precision = [], []
        n_tp = n_fp = 0
        for t, f in zip(tp, fp, strict=True):
            n_tp, n_fp = n_tp + t, n_fp + f
            recall.append(n_tp / positives[c])
            precision.append(n_tp / max(n_tp + n_fp, 1e-300))
        if use_07_metric:
            points = []
            for k in range(11):
                threshold = k * 0.1  # the devkit's 0:0.1:1, e.g. 0.30000000000000004
                above = [p for r, p in zip(recall, precision, strict=True) if r >= threshold]
                points.append(max(above) if above else 0.0)
            ap[c] = sum(points) / 11
        else:
            mrec = [0.0] + recall + [1.0]
            mpre = [0.0] + precision + [0.0]
            for k in range(len(mpre) - 2, -1, -1):
                mpre[k] = max(mpre[k], mpre[k + 1])
            ap[c] = sum((mrec[k + 1] - mrec[k]) * mpre[k + 1]
                        for k in range(len(mrec) - 1) if mrec[k + 1] != mrec[k])
    return ap


def random_case(rng: np.random.Generator) -> tuple[list[dict], list[dict]]:
    """A few images on a small integer grid: ties in IoU and score, twin and difficult
    boxes, empty images, classes only in detections (label 4) or only in the ground truth."""
    detections, annotations = [], []
    for _ in range(int(rng.integers(1, 7))):
        m = int(rng.integers(0, 6))
        xy = rng.integers(0, 10, size=(m, 2))
        gt_boxes = np.concatenate([xy, xy + rng.integers(0, 8, size=(m, 2))], 1).astype(float)
        gt_labels = rng.integers(0, 4, size=m)
        if m >= 2 and rng.random() < 0.3:  # twin boxes: ties in the highest IoU
            gt_boxes[1], gt_labels[1] = gt_boxes[0], gt_labels[0]
        ann = {"boxes": gt_boxes, "labels": gt_labels}
        if rng.random() < 0.8:
            ann["difficult"] = rng.random(m) < 0.25
        annotations.append(ann)
        n = int(rng.integers(0, 9))
        xy = rng.integers(0, 10, size=(n, 2))
        boxes = np.concatenate([xy, xy + rng.integers(0, 8, size=(n, 2))], 1).astype(float)
        labels = rng.integers(0, 5, size=n)
        if m:
            near = rng.random(n) < 0.6
            source = rng.integers(0, m, size=n)[near]
            boxes[near] = gt_boxes[source] + rng.integers(-1, 2, size=(len(source), 4))
            labels[near] = gt_labels[source]
        scores = rng.integers(0, 4, size=n) / 4
        detections.append({"boxes": boxes, "scores": scores, "labels": labels})
    return detections, annotations


@pytest.mark.parametrize("use_07_metric", [True, False], ids=["voc07", "voc10"])
def test_matches_brute_force(use_07_metric):
    rng = np.random.default_rng(7)
    for case in range(N_CASES):
        detections, annotations = random_case(rng)
        threshold = float(rng.choice([0.5, 0.5, 0.3, 0.7]))
        expected = brute_force_ap(detections, annotations, threshold, use_07_metric)
        metrics = evaluate_detections(detections, annotations, threshold, use_07_metric)
        assert metrics.ap == pytest.approx(expected, abs=1e-12), f"case {case}"
        expected_map = sum(expected.values()) / len(expected) if expected else 0.0
        assert metrics.map == pytest.approx(expected_map, abs=1e-12), f"case {case}"


# --- (b) hand-computed cases ----------------------------------------------------------


def det(boxes, scores, labels) -> dict:
    return {"boxes": np.array(boxes, float).reshape(-1, 4), "scores": np.array(scores, float),
            "labels": np.array(labels, np.int64)}


def ann(boxes, labels, difficult=None) -> dict:
    record = {"boxes": np.array(boxes, float).reshape(-1, 4), "labels": np.array(labels, np.int64)}
    if difficult is not None:
        record["difficult"] = np.array(difficult, bool)
    return record


A, B = [0, 0, 9, 9], [20, 20, 29, 29]
FAR = [50, 50, 59, 59]


@pytest.mark.parametrize("use_07_metric", [True, False])
def test_one_perfect_detection(use_07_metric):
    metrics = evaluate_detections([det([A], [0.9], [0])], [ann([A], [0])],
                                  use_07_metric=use_07_metric)
    assert metrics == DetectionMetrics(map=1.0, ap={0: 1.0}, n_positives={0: 1}, recall={0: 1.0})


def test_tp_duplicate_tp():
    # 2 boxes; detections by score: on A (TP), on A again (duplicate: FP), on B (TP).
    # recall 1/2, 1/2, 1; precision 1, 1/2, 2/3.
    detections = [det([A, A, B], [0.9, 0.8, 0.7], [0, 0, 0])]
    annotations = [ann([A, B], [0, 0])]
    # 11-point: t = 0 .. 0.5 (6 points) reach precision 1, t = 0.6 .. 1 (5 points) only
    # 2/3: AP = (6 + 5 * 2/3) / 11 = 28/33.
    voc07 = evaluate_detections(detections, annotations, use_07_metric=True)
    assert voc07.ap[0] == pytest.approx(28 / 33)
    assert voc07.recall[0] == 1.0
    # envelope: precision 1 up to recall 1/2, then 2/3: AP = 1/2 * 1 + 1/2 * 2/3 = 5/6.
    voc10 = evaluate_detections(detections, annotations, use_07_metric=False)
    assert voc10.ap[0] == pytest.approx(5 / 6)


def test_difficult_match_is_ignored():
    # A is difficult: the detection on it is neither TP nor FP, leaving one TP on B out of
    # one positive: AP 1 (counted as an FP it would give 11-point AP 1/2).
    detections = [det([A, B], [0.9, 0.8], [0, 0])]
    metrics = evaluate_detections(detections, [ann([A, B], [0, 0], [True, False])])
    assert metrics.ap == {0: 1.0}
    assert metrics.n_positives == {0: 1}


def test_iou_exactly_threshold_is_not_a_match():
    half = [0, 0, 9, 4]  # 10 x 5 pixels inside the 10 x 10 box A: IoU = 50 / 100
    assert box_iou([half], [A])[0, 0] == 0.5
    detections, annotations = [det([half], [0.9], [0])], [ann([A], [0])]
    assert evaluate_detections(detections, annotations, iou_threshold=0.5).ap == {0: 0.0}
    assert evaluate_detections(detections, annotations, iou_threshold=0.49).ap == {0: 1.0}


def test_equal_scores_keep_image_order():
    # image 0: FP at score 0.5; image 1: TP at 0.5. Visited FP first: precision 0, then 1/2
    # at recall 1. 11-point AP = 1/2; the envelope gives 1/2 as well.
    detections = [det([FAR], [0.5], [0]), det([A], [0.5], [0])]
    annotations = [ann([], []), ann([A], [0])]
    assert evaluate_detections(detections, annotations).ap == {0: 0.5}
    assert evaluate_detections(detections, annotations, use_07_metric=False).ap == {0: 0.5}


def test_highest_iou_box_even_if_taken():
    # Detection 2 overlaps A (IoU 1) more than B2 (IoU > 0.5); A is already taken by
    # detection 1, so detection 2 is an FP although B2 is free: recall 1/2, precision
    # 1, 1/2 -> 11-point AP 6/11.
    b2 = [0, 0, 9, 7]
    detections = [det([A, A], [0.9, 0.8], [0, 0])]
    metrics = evaluate_detections(detections, [ann([A, b2], [0, 0])])
    assert metrics.ap[0] == pytest.approx(6 / 11)
    assert metrics.recall[0] == 0.5


@pytest.mark.parametrize(("difficult", "expected"), [([False, True], 1.0), ([True, False], 0.0)])
def test_equal_iou_goes_to_the_first_box(difficult, expected):
    # Two identical boxes, one difficult: the detection is compared with the first one, a
    # TP when that one is not difficult (AP 1), ignored otherwise (no TP: AP 0).
    metrics = evaluate_detections([det([A], [0.9], [0])], [ann([A, A], [0, 0], difficult)])
    assert metrics.ap == {0: expected}


def test_recall_exactly_three_tenths_misses_the_devkit_point():
    # 10 separate boxes, 3 perfect detections: recall 0.1, 0.2, 0.3 at precision 1.
    # The devkit's thresholds (np.arange(0, 1.1, 0.1)) hold 0.30000000000000004, which
    # recall 3/10 does not reach: only t = 0, 0.1, 0.2 count, so AP = 3/11.
    gt = [[20 * k, 0, 20 * k + 9, 9] for k in range(10)]
    detections = [det(gt[:3], [0.9, 0.8, 0.7], [0, 0, 0])]
    assert evaluate_detections(detections, [ann(gt, [0] * 10)]).ap[0] == pytest.approx(3 / 11)


def test_which_classes_count():
    # class 0: perfect (AP 1); class 1: ground truth, no detection (AP 0); class 2: only
    # detections (excluded); class 3: only a difficult box (excluded). mAP = 1/2.
    detections = [det([A, B], [0.9, 0.8], [0, 2])]
    annotations = [ann([A, B, FAR], [0, 1, 3], [False, False, True])]
    metrics = evaluate_detections(detections, annotations)
    assert metrics.ap == {0: 1.0, 1: 0.0}
    assert metrics.map == 0.5
    assert metrics.recall == {0: 1.0, 1: 0.0}


def test_no_ground_truth_gives_zero():
    metrics = evaluate_detections([det([A], [0.9], [0]), det([], [], [])], [ann([], [])] * 2)
    assert metrics == DetectionMetrics(map=0.0, ap={}, n_positives={}, recall={})
    assert evaluate_detections([], []).map == 0.0


def test_accepts_lists_and_float32():
    detections = [{"boxes": np.array([A], np.float32), "scores": [0.3], "labels": [1]}]
    annotations = [{"boxes": [A], "labels": [1], "difficult": [0]}]
    assert evaluate_detections(detections, annotations).ap == {1: 1.0}


def test_result_is_frozen():
    metrics = evaluate_detections([det([A], [0.9], [0])], [ann([A], [0])])
    with pytest.raises(dataclasses.FrozenInstanceError):
        metrics.map = 0.0


# --- (c) input errors -----------------------------------------------------------------


def good() -> tuple[list[dict], list[dict]]:
    return ([det([A], [0.9], [0]), det([A, B], [0.9, 0.1], [0, 1])],
            [ann([A], [0]), ann([A], [0], [False])])


def _set(records: list[dict], image: int, key: str, value) -> list[dict]:
    records[image] = dict(records[image], **{key: value})
    return records


@pytest.mark.parametrize(
    ("edit", "pattern"),
    [
        (lambda d, a: (d[:1], a), r"same length \(found 1 and 2\)"),
        (lambda d, a: ([d[0], [1, 2]], a), r"detections\[1\]: expected a dict, found list"),
        (lambda d, a: (d, [a[0], {"boxes": np.zeros((0, 4))}]),
         r"annotations\[1\]: missing key 'labels'"),
        (lambda d, a: (_set(d, 1, "scores", [0.9, 0.1, 0.2]), a),
         r"detections\[1\]\['scores'\]: expected shape \(2,\), found \(3,\)"),
        (lambda d, a: (_set(d, 1, "labels", [0]), a),
         r"detections\[1\]\['labels'\]: expected shape \(2,\), found \(1,\)"),
        (lambda d, a: (_set(d, 0, "boxes", np.zeros((1, 3))), a),
         r"detections\[0\]\['boxes'\]: expected shape \(N, 4\) numbers, found \(1, 3\)"),
        (lambda d, a: (d, _set(a, 1, "boxes", np.zeros(4))),
         r"annotations\[1\]\['boxes'\]: expected shape \(N, 4\) numbers, found \(4,\)"),
        (lambda d, a: (d, _set(a, 0, "labels", [0.5])),
         r"annotations\[0\]\['labels'\]: expected integers, found dtype float64"),
        (lambda d, a: (d, _set(a, 1, "difficult", [True, False])),
         r"annotations\[1\]\['difficult'\]: expected shape \(1,\), found \(2,\)"),
        (lambda d, a: (d, _set(a, 1, "difficult", [2])),
         r"annotations\[1\]\['difficult'\]: expected booleans or 0/1"),
        (lambda d, a: (_set(d, 1, "boxes", [A, [0, np.nan, 1, 1]]), a),
         r"detections\[1\]\['boxes'\]: entry 1 is NaN or inf"),
        (lambda d, a: (_set(d, 1, "scores", [np.inf, 0.1]), a),
         r"detections\[1\]\['scores'\]: entry 0 is NaN or inf"),
        (lambda d, a: (d, _set(a, 1, "boxes", [[5, 0, 4, 9]])),
         r"annotations\[1\]\['boxes'\]: entry 0 is not a valid box \(finite, x2 >= x1"),
    ],
    ids=["length", "not-dict", "missing-key", "scores-shape", "labels-shape", "det-boxes",
         "gt-boxes", "labels-dtype", "difficult-shape", "difficult-values", "nan-box",
         "inf-score", "inverted-gt"],
)
def test_bad_input_names_image_and_field(edit, pattern):
    detections, annotations = edit(*good())
    with pytest.raises(ValueError, match=pattern):
        evaluate_detections(detections, annotations)


def test_bad_threshold():
    with pytest.raises(ValueError, match=r"iou_threshold must be in \[0, 1\], found 1.5"):
        evaluate_detections(*good(), iou_threshold=1.5)
