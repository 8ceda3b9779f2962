"""Frozen feature extraction: backbone, class-agnostic RPN, RoIAlign and the on-disk cache."""

from wsl_gym.features.backbone import EfficientNetLite0, load_backbone
from wsl_gym.features.cache import CacheError, SplitFeatures, load_features, prepare_features
from wsl_gym.features.extractor import ExtractorConfig, FeatureExtractor, ImageFeatures

__all__ = [
    "CacheError", "EfficientNetLite0", "ExtractorConfig", "FeatureExtractor", "ImageFeatures",
    "SplitFeatures", "load_backbone", "load_features", "prepare_features",
]
