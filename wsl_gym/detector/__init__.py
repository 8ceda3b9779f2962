"""The on-line detector: FALKON classifiers, Minibootstrap, RLS box refinement."""

from wsl_gym.detector.bank import Detections, FeatureBasis, FrameBank, FrameExamples
from wsl_gym.detector.falkon import Falkon, GaussianKernel, NotFittedError
from wsl_gym.detector.minibootstrap import MinibootstrapConfig, minibootstrap
from wsl_gym.detector.online import DetectorConfig, OnlineDetector
from wsl_gym.detector.refine import BoxRefiner

__all__ = [
    "BoxRefiner", "Detections", "DetectorConfig", "Falkon", "FeatureBasis", "FrameBank",
    "FrameExamples", "GaussianKernel", "MinibootstrapConfig", "NotFittedError",
    "OnlineDetector", "minibootstrap",
]
