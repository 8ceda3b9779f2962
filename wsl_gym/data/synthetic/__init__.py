"""The synthetic handheld -> table-top world (stands in for iCubWorld and YCB-Video)."""

from wsl_gym.data.synthetic.generate import is_intact, make_scenario, world_classes
from wsl_gym.data.synthetic.presets import PRESETS, WorldConfig, get_preset

__all__ = ["PRESETS", "WorldConfig", "get_preset", "is_intact", "make_scenario", "world_classes"]
