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
    path): score its proposals, refine its best (proposal, class) pairs class by class
    in float64, clip, per-class NMS."""
    import numpy as np

    from wsl_gym.data.boxes import batched_nms, clip_boxes
    from wsl_gym.detector.bank import Detections

    cfg = detector.config
    flat = (bank.kernel(i) @ detector.alpha_.astype(np.float32)).reshape(-1)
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
