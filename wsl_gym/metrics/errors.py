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

from wsl_gym.data.boxes import box_iou

KINDS = ("correct", "localisation", "confusion", "background", "ignored")


def top_detection_errors(detections: Sequence[Mapping[str, np.ndarray]],
                         ground_truth: Sequence[Mapping[str, np.ndarray]]) -> dict[str, int]:
    """Counts of each kind in :data:`KINDS` over every class's top ``n_c`` detections,
    plus ``n_boxes`` (the sum of ``n_c``). Records hold ``boxes``, ``labels`` (and
    ``scores`` for detections, ``difficult`` for ground truth), one per image."""
    if len(detections) != len(ground_truth):
        raise ValueError(f"detections and ground_truth must list the same images (found "
                         f"{len(detections)} and {len(ground_truth)})")
    counts = {**dict.fromkeys(KINDS, 0), "n_boxes": 0}
    labels = [np.asarray(g["labels"], dtype=np.int64) for g in ground_truth]
    hard = [np.asarray(g["difficult"], dtype=bool) for g in ground_truth]
    classes = np.unique(np.concatenate(labels)) if labels else np.array([], dtype=np.int64)
    for c in classes:
        n_c = int(sum(((lab == c) & ~h).sum() for lab, h in zip(labels, hard, strict=True)))
        counts["n_boxes"] += n_c
        image, box, score = _class_detections(detections, int(c))
        order = np.argsort(-score, kind="stable")[:n_c]
        taken = [np.zeros(len(lab), dtype=bool) for lab in labels]
        for k in order:
            i = image[k]
            counts[_kind(box[k], int(c), ground_truth[i], labels[i], hard[i], taken[i])] += 1
    return counts


def _class_detections(detections, c: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Image index, box and score of every detection of class ``c``, in image order."""
    image, box, score = [], [], []
    for i, d in enumerate(detections):
        keep = np.asarray(d["labels"]) == c
        image.append(np.full(int(keep.sum()), i))
        box.append(np.asarray(d["boxes"], dtype=np.float64).reshape(-1, 4)[keep])
        score.append(np.asarray(d["scores"], dtype=np.float64)[keep])
    if not image:
        return np.zeros(0, int), np.zeros((0, 4)), np.zeros(0)
    return np.concatenate(image), np.concatenate(box), np.concatenate(score)


def _kind(box: np.ndarray, c: int, gt: Mapping[str, np.ndarray], labels: np.ndarray,
          hard: np.ndarray, taken: np.ndarray) -> str:
    """The kind of one detection of class ``c``; marks the box it finds as taken."""
    boxes = np.asarray(gt["boxes"], dtype=np.float64).reshape(-1, 4)
    if not len(boxes):
        return "background"
    iou = box_iou(box[None], boxes)[0]
    same = labels == c
    if same.any():
        j = int(np.flatnonzero(same)[np.argmax(iou[same])])
        if iou[j] > 0.5:
            if hard[j]:
                return "ignored"
            if not taken[j]:
                taken[j] = True
                return "correct"
        if iou[j] >= 0.1:
            return "localisation"
    if (iou[~same] >= 0.1).any():
        return "confusion"
    return "background"
