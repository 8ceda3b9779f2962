"""wsl-gym: a Gymnasium environment for learning what a robot should ask a human to label."""

__version__ = "0.1.0"

import warnings

from gymnasium.envs.registration import register

from wsl_gym import _fork, _threads

_fork.register()  # forked workers (AsyncVectorEnv's default) run torch on one thread
_threads.single_threaded_numpy_blas()  # torch's threads do the large products

ENV_IDS = ("wsl_gym/StreamLabeling-v0", "wsl_gym/StreamLabelingSmallShift-v0",
           "wsl_gym/StreamLabeling-v1", "wsl_gym/StreamLabelingSmallShift-v1")
"""The registered environment ids (large-shift and small-shift presets by default); v1's
observation adds class coverage, novelty and pace to v0's (``observation="v1"``)."""

for _id in ENV_IDS:
    register(id=_id, entry_point="wsl_gym.envs.stream_labeling:StreamLabelingEnv",
             vector_entry_point="wsl_gym.envs.vector:StreamLabelingVectorEnv",
             kwargs={"scenario": "small-shift" if "SmallShift" in _id else "large-shift",
                     "observation": _id[-2:]})

# v0 stays a supported id (the paper's observation), not an outdated one: no "out of date,
# consider upgrading to v1" warning from gym.make for it
warnings.filterwarnings("ignore", message=r".*The environment wsl_gym/StreamLabeling\w*-v0 "
                        r"is out of date", category=DeprecationWarning)
