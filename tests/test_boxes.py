"""Box utilities against plain Python loops (VOC inclusive-pixel convention)."""

from __future__ import annotations

import numpy as np
import pytest
from reference import iou_loop

from wsl_gym.data.boxes import (
    batched_nms,
    box_area,
    box_iou,
    box_xyxy_valid,
    clip_boxes,
    nms,
    paired_box_iou,
)

N_CASES = 200


def nms_loop(boxes: np.ndarray, scores: np.ndarray, threshold: float) -> list[int]:
    """Greedy NMS: best score first (ties by index), drop boxes with IoU > threshold."""
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    suppressed = set()
    keep = []
    for position, i in enumerate(order):
        if i in suppressed:
            continue
        keep.append(i)
        for j in order[position + 1:]:
            if iou_loop(list(boxes[i]), list(boxes[j])) > threshold:
                suppressed.add(j)
    return keep


def random_boxes(rng: np.random.Generator, n: int, integer: bool) -> np.ndarray:
    """(n, 4) valid xyxy boxes: on a small integer grid (touching, identical) or floats."""
    if integer:
        xy = rng.integers(0, 12, size=(n, 2))
        wh = rng.integers(0, 8, size=(n, 2))
    else:
        xy = rng.uniform(0, 50, size=(n, 2))
        wh = rng.uniform(0, 30, size=(n, 2))
    return np.concatenate([xy, xy + wh], axis=1).astype(np.float64)


@pytest.fixture(params=[False, True], ids=["float", "integer"])
def cases(request) -> list[np.ndarray]:
    rng = np.random.default_rng(1 + request.param)
    return [random_boxes(rng, int(rng.integers(0, 25)), request.param) for _ in range(N_CASES)]


def test_area_matches_loop(cases):
    for boxes in cases:
        expected = [(x2 - x1 + 1) * (y2 - y1 + 1) for x1, y1, x2, y2 in boxes.tolist()]
        assert box_area(boxes).tolist() == expected


def test_iou_matches_loop(cases):
    for a, b in zip(cases[:-1], cases[1:], strict=True):
        expected = [[iou_loop(p, q) for q in b.tolist()] for p in a.tolist()]
        result = box_iou(a, b)
        assert result.shape == (len(a), len(b))
        assert result.tolist() == expected
        if len(a) == len(b):
            assert paired_box_iou(a, b).tolist() == np.diag(result).tolist()


def test_iou_hand_cases():
    square = [0, 0, 9, 9]  # 10 x 10 pixels
    assert box_iou([square], [square])[0, 0] == 1.0
    assert box_iou([square], [[10, 0, 19, 9]])[0, 0] == 0.0  # touching, no shared pixel
    assert box_iou([square], [[9, 0, 18, 9]])[0, 0] == 10 / 190  # one shared column
    assert box_iou([square], [[0, 0, 9, 4]])[0, 0] == 0.5  # half of it
    assert box_iou([[3, 3, 3, 3]], [[3, 3, 3, 3]])[0, 0] == 1.0  # one pixel


def test_iou_empty():
    boxes = np.zeros((3, 4))
    assert box_iou(np.zeros((0, 4)), boxes).shape == (0, 3)
    assert box_iou(boxes, np.zeros((0, 4))).shape == (3, 0)
    assert box_area(np.zeros((0, 4))).shape == (0,)


def test_nms_matches_loop(cases):
    rng = np.random.default_rng(3)
    for boxes in cases:
        scores = rng.integers(0, 4, size=len(boxes)).astype(float)  # many ties
        threshold = float(rng.choice([0.0, 0.3, 0.5, 0.7]))
        keep = nms(boxes, scores, threshold)
        assert keep.dtype == np.int64
        assert keep.tolist() == nms_loop(boxes, scores, threshold)


def test_nms_ties_and_threshold():
    boxes = np.array([[0, 0, 9, 9], [0, 0, 9, 9], [0, 0, 9, 4], [20, 20, 29, 29]], float)
    scores = np.array([0.5, 0.5, 0.9, 0.5])
    # box 2 is kept first; IoU(2, 0) = IoU(2, 1) = 0.5 exactly, not > 0.5, so 0 survives
    # and (equal score, lower index) suppresses its identical twin 1
    assert nms(boxes, scores, 0.5).tolist() == [2, 0, 3]
    assert nms(boxes, scores, 0.49).tolist() == [2, 3]
    assert nms(np.zeros((0, 4)), np.zeros(0), 0.5).tolist() == []


def test_batched_nms_matches_loop(cases):
    rng = np.random.default_rng(4)
    for boxes in cases:
        scores = rng.integers(0, 4, size=len(boxes)).astype(float)
        labels = rng.integers(0, 3, size=len(boxes))
        expected = []
        for label in set(labels.tolist()):
            idx = np.flatnonzero(labels == label)
            expected += [int(idx[k]) for k in nms_loop(boxes[idx], scores[idx], 0.4)]
        expected.sort(key=lambda i: (-scores[i], i))
        assert batched_nms(boxes, scores, labels, 0.4).tolist() == expected
        for limit in (0, 1, 3):
            got = batched_nms(boxes, scores, labels, 0.4, max_output=limit)
            assert got.tolist() == expected[:limit]


def test_batched_nms_keeps_overlaps_of_other_labels():
    boxes = np.array([[0, 0, 9, 9], [0, 0, 9, 9], [0, 0, 9, 9]], float)
    kept = batched_nms(boxes, [0.2, 0.9, 0.5], [0, 0, 1], 0.5)
    assert kept.tolist() == [1, 2]


def test_clip_matches_loop(cases):
    for boxes in cases:
        expected = [[min(max(v, 0), limit) for v, limit in zip(box, (20, 10, 20, 10),
                                                              strict=True)]
                    for box in boxes.tolist()]
        assert clip_boxes(boxes, width=21, height=11).tolist() == expected


def test_clip_with_one_size_per_box_clips_each_box_as_alone(cases):
    for boxes in cases:
        n = len(boxes)
        widths, heights = 5 + np.arange(n) * 3, 4 + np.arange(n) % 7
        clipped = clip_boxes(boxes, widths, heights)
        for j in range(n):
            np.testing.assert_array_equal(clipped[j], clip_boxes(
                boxes[j:j + 1], int(widths[j]), int(heights[j]))[0])
    with pytest.raises(ValueError, match=r"width: expected one value or shape \(2,\)"):
        clip_boxes(np.zeros((2, 4)), [10, 10, 10], 5)
    with pytest.raises(ValueError, match="width and height must be >= 1"):
        clip_boxes(np.zeros((2, 4)), [10, 0], 5)


def test_valid():
    boxes = [[0, 0, 0, 0], [0, 0, 5, 2], [3, 0, 2, 1], [0, 3, 1, 2], [0, 0, np.nan, 1]]
    assert box_xyxy_valid(boxes).tolist() == [True, True, False, False, False]


@pytest.mark.parametrize(
    "call",
    [
        lambda: box_area(np.zeros((3, 5))),
        lambda: box_iou(np.zeros(4), np.zeros((1, 4))),
        lambda: clip_boxes(np.zeros((2, 2)), 10, 10),
        lambda: nms(np.zeros((2, 4, 1)), np.zeros(2), 0.5),
    ],
    ids=["area", "iou", "clip", "nms"],
)
def test_wrong_box_shape(call):
    with pytest.raises(ValueError, match=r"expected shape \(N, 4\), found"):
        call()


def test_wrong_scores_and_labels():
    boxes = np.zeros((2, 4))
    with pytest.raises(ValueError, match=r"scores: expected shape \(2,\), found \(3,\)"):
        nms(boxes, np.zeros(3), 0.5)
    with pytest.raises(ValueError, match=r"labels: expected shape \(2,\), found \(1,\)"):
        batched_nms(boxes, np.zeros(2), [0], 0.5)
    with pytest.raises(ValueError, match=r"scores: NaN at index 1"):
        nms(boxes, [0.1, np.nan], 0.5)
    with pytest.raises(ValueError, match=r"same number of boxes \(found 2 and 1\)"):
        paired_box_iou(boxes, np.zeros((1, 4)))
    with pytest.raises(ValueError, match=r"width and height must be >= 1 \(found 0 and 5\)"):
        clip_boxes(boxes, 0, 5)


def test_deltas_round_trip_and_match_the_rcnn_formula():
    from wsl_gym.data.boxes import decode_deltas, encode_deltas

    rng = np.random.default_rng(0)
    ref = rng.uniform(0, 100, (50, 2))
    ref = np.concatenate([ref, ref + rng.uniform(1, 60, (50, 2))], axis=1)
    tgt = rng.uniform(0, 100, (50, 2))
    tgt = np.concatenate([tgt, tgt + rng.uniform(1, 60, (50, 2))], axis=1)
    d = encode_deltas(ref, tgt)
    np.testing.assert_allclose(decode_deltas(ref, d), tgt, atol=1e-9)
    # one box by hand: reference 10 px wide centred at x = 5.5 (pixels 1..10), target 20 px
    # wide centred at 15.5 (pixels 6..25): dx = 10 / 10, dw = log 2
    one = encode_deltas([[1, 0, 10, 9]], [[6, 0, 25, 9]])[0]
    np.testing.assert_allclose(one, [1.0, 0.0, np.log(2.0), 0.0])


def test_nms_max_output_is_a_prefix_of_the_full_result():
    rng = np.random.default_rng(5)
    xy = rng.uniform(0, 80, (300, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(2, 30, (300, 2))], axis=1)
    scores = rng.uniform(size=300)
    full = nms(boxes, scores, 0.5)
    for k in (0, 1, 7, len(full), len(full) + 5):
        np.testing.assert_array_equal(nms(boxes, scores, 0.5, max_output=k), full[:k])
