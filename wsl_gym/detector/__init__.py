"""On-line detector pieces: FALKON classifiers, Minibootstrap, RLS box refinement."""

from wsl_gym.detector.falkon import Falkon, GaussianKernel, NotFittedError
from wsl_gym.detector.minibootstrap import MinibootstrapConfig, minibootstrap
from wsl_gym.detector.refine import BoxRefiner

__all__ = [
    "BoxRefiner", "Falkon", "GaussianKernel", "MinibootstrapConfig", "NotFittedError",
    "minibootstrap",
]
