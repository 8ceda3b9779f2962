"""Detection metrics: the PASCAL VOC per-class AP and mAP."""

from wsl_gym.metrics.voc import DetectionMetrics, evaluate_detections

__all__ = ["DetectionMetrics", "evaluate_detections"]
