"""Box utilities: area, IoU, NMS and clipping.

Boxes are float ``xyxy`` arrays of shape (N, 4) in 0-based pixels with the PASCAL VOC
inclusive-pixel convention: width = x2 - x1 + 1, height = y2 - y1 + 1, so a one-pixel box
has x1 == x2. Every function computes in float64 and raises `ValueError` on wrong shapes.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import ArrayLike

from wsl_gym._threads import over_ranges


def as_boxes(boxes: ArrayLike, name: str = "boxes") -> np.ndarray:
    """Return `boxes` as a (N, 4) float64 array; raise ValueError naming `name` otherwise."""
    array = np.asarray(boxes, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 4:
        raise ValueError(f"{name}: expected shape (N, 4), found {array.shape}")
    return array


def box_xyxy_valid(boxes: ArrayLike) -> np.ndarray:
    """(N, 4) xyxy -> (N,) bool: coordinates finite and x2 >= x1, y2 >= y1 (inclusive pixels)."""
    b = as_boxes(boxes)
    return np.isfinite(b).all(axis=1) & (b[:, 2] >= b[:, 0]) & (b[:, 3] >= b[:, 1])


def box_area(boxes: ArrayLike) -> np.ndarray:
    """(N, 4) xyxy -> (N,) area in pixels, (x2 - x1 + 1) * (y2 - y1 + 1) (VOC inclusive)."""
    b = as_boxes(boxes)
    return (b[:, 2] - b[:, 0] + 1) * (b[:, 3] - b[:, 1] + 1)


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of broadcast (..., 4) xyxy arrays (VOC inclusive); 0 where the union is not > 0."""
    iw = np.maximum(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]) + 1, 0)
    ih = np.maximum(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]) + 1, 0)
    inter = iw * ih
    area_a = (a[..., 2] - a[..., 0] + 1) * (a[..., 3] - a[..., 1] + 1)
    area_b = (b[..., 2] - b[..., 0] + 1) * (b[..., 3] - b[..., 1] + 1)
    union = area_a + area_b - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def box_iou(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """(N, 4), (M, 4) xyxy -> (N, M) pairwise IoU, VOC inclusive-pixel areas."""
    a, b = as_boxes(a, "a"), as_boxes(b, "b")
    return _iou(a[:, None, :], b[None, :, :])


def paired_box_iou(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """(N, 4), (N, 4) xyxy -> (N,) IoU of a[i] with b[i], VOC inclusive-pixel areas."""
    a, b = as_boxes(a, "a"), as_boxes(b, "b")
    if len(a) != len(b):
        raise ValueError(
            f"a and b must have the same number of boxes (found {len(a)} and {len(b)})"
        )
    return _iou(a, b)


def _as_vector(values: ArrayLike, n: int, name: str, dtype: type | None = None) -> np.ndarray:
    array = np.asarray(values, dtype=dtype)
    if array.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), found {array.shape}")
    return array


def _as_scores(scores: ArrayLike, n: int) -> np.ndarray:
    array = _as_vector(scores, n, "scores", np.float64)
    if np.isnan(array).any():
        raise ValueError(f"scores: NaN at index {int(np.flatnonzero(np.isnan(array))[0])}")
    return array


def nms(
    boxes: ArrayLike, scores: ArrayLike, iou_threshold: float, max_output: int | None = None
) -> np.ndarray:
    """(N, 4) xyxy, (N,) scores -> (K,) int64 indices kept by greedy NMS, best score first.

    A box is suppressed by a kept box when their IoU (VOC inclusive pixels) is strictly
    greater than `iou_threshold`; equal scores are visited in index order. With
    ``max_output`` the result is the first ``max_output`` indices of the full result.
    """
    b = as_boxes(boxes)
    return batched_nms(b, scores, np.zeros(len(b), dtype=np.int64), iou_threshold, max_output)


def batched_nms(
    boxes: ArrayLike, scores: ArrayLike, labels: ArrayLike, iou_threshold: float,
    max_output: int | None = None,
) -> np.ndarray:
    """(N, 4) xyxy, (N,) scores, (N,) labels -> (K,) int64 indices kept by per-label NMS.

    Boxes suppress only boxes of the same label, with the rules of `nms`; the result is
    sorted by descending score, equal scores in index order. With ``max_output`` it is the
    first ``max_output`` indices of the full result. One greedy pass in that global order
    (each label's boxes are visited in their own NMS order, so the kept sets are those of
    separate per-label runs), compiled with numba, stopping once ``max_output`` are kept.
    """
    b = as_boxes(boxes)
    s = _as_scores(scores, len(b))
    lab = _as_vector(labels, len(b), "labels").astype(np.int64)
    limit = len(b) if max_output is None else int(max_output)
    keep, count = nms_per_image(b[None], s[None], lab[None], np.array([len(b)]),
                                iou_threshold, limit)
    return keep[0, :count[0]]


THREADED_IMAGES = 32
"""Images per thread at least in :func:`nms_per_image` (fewer run in the calling thread)."""


def nms_per_image(boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray,
                  counts: np.ndarray, iou_threshold: float, max_output: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """`batched_nms` of many images in one compiled call.

    ``boxes: (F, n, 4)``, ``scores: (F, n)``, ``labels: (F, n)``; image ``f`` keeps at
    most its ``counts[f]`` best-scored entries in play (the others, e.g. padding scored
    -inf, are ignored). Returns ``keep: (F, max_output)`` int64
    (image ``f``'s kept indices in its first ``n_kept[f]`` entries, -1 after) and
    ``n_kept: (F,)``. Inputs are trusted (the detector's own arrays): no validation.
    """
    b = np.ascontiguousarray(boxes, dtype=np.float64)
    s = np.ascontiguousarray(scores, dtype=np.float64)
    lab = np.ascontiguousarray(labels, dtype=np.int64)
    counts = np.asarray(counts, dtype=np.int64)
    limit = max(int(max_output), 0)
    parts = over_ranges(lambda lo, hi: _nms_per_image(b[lo:hi], s[lo:hi], lab[lo:hi],
                                                      counts[lo:hi], float(iou_threshold),
                                                      limit), len(b), THREADED_IMAGES)
    if len(parts) == 1:
        return parts[0]
    return (np.concatenate([keep for keep, _ in parts]),
            np.concatenate([n_kept for _, n_kept in parts]))


@numba.njit(cache=True, nogil=True)
def _nms_per_image(b: np.ndarray, s: np.ndarray, lab: np.ndarray, counts: np.ndarray,
                   iou_threshold: float, limit: int
                   ) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover
    F = b.shape[0]
    keep = np.full((F, limit), -1, dtype=np.int64)
    n_kept = np.zeros(F, dtype=np.int64)
    for f in range(F):
        order = np.argsort(-s[f], kind="mergesort")[:counts[f]]
        n_kept[f] = _greedy_batched_nms(b[f], lab[f], order, iou_threshold, limit, keep[f])
    return keep, n_kept


@numba.njit(cache=True, nogil=True)
def _greedy_batched_nms(b: np.ndarray, lab: np.ndarray, order: np.ndarray,
                        iou_threshold: float, limit: int,
                        keep: np.ndarray) -> int:  # pragma: no cover
    """Greedy per-label NMS over ``order`` (indices by descending score) into ``keep``;
    returns how many were kept. A kept box is compared only with the later boxes of its
    own label (``by_label``: positions grouped by label, in score order within each)."""
    n = len(order)
    by_label = np.argsort(lab[order], kind="mergesort")
    rank = np.empty(n, dtype=np.int64)  # where position p sits in by_label
    group_end = np.empty(n, dtype=np.int64)  # where p's label group ends in by_label
    start = 0
    for r in range(n + 1):
        if r == n or (r > start and lab[order[by_label[r]]] != lab[order[by_label[start]]]):
            for g in range(start, r):
                group_end[by_label[g]] = r
            start = r
        if r < n:
            rank[by_label[r]] = r
    suppressed = np.zeros(n, dtype=np.bool_)
    kept = 0
    for p in range(n):
        if kept >= limit:
            break
        if suppressed[p]:
            continue
        i = order[p]
        keep[kept] = i
        kept += 1
        area_i = (b[i, 2] - b[i, 0] + 1) * (b[i, 3] - b[i, 1] + 1)
        for g in range(rank[p] + 1, group_end[p]):
            q = by_label[g]
            if suppressed[q]:
                continue
            j = order[q]
            iw = max(min(b[i, 2], b[j, 2]) - max(b[i, 0], b[j, 0]) + 1, 0.0)
            ih = max(min(b[i, 3], b[j, 3]) - max(b[i, 1], b[j, 1]) + 1, 0.0)
            inter = iw * ih
            union = area_i + (b[j, 2] - b[j, 0] + 1) * (b[j, 3] - b[j, 1] + 1) - inter
            iou = inter / union if union > 0 else 0.0
            if iou > iou_threshold:
                suppressed[q] = True
    return kept


def clip_boxes(boxes: ArrayLike, width: ArrayLike, height: ArrayLike) -> np.ndarray:
    """(N, 4) xyxy -> (N, 4) float64 copy clipped to [0, width - 1] x [0, height - 1];
    ``width`` and ``height`` are one image's, or ``(N,)`` arrays, one per box."""
    w, h = np.asarray(width, dtype=np.float64), np.asarray(height, dtype=np.float64)
    if (w.size and w.min() < 1) or (h.size and h.min() < 1):
        raise ValueError(f"width and height must be >= 1 (found {width} and {height})")
    b = as_boxes(boxes)
    for name, v in (("width", w), ("height", h)):
        if v.ndim and v.shape != (len(b),):
            raise ValueError(f"{name}: expected one value or shape ({len(b)},), found "
                             f"{v.shape}")
    return np.clip(b, 0, np.stack([w - 1, h - 1, w - 1, h - 1], axis=-1))


_MAX_LOG_SCALE = float(np.log(1000.0 / 16))


def _centres(b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    w = b[:, 2] - b[:, 0] + 1
    h = b[:, 3] - b[:, 1] + 1
    return b[:, 0] + 0.5 * w, b[:, 1] + 0.5 * h, w, h


def encode_deltas(boxes: ArrayLike, targets: ArrayLike) -> np.ndarray:
    """(N, 4) reference boxes and (N, 4) targets -> (N, 4) R-CNN deltas (dx, dy, dw, dh):
    centre offsets in units of the reference size and log size ratios (VOC inclusive)."""
    cx, cy, w, h = _centres(as_boxes(boxes))
    tx, ty, tw, th = _centres(as_boxes(targets, "targets"))
    return np.stack([(tx - cx) / w, (ty - cy) / h, np.log(tw / w), np.log(th / h)], axis=1)


def decode_deltas(boxes: ArrayLike, deltas: ArrayLike) -> np.ndarray:
    """Inverse of `encode_deltas`: apply (N, 4) deltas to (N, 4) reference boxes; the log
    size ratios are clamped at log(1000 / 16) as in Faster R-CNN."""
    b = as_boxes(boxes)
    d = as_boxes(deltas, "deltas")
    out = np.empty_like(b)
    _decode_all(b, d, out)
    return out


@numba.njit(cache=True)
def _decode_all(b: np.ndarray, d: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover
    for i in range(len(b)):
        decode_row(b[i], d[i, 0], d[i, 1], d[i, 2], d[i, 3], out[i])


@numba.njit(cache=True, inline="always")
def decode_row(box: np.ndarray, dx: float, dy: float, dw: float, dh: float,
               out: np.ndarray) -> None:  # pragma: no cover
    """One box of :func:`decode_deltas` into ``out: (4,)`` (compiled, for compiled
    callers)."""
    w = box[2] - box[0] + 1
    h = box[3] - box[1] + 1
    cx = box[0] + 0.5 * w + dx * w
    cy = box[1] + 0.5 * h + dy * h
    pw = w * np.exp(min(dw, _MAX_LOG_SCALE))
    ph = h * np.exp(min(dh, _MAX_LOG_SCALE))
    out[0] = cx - 0.5 * pw
    out[1] = cy - 0.5 * ph
    out[2] = cx + 0.5 * pw - 1
    out[3] = cy + 0.5 * ph - 1


