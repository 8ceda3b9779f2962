"""Shared fixtures: scenarios rendered once per test session into a temp folder."""

from __future__ import annotations

from pathlib import Path

import pytest

from wsl_gym.data import Scenario, load_scenario
from wsl_gym.data.synthetic import make_scenario


@pytest.fixture(scope="session")
def tiny_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The ``tiny`` preset rendered with seed 0 (read-only for tests: copy before changing)."""
    return make_scenario(
        "tiny", tmp_path_factory.mktemp("scenarios") / "tiny", seed=0, progress=False
    )


@pytest.fixture(scope="session")
def tiny(tiny_dir: Path) -> Scenario:
    return load_scenario(tiny_dir)
