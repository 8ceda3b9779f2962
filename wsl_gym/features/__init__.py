"""Frozen feature extraction: backbone (and later RPN, RoIAlign, cache)."""

from wsl_gym.features.backbone import EfficientNetLite0, load_backbone

__all__ = ["EfficientNetLite0", "load_backbone"]
