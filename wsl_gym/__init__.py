"""wsl-gym: a Gymnasium environment for learning what a robot should ask a human to label."""

__version__ = "0.1.0"

from gymnasium.envs.registration import register

from wsl_gym import _fork, _threads

_fork.register()  # forked workers (AsyncVectorEnv's default) run torch on one thread
_threads.single_threaded_numpy_blas()  # torch's threads do the large products

ENV_IDS = ("wsl_gym/StreamLabeling-v0", "wsl_gym/StreamLabelingSmallShift-v0")
"""The registered environment ids (large-shift and small-shift presets by default)."""

for _id, _scenario in zip(ENV_IDS, ("large-shift", "small-shift"), strict=True):
    register(id=_id, entry_point="wsl_gym.envs.stream_labeling:StreamLabelingEnv",
             vector_entry_point="wsl_gym.envs.vector:StreamLabelingVectorEnv",
             kwargs={"scenario": _scenario})
