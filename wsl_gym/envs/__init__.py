"""Gymnasium environments: StreamLabelingEnv, its in-process vector env and SB3 adapter."""

from wsl_gym.envs.shaping import PacingShaping
from wsl_gym.envs.stream_labeling import (
    Action,
    StreamLabelingConfig,
    StreamLabelingEnv,
    StreamPool,
)
from wsl_gym.envs.vector import SB3VecEnv, StreamLabelingVectorEnv

__all__ = ["Action", "PacingShaping", "SB3VecEnv", "StreamLabelingConfig", "StreamLabelingEnv",
           "StreamLabelingVectorEnv", "StreamPool"]
