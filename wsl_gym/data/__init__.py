"""Scenarios on disk: frames, boxes and the four splits, in VOC, COCO or YCB-Video layout."""

from pathlib import Path

from wsl_gym.data.formats import VocWriter, load_coco, load_voc, load_ycb, verify_checksums
from wsl_gym.data.scenario import SPLITS, Frame, Scenario, ScenarioError


def load_scenario(path: str | Path, on_error: str = "raise") -> Scenario:
    """Read a scenario directory in the VOC devkit layout (see `wsl_gym.data.formats.voc`)."""
    return load_voc(path, on_error=on_error)


__all__ = [
    "SPLITS", "Frame", "Scenario", "ScenarioError", "VocWriter", "load_coco", "load_scenario",
    "load_voc", "load_ycb", "verify_checksums",
]
