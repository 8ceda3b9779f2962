"""On-line detector: FALKON one-vs-all classifiers (more pieces to come)."""

from wsl_gym.detector.falkon import Falkon, GaussianKernel

__all__ = ["Falkon", "GaussianKernel"]
