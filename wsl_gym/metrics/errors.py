"""What a detector's top detections are: correct, or which kind of error (Hoiem et al.,
"Diagnosing Error in Object Detectors", ECCV 2012, in brief).

Per class ``c`` with ``n_c`` non-difficult ground-truth boxes in the split, its ``n_c``
highest-scoring detections (all images, stable score order) are the ones that decide most
of its AP. Each is

- ``correct``: IoU > 0.5 with a not yet matched box of class ``c`` (the VOC rule);
- ``localisation``: IoU >= 0.1 with a box of class ``c`` (a poor box, or a duplicate);
- ``confusion``: IoU >= 0.1 with a box of another class (the object named wrongly);
- ``background``: IoU < 0.1 with every box, the false positives that only negatives
  (background RoIs) teach a detector to avoid.

Difficult boxes count as boxes for the overlaps; detections that match a difficult box of
class ``c`` (IoU > 0.5) are ``ignored``, as VOC ignores them. Boxes are float ``xyxy``
in pixels, VOC inclusive-pixel areas.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from wsl_gym.data.boxes import _iou
from wsl_gym.metrics.voc import StackedBoxes, stack_records

KINDS = ("correct", "localisation", "confusion", "background", "ignored")


def top_detection_errors(detections: Sequence[Mapping[str, np.ndarray]],
                         ground_truth: Sequence[Mapping[str, np.ndarray]]) -> dict[str, int]:
    """Counts of each kind in :data:`KINDS` over every class's top ``n_c`` detections,
    plus ``n_boxes`` (the sum of ``n_c``). Records hold ``boxes``, ``labels`` (and
    ``scores`` for detections, optional ``difficult`` for ground truth), one per image."""
    if len(detections) != len(ground_truth):
        raise ValueError(f"detections and ground_truth must list the same images (found "
                         f"{len(detections)} and {len(ground_truth)})")
    return stacked_top_detection_errors(stack_records(detections, "detections", "scores"),
                                        stack_records(ground_truth, "ground_truth",
                                                      "difficult"))


def stacked_top_detection_errors(det: StackedBoxes, gt: StackedBoxes) -> dict[str, int]:
    """:func:`top_detection_errors` of stacked records (the same images in the same
    order), judged class by class with array operations: the overlaps of a class's top
    detections with every box of their images at once (ground truth padded per image)."""
    if det.n_images != gt.n_images:
        raise ValueError(f"detections and ground_truth must list the same images (found "
                         f"{det.n_images} and {gt.n_images})")
    counts = {**dict.fromkeys(KINDS, 0), "n_boxes": 0}
    width = max(int(np.diff(gt.offsets).max(initial=0)), 1)
    boxes = np.zeros((gt.n_images, width, 4))
    labels = np.full((gt.n_images, width), -1, dtype=np.int64)
    hard = np.zeros(labels.shape, dtype=bool)
    column = np.arange(len(gt.labels)) - gt.offsets[gt.image]
    boxes[gt.image, column] = gt.boxes
    labels[gt.image, column] = gt.labels
    hard[gt.image, column] = gt.extra
    for c in np.unique(gt.labels):
        n_c = int(((gt.labels == c) & ~gt.extra.astype(bool)).sum())
        counts["n_boxes"] += n_c
        mine = np.flatnonzero(det.labels == c)  # image order, then order within the image
        top = mine[np.argsort(-det.extra[mine], kind="stable")[:n_c]]
        for kind, n in zip(KINDS, _kinds(det.boxes[top], det.image[top], int(c), boxes,
                                          labels, hard), strict=True):
            counts[kind] += n
    return counts


def _kinds(box: np.ndarray, image: np.ndarray, c: int, boxes: np.ndarray,
           labels: np.ndarray, hard: np.ndarray) -> list[int]:
    """How many of these detections of class ``c`` (best first) are of each kind, in the
    order of :data:`KINDS`; ``boxes``, ``labels`` (-1: padding), ``hard``: (N, G) per image."""
    iou = _iou(box[:, None, :], boxes[image])
    lab = labels[image]
    same = lab == c
    other = (lab >= 0) & ~same
    j = np.where(same, iou, -1.0).argmax(1)
    rows = np.arange(len(box))
    best = np.where(same.any(1), iou[rows, j], -1.0)
    on_box = best > 0.5
    ignored = on_box & hard[image, j]
    hit = np.flatnonzero(on_box & ~ignored)
    first = np.unique(image[hit] * boxes.shape[1] + j[hit], return_index=True)[1]
    correct = np.zeros(len(box), dtype=bool)
    correct[hit[first]] = True  # the first (best) detection on each box; later ones duplicate
    localisation = ~ignored & ~correct & (best >= 0.1)
    confusion = ~ignored & ~correct & ~localisation & (np.where(other, iou, 0.0) >= 0.1).any(1)
    background = ~(ignored | correct | localisation | confusion)
    return [int(correct.sum()), int(localisation.sum()), int(confusion.sum()),
            int(background.sum()), int(ignored.sum())]
