"""Plain-Python references shared by the tests (written for clarity, not speed)."""


def iou_loop(a: list[float], b: list[float]) -> float:
    """IoU of two xyxy boxes with inclusive pixels, written out by hand."""
    iw = max(min(a[2], b[2]) - max(a[0], b[0]) + 1, 0)
    ih = max(min(a[3], b[3]) - max(a[1], b[1]) + 1, 0)
    inter = iw * ih
    union = (a[2] - a[0] + 1) * (a[3] - a[1] + 1) + (b[2] - b[0] + 1) * (b[3] - b[1] + 1) - inter
    return inter / union if union > 0 else 0.0
