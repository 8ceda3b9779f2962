"""Confidence scores of a frame's detections: CIV (cross-image validation)."""

from wsl_gym.scoring.civ import CIVConfig, CIVResult, CrossImageValidator, paste

__all__ = ["CIVConfig", "CIVResult", "CrossImageValidator", "paste"]
