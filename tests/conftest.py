"""Shared fixtures: scenarios rendered once per test session into a temp folder; the
fresh-machine subprocesses of test_safe_start.py started as the session begins."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest

from wsl_gym.data import Scenario, load_scenario
from wsl_gym.data.synthetic import make_scenario
from wsl_gym.features.cache import SplitFeatures, load_features, prepare_features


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


FRESH_STARTS = pytest.StashKey[dict]()
"""test_safe_start's fresh-home runs, when this session started them."""


def pytest_collection_finish(session: pytest.Session) -> None:
    """Start test_safe_start's fresh-home subprocesses when its tests are selected: each
    renders, prepares and fits ``tiny`` on one core for ~40 s, beside the rest of the
    suite (which leaves a core idle much of the time); its tests then await them."""
    if any(item.path.name == "test_safe_start.py" for item in session.items):
        from test_safe_start import start_fresh_homes

        folder = Path(tempfile.mkdtemp(prefix="wsl-gym-fresh-homes-"))
        session.config.stash[FRESH_STARTS] = {**start_fresh_homes(folder), "folder": folder}


def pytest_sessionfinish(session: pytest.Session) -> None:
    runs = session.config.stash.get(FRESH_STARTS, None)
    if runs is not None:
        from test_safe_start import stop

        stop(runs)
        shutil.rmtree(runs["folder"], ignore_errors=True)
