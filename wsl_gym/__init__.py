"""wsl-gym: a Gymnasium environment for learning what a robot should ask a human to label."""

__version__ = "0.1.0"

import warnings

from gymnasium.envs.registration import register

from wsl_gym import _fork, _threads

_fork.register()  # forked workers (AsyncVectorEnv's default) run torch on one thread
_threads.single_threaded_numpy_blas()  # torch's threads do the large products

ENV_IDS = ("wsl_gym/StreamLabeling-v0", "wsl_gym/StreamLabelingSmallShift-v0",
           "wsl_gym/StreamLabeling-v1", "wsl_gym/StreamLabelingSmallShift-v1",
           "wsl_gym/StreamLabeling-v2", "wsl_gym/StreamLabelingSmallShift-v2")
"""The registered environment ids (large-shift and small-shift presets by default); v1's
observation adds class coverage, novelty and pace to v0's (``observation="v1"``), v2's
the budget's size to v1's (``observation="v2"``, for agents over several budgets)."""

for _id in ENV_IDS:
    register(id=_id, entry_point="wsl_gym.envs.stream_labeling:StreamLabelingEnv",
             vector_entry_point="wsl_gym.envs.vector:StreamLabelingVectorEnv",
             kwargs={"scenario": "small-shift" if "SmallShift" in _id else "large-shift",
                     "observation": _id[-2:]})

# v0 and v1 stay supported ids (v0 is the paper's observation), not outdated ones: no "out
# of date, consider upgrading" warning from gym.make for them
warnings.filterwarnings("ignore", message=r".*The environment wsl_gym/StreamLabeling\w*-v[01] "
                        r"is out of date", category=DeprecationWarning)
