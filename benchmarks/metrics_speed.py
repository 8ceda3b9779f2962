"""Time `evaluate_detections` on 1,000 images x 100 detections x 20 classes.

Prints the best of 3 runs and its ratio to a straightforward implementation in the style
of py-faster-rcnn's ``voc_eval`` (one Python iteration per detection), run once in the
same process on the same data, and checks that both give the same APs.

    python benchmarks/metrics_speed.py
"""

from __future__ import annotations

import time

import numpy as np

from wsl_gym.metrics import evaluate_detections

N_IMAGES, N_DETECTIONS, N_CLASSES, MEAN_GT = 1000, 100, 20, 5
IMAGE_SIZE = 500


def random_boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 4) float64 xyxy boxes inside an IMAGE_SIZE square, VOC inclusive pixels."""
    xy = rng.uniform(0, IMAGE_SIZE * 0.8, size=(n, 2))
    wh = rng.uniform(10, IMAGE_SIZE * 0.2, size=(n, 2))
    return np.concatenate([xy, xy + wh], axis=1)


def make_data(seed: int = 0) -> tuple[list[dict], list[dict]]:
    """Seeded detections and annotations; half the detections jitter a ground-truth box."""
    rng = np.random.default_rng(seed)
    detections, annotations = [], []
    for _ in range(N_IMAGES):
        m = rng.poisson(MEAN_GT)
        gt_boxes = random_boxes(rng, m)
        gt_labels = rng.integers(0, N_CLASSES, size=m)
        annotations.append({"boxes": gt_boxes, "labels": gt_labels,
                            "difficult": rng.random(m) < 0.1})
        boxes = random_boxes(rng, N_DETECTIONS)
        labels = rng.integers(0, N_CLASSES, size=N_DETECTIONS)
        if m:
            near = rng.random(N_DETECTIONS) < 0.5
            source = rng.integers(0, m, size=N_DETECTIONS)[near]
            boxes[near] = gt_boxes[source] + rng.normal(0, 8, size=(len(source), 4))
            labels[near] = gt_labels[source]
        scores = np.round(rng.random(N_DETECTIONS), 3)  # rounding makes ties
        detections.append({"boxes": boxes, "scores": scores, "labels": labels})
    return detections, annotations


def reference_ap(detections: list[dict], annotations: list[dict], label: int) -> float | None:
    """11-point AP of one class, one detection at a time; None when it has no positive."""
    gt = {}
    n_positives = 0
    for i, ann in enumerate(annotations):
        mask = ann["labels"] == label
        gt[i] = (ann["boxes"][mask], ann["difficult"][mask], np.zeros(mask.sum(), dtype=bool))
        n_positives += int((~ann["difficult"][mask]).sum())
    if n_positives == 0:
        return None
    image_ids, scores, boxes = [], [], []
    for i, det in enumerate(detections):
        mask = det["labels"] == label
        image_ids += [i] * int(mask.sum())
        scores.append(det["scores"][mask])
        boxes.append(det["boxes"][mask])
    order = np.argsort(-np.concatenate(scores), kind="stable")
    boxes = np.concatenate(boxes)[order]
    image_ids = np.asarray(image_ids, dtype=np.int64)[order]
    tp, fp = np.zeros(len(order)), np.zeros(len(order))
    for d, (i, bb) in enumerate(zip(image_ids, boxes, strict=True)):
        gt_boxes, difficult, used = gt[int(i)]
        ovmax = -np.inf
        if len(gt_boxes):
            iw = np.maximum(np.minimum(gt_boxes[:, 2], bb[2])
                            - np.maximum(gt_boxes[:, 0], bb[0]) + 1, 0)
            ih = np.maximum(np.minimum(gt_boxes[:, 3], bb[3])
                            - np.maximum(gt_boxes[:, 1], bb[1]) + 1, 0)
            inters = iw * ih
            union = ((bb[2] - bb[0] + 1) * (bb[3] - bb[1] + 1)
                     + (gt_boxes[:, 2] - gt_boxes[:, 0] + 1)
                     * (gt_boxes[:, 3] - gt_boxes[:, 1] + 1) - inters)
            overlaps = inters / union
            ovmax, jmax = overlaps.max(), overlaps.argmax()
        if ovmax > 0.5:
            if not difficult[jmax]:
                if not used[jmax]:
                    tp[d], used[jmax] = 1, True
                else:
                    fp[d] = 1
        else:
            fp[d] = 1
    tp, fp = np.cumsum(tp), np.cumsum(fp)
    recall = tp / n_positives
    precision = tp / np.maximum(tp + fp, np.finfo(np.float64).eps)
    points = np.arange(0.0, 1.1, 0.1)  # as py-faster-rcnn voc_eval (the devkit's 0:0.1:1)
    return sum(precision[recall >= t].max(initial=0.0) for t in points) / 11


def main() -> None:
    detections, annotations = make_data()
    times = []
    for _ in range(3):
        start = time.perf_counter()
        metrics = evaluate_detections(detections, annotations)
        times.append(time.perf_counter() - start)
    start = time.perf_counter()
    reference = {c: reference_ap(detections, annotations, c) for c in range(N_CLASSES)}
    reference_time = time.perf_counter() - start
    reference = {c: ap for c, ap in reference.items() if ap is not None}
    worst = max(abs(metrics.ap[c] - ap) for c, ap in reference.items())
    assert metrics.ap.keys() == reference.keys() and worst < 1e-12, worst
    best = min(times)
    print(f"{N_IMAGES} images x {N_DETECTIONS} detections x {N_CLASSES} classes: "
          f"mAP {metrics.map:.4f}")
    print(f"evaluate_detections: {best:.3f} s (best of 3)")
    print(f"per-detection loop:  {reference_time:.3f} s, {reference_time / best:.1f}x slower "
          f"(APs agree to {worst:.1e})")


if __name__ == "__main__":
    main()
