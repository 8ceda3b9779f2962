"""Detection metrics: the PASCAL VOC per-class AP and mAP, and a breakdown of the top
detections' errors."""

from wsl_gym.metrics.errors import top_detection_errors
from wsl_gym.metrics.voc import DetectionMetrics, evaluate_detections

__all__ = ["DetectionMetrics", "evaluate_detections", "top_detection_errors"]
