"""Gymnasium environments: StreamLabelingEnv and its registered ids."""

from wsl_gym.envs.shaping import PacingShaping
from wsl_gym.envs.stream_labeling import (
    Action,
    StreamLabelingConfig,
    StreamLabelingEnv,
    StreamPool,
)

__all__ = ["Action", "PacingShaping", "StreamLabelingConfig", "StreamLabelingEnv",
           "StreamPool"]
