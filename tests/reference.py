"""Plain-Python references shared by the tests (written for clarity, not speed)."""


def iou_loop(a: list[float], b: list[float]) -> float:
    """IoU of two xyxy boxes with inclusive pixels, written out by hand."""
    iw = max(min(a[2], b[2]) - max(a[0], b[0]) + 1, 0)
    ih = max(min(a[3], b[3]) - max(a[1], b[1]) + 1, 0)
    inter = iw * ih
    union = (a[2] - a[0] + 1) * (a[3] - a[1] + 1) + (b[2] - b[0] + 1) * (b[3] - b[1] + 1) - inter
    return inter / union if union > 0 else 0.0


def detect_reference(detector, bank, i: int):
    """A frame's detections the straightforward way (the detector before its batched fast
    path): score its proposals from kernel rows made on the spot in float64 with
    ``alpha``, refine its best (proposal, class) pairs class by class in float64, clip,
    per-class NMS."""
    import numpy as np

    from wsl_gym.data.boxes import batched_nms, clip_boxes
    from wsl_gym.detector.bank import Detections

    cfg = detector.config
    from wsl_gym.detector.falkon import GaussianKernel

    X = detector.basis_.normalise(bank.proposals(i)[1]).astype(np.float64)
    K = GaussianKernel(detector.config.sigma)(X, detector.basis_.centers)  # float64
    flat = (K @ detector.alpha_).reshape(-1)
    n = min(cfg.candidates, len(flat))
    top = np.argpartition(-flat, n - 1)[:n] if n < len(flat) else np.arange(len(flat))
    scores = flat[top].astype(np.float64)
    rois, labels = np.divmod(top, detector.n_classes)
    boxes = bank.proposals(i)[0][rois]
    refined = detector.refiner_.predict(bank.refine_features(i)[rois].astype(np.float64),
                                        boxes, labels)
    frame = bank.frames[i]
    refined = clip_boxes(refined, frame.width, frame.height)
    keep = batched_nms(refined, scores, labels, cfg.nms_iou, cfg.max_detections)
    return Detections(refined[keep], scores[keep], labels[keep], rois[keep])


def civ_reference(validator, detector, frame_index: int, frame, detections):
    """CIV of a frame the straightforward way (the validator before its planned, batched
    path): one trial at a time, each stitched with ``paste`` and extracted alone, no
    cache. Returns ``(successes, consistency)`` of the checked detections."""
    import numpy as np

    from wsl_gym.data.boxes import box_iou
    from wsl_gym.data.images import read_image
    from wsl_gym.scoring import paste

    cfg = validator.config
    confident = np.flatnonzero(detections.scores >= cfg.threshold)
    checked = confident[np.argsort(-detections.scores[confident], kind="stable")]
    checked = checked[:cfg.max_detections]
    source = read_image(frame.image_path)
    successes, consistency = [], []
    for d in checked:
        c = int(detections.labels[d])
        box = detections.boxes[d]
        targets = [t for t in validator.labeled if c not in t.labels]
        rng = np.random.default_rng((cfg.seed, int(frame_index), c,
                                     *(int(v) for v in np.round(box))))
        scores = []
        for _ in range(cfg.trials if targets else 0):
            target = targets[int(rng.integers(len(targets)))]
            x1, y1, x2, y2 = (int(v) for v in np.round(box))
            x1, y1 = max(x1, 0), max(y1, 0)
            x2, y2 = min(x2, source.shape[1] - 1), min(y2, source.shape[0] - 1)
            stitched, pasted = paste(read_image(target.image_path),
                                     source[y1:y2 + 1, x1:x2 + 1], rng, cfg.min_size,
                                     cfg.max_size)
            (r,) = validator.extractor.extract([stitched])
            n = cfg.proposals  # None: every RoI
            feats, roi_boxes = r.roi_features[:n].astype(np.float16), r.boxes[:n]
            s = detector.score_rows(detector.basis_.phi(feats))[:, c]
            top = int(np.argmax(s))
            refined = detector.refine(detector.basis_.refine_features(feats[top:top + 1]),
                                      roi_boxes[top:top + 1], c, target.width, target.height)
            if s[top] > cfg.threshold and box_iou(refined, pasted[None])[0, 0] > cfg.iou:
                scores.append(float(s[top]))
        successes.append(len(scores))
        consistency.append(float(np.mean(scores)) if scores else 0.0)
    return np.array(successes), np.array(consistency)


# --- top_detection_errors the straightforward way: one detection at a time ------------

from collections.abc import Mapping, Sequence  # noqa: E402

import numpy as np  # noqa: E402

from wsl_gym.data.boxes import box_iou  # noqa: E402
from wsl_gym.metrics.errors import KINDS  # noqa: E402


def top_detection_errors_loop(detections: Sequence[Mapping[str, np.ndarray]],
                              ground_truth: Sequence[Mapping[str, np.ndarray]]
                              ) -> dict[str, int]:
    """:func:`wsl_gym.metrics.top_detection_errors` judged one detection at a time (the
    implementation before it was vectorised)."""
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
    image, box, score = [np.zeros(0, int)], [np.zeros((0, 4))], [np.zeros(0)]
    for i, d in enumerate(detections):
        keep = np.asarray(d["labels"]) == c
        image.append(np.full(int(keep.sum()), i))
        box.append(np.asarray(d["boxes"], dtype=np.float64).reshape(-1, 4)[keep])
        score.append(np.asarray(d["scores"], dtype=np.float64)[keep])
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
