"""Shared fixtures: scenarios rendered once per test session into a temp folder."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from wsl_gym.data import Scenario, load_scenario
from wsl_gym.data.synthetic import make_scenario
from wsl_gym.features.cache import SplitFeatures, load_features, prepare_features

pytest_plugins = ["wsl_gym.testing"]  # the stream_env_checker fixture, as users enable it


@pytest.fixture(scope="session")
def tiny_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The ``tiny`` preset rendered with seed 0 (read-only for tests: copy before changing)."""
    return make_scenario(
        "tiny", tmp_path_factory.mktemp("scenarios") / "tiny", seed=0, progress=False
    )


@pytest.fixture(scope="session")
def tiny(tiny_dir: Path) -> Scenario:
    return load_scenario(tiny_dir)


@pytest.fixture(scope="session")
def tiny_features(tiny_dir: Path, tmp_path_factory: pytest.TempPathFactory
                  ) -> tuple[Scenario, dict[str, SplitFeatures]]:
    """A copy of ``tiny`` with its feature cache prepared, and the loaded features."""
    root = tmp_path_factory.mktemp("prepared") / "tiny"
    shutil.copytree(tiny_dir, root)
    scenario = load_scenario(root)
    prepare_features(scenario, progress=False)
    return scenario, load_features(scenario)


@pytest.fixture
def torch_threads():
    """``torch.set_num_threads`` for the test; this process's count is restored after."""
    before = torch.get_num_threads()
    yield torch.set_num_threads
    torch.set_num_threads(before)
