"""The PASCAL VOC detection metric (per-class average precision and its mean).

The rules are those of the VOC devkit (``VOCevaldet.m`` / py-faster-rcnn ``voc_eval``):
per class, detections of all images are visited by descending score (a stable sort, so
equal scores keep image order, then the order within the image); each is compared with
the ground-truth box of its class and image of highest IoU (VOC inclusive-pixel areas,
difficult boxes included, the first such box on ties). If that IoU is strictly greater
than the threshold the detection is ignored when the box is difficult, a true positive
when the box is not yet taken (it is then taken) and a false positive otherwise; below
or at the threshold it is a false positive. Recall counts the non-difficult boxes.

Because the box a detection is compared with does not depend on the boxes already taken,
the greedy pass reduces to "the first detection, in score order, on each non-difficult
box is the true positive", which is computed here with array operations.

The 11-point AP takes its recall thresholds from ``np.arange(0.0, 1.1, 0.1)``, bit for bit
as py-faster-rcnn's ``voc_eval`` (the devkit's ``0:0.1:1``): that array holds
0.30000000000000004, 0.6000000000000001 and 0.7000000000000001, so a recall of exactly
3/10 does not reach the 0.3 point, as in the reference code.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from wsl_gym.data.boxes import box_xyxy_valid, paired_box_iou


@dataclass(frozen=True)
class DetectionMetrics:
    """VOC detection metrics over the classes with at least one non-difficult box.

    ``map`` is the mean of ``ap`` (0.0 when no class has such a box); ``ap``,
    ``n_positives`` (non-difficult boxes) and ``recall`` (with all detections) are keyed
    by class label in increasing order.
    """

    map: float
    ap: dict[int, float]
    n_positives: dict[int, int]
    recall: dict[int, float]


@dataclass(frozen=True)
class StackedBoxes:
    """One list of per-image records (detections or annotations), concatenated in image
    order: what the metrics compute on. Build it with :func:`stack_records` (validated) or
    :meth:`from_arrays` (trusted arrays, e.g. a detector's own)."""

    boxes: np.ndarray  # (N, 4) float64
    labels: np.ndarray  # (N,) int64
    image: np.ndarray  # (N,) int64, index of the image of each row
    extra: np.ndarray  # (N,) float64 scores or bool difficult flags
    offsets: np.ndarray  # (n_images + 1,) first row of each image

    @classmethod
    def from_arrays(cls, boxes: np.ndarray, labels: np.ndarray, extra: np.ndarray,
                    counts: np.ndarray) -> StackedBoxes:
        """Rows already in image order, ``counts[i]`` of them for image ``i``."""
        counts = np.asarray(counts, dtype=np.int64)
        return cls(boxes=np.asarray(boxes, dtype=np.float64).reshape(-1, 4),
                   labels=np.asarray(labels, dtype=np.int64),
                   image=np.repeat(np.arange(len(counts)), counts),
                   extra=np.asarray(extra),
                   offsets=np.concatenate([[0], np.cumsum(counts)]))

    @property
    def n_images(self) -> int:
        return len(self.offsets) - 1

    def locate(self, row: int) -> tuple[int, int]:
        """(image index, index within the image) of a concatenated row."""
        image = int(self.image[row])
        return image, row - int(self.offsets[image])


_KINDS = {"iu": "integers", "iuf": "numbers", "biu": "booleans"}


def _field(record: object, where: str, key: str) -> np.ndarray:
    if not isinstance(record, Mapping):
        raise ValueError(f"{where}: expected a dict, found {type(record).__name__}")
    if key not in record:
        raise ValueError(f"{where}: missing key {key!r}")
    return np.asarray(record[key])


def _vector(record: object, where: str, key: str, n: int, kinds: str) -> np.ndarray:
    values = _field(record, where, key)
    if values.shape != (n,):
        raise ValueError(f"{where}[{key!r}]: expected shape ({n},), found {values.shape}")
    if n and values.dtype.kind not in kinds:
        raise ValueError(f"{where}[{key!r}]: expected {_KINDS[kinds]}, found dtype {values.dtype}")
    return values


def stack_records(records: Sequence[object], name: str, extra_key: str) -> StackedBoxes:
    """Validate shapes and dtypes of every record and concatenate them: ``extra_key`` is
    ``"scores"`` for detections, ``"difficult"`` for annotations (optional, default
    False); errors name ``name[i]`` and the field."""
    boxes, labels, extras = [], [], []
    for i, record in enumerate(records):
        where = f"{name}[{i}]"
        b = _field(record, where, "boxes")
        if b.ndim != 2 or b.shape[1] != 4 or (len(b) and b.dtype.kind not in "iuf"):
            raise ValueError(f"{where}['boxes']: expected shape (N, 4) numbers, found "
                             f"{b.shape} {b.dtype}")
        n = len(b)
        boxes.append(b)
        labels.append(_vector(record, where, "labels", n, "iu"))
        if extra_key == "scores":
            extras.append(_vector(record, where, "scores", n, "iuf"))
        elif "difficult" in record:
            difficult = _vector(record, where, "difficult", n, "biu")
            if not np.isin(difficult, (0, 1)).all():
                raise ValueError(f"{where}['difficult']: expected booleans or 0/1")
            extras.append(difficult)
        else:
            extras.append(np.zeros(n, dtype=bool))
    counts = np.array([len(b) for b in boxes], dtype=np.int64)
    dtype = np.float64 if extra_key == "scores" else bool
    return StackedBoxes(
        boxes=np.concatenate([np.zeros((0, 4)), *boxes]).astype(np.float64),
        labels=np.concatenate([np.zeros(0, np.int64), *labels]).astype(np.int64),
        image=np.repeat(np.arange(len(records)), counts),
        extra=np.concatenate([np.zeros(0, dtype), *extras]).astype(dtype),
        offsets=np.concatenate([[0], np.cumsum(counts)]),
    )


def _check_values(det: StackedBoxes, gt: StackedBoxes) -> None:
    """Reject NaN or inf detections and invalid ground-truth boxes, naming the image."""
    checks = (
        ("detections", "boxes", ~np.isfinite(det.boxes).all(axis=1), "NaN or inf"),
        ("detections", "scores", ~np.isfinite(det.extra), "NaN or inf"),
        ("annotations", "boxes", ~box_xyxy_valid(gt.boxes),
         "not a valid box (finite, x2 >= x1, y2 >= y1)"),
    )
    for name, key, bad, problem in checks:
        if bad.any():
            stacked = det if name == "detections" else gt
            image, row = stacked.locate(int(np.flatnonzero(bad)[0]))
            raise ValueError(f"{name}[{image}][{key!r}]: entry {row} is {problem}")


def _best_match(
    det: StackedBoxes, gt: StackedBoxes, keys: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """For each detection: highest IoU with a box of its image and class, and that box.

    Returns (D,) float64 IoU (-inf when there is no such box) and (D,) int64 box rows
    (-1 then); ties go to the box that comes first in its image's annotation list.
    """
    det_key, gt_key = keys
    gt_order = np.argsort(gt_key, kind="stable")
    sorted_key = gt_key[gt_order]
    first = np.searchsorted(sorted_key, det_key, side="left")
    counts = np.searchsorted(sorted_key, det_key, side="right") - first
    pair_det = np.repeat(np.arange(len(det_key)), counts)
    starts = np.cumsum(counts) - counts
    pair_gt = gt_order[np.repeat(first - starts, counts) + np.arange(len(pair_det))]
    iou = paired_box_iou(det.boxes[pair_det], gt.boxes[pair_gt])
    # pairs of one detection are contiguous and in annotation order: the stable sort puts
    # the first box of highest IoU at the start of each detection's run
    order = np.lexsort((-iou, pair_det))
    has_gt = counts > 0
    best_iou = np.full(len(det_key), -np.inf)
    best_gt = np.full(len(det_key), -1, dtype=np.int64)
    best_iou[has_gt] = iou[order[starts[has_gt]]]
    best_gt[has_gt] = pair_gt[order[starts[has_gt]]]
    return best_iou, best_gt


_RECALL_POINTS = np.arange(0.0, 1.1, 0.1)


def _ap_11_point(recall: np.ndarray, precision: np.ndarray) -> float:
    """VOC2007 AP: mean over t = 0, 0.1, ..., 1 of the best precision at recall >= t."""
    if recall.size == 0:
        return 0.0
    best_after = np.maximum.accumulate(precision[::-1])[::-1]
    first = np.searchsorted(recall, _RECALL_POINTS, side="left")
    reached = first < recall.size
    return float(np.where(reached, best_after[np.minimum(first, recall.size - 1)], 0.0).mean())


def _ap_area(recall: np.ndarray, precision: np.ndarray) -> float:
    """VOC2010+ AP: area under the monotone (non-increasing) precision envelope."""
    mrec = np.concatenate(([0.0], recall, [1.0]))
    mpre = np.concatenate(([0.0], precision, [0.0]))
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    steps = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[steps + 1] - mrec[steps]) * mpre[steps + 1]))


def evaluate_detections(
    detections: Sequence[Mapping[str, np.ndarray]],
    annotations: Sequence[Mapping[str, np.ndarray]],
    iou_threshold: float = 0.5,
    use_07_metric: bool = True,
) -> DetectionMetrics:
    """Per-class VOC AP and mAP of detections against annotations, image by image.

    detections[i]: ``boxes`` (N, 4) float xyxy (VOC inclusive pixels), ``scores`` (N,),
    ``labels`` (N,) int. annotations[i]: ``boxes`` (M, 4), ``labels`` (M,) int, optional
    ``difficult`` (M,) bool. ``use_07_metric`` picks the 11-point AP, else the area under
    the precision envelope. Raises ValueError naming the image and field of a bad input.
    """
    if len(detections) != len(annotations):
        raise ValueError("detections and annotations must have the same length "
                         f"(found {len(detections)} and {len(annotations)})")
    det = stack_records(detections, "detections", "scores")
    gt = stack_records(annotations, "annotations", "difficult")
    _check_values(det, gt)
    return evaluate_stacked(det, gt, iou_threshold, use_07_metric)


def evaluate_stacked(det: StackedBoxes, gt: StackedBoxes, iou_threshold: float = 0.5,
                     use_07_metric: bool = True) -> DetectionMetrics:
    """:func:`evaluate_detections` of already stacked, valid detections and annotations
    (the same images in the same order)."""
    if det.n_images != gt.n_images:
        raise ValueError(f"detections and annotations must cover the same images (found "
                         f"{det.n_images} and {gt.n_images})")
    if not 0.0 <= iou_threshold <= 1.0:
        raise ValueError(f"iou_threshold must be in [0, 1], found {iou_threshold}")
    classes = np.unique(np.concatenate([det.labels, gt.labels]))
    det_class = np.searchsorted(classes, det.labels)
    gt_class = np.searchsorted(classes, gt.labels)
    keys = (det.image * len(classes) + det_class, gt.image * len(classes) + gt_class)
    best_iou, best_gt = _best_match(det, gt, keys)
    matched = best_iou > iou_threshold
    ignored = np.zeros_like(matched)
    ignored[matched] = gt.extra[best_gt[matched]]
    candidate = matched & ~ignored

    order = np.lexsort((-det.extra, det_class))  # by class, then descending score, stable
    order = order[~ignored[order]]
    taken = best_gt[order]
    tp = np.zeros(len(order), dtype=bool)
    rows = np.flatnonzero(candidate[order])
    _, first = np.unique(taken[rows], return_index=True)
    tp[rows[first]] = True

    n_positives = np.bincount(gt_class[~gt.extra], minlength=len(classes))
    bounds = np.searchsorted(det_class[order], np.arange(len(classes) + 1))
    ap_of = _ap_11_point if use_07_metric else _ap_area
    ap, positives, recall = {}, {}, {}
    for c in np.flatnonzero(n_positives):
        tp_cum = np.cumsum(tp[bounds[c]:bounds[c + 1]])
        class_recall = tp_cum / n_positives[c]
        precision = tp_cum / np.arange(1, len(tp_cum) + 1)
        label = int(classes[c])
        ap[label] = ap_of(class_recall, precision)
        positives[label] = int(n_positives[c])
        recall[label] = float(class_recall[-1]) if len(tp_cum) else 0.0
    mean_ap = float(np.mean(list(ap.values()))) if ap else 0.0
    return DetectionMetrics(map=mean_ap, ap=ap, n_positives=positives, recall=recall)
