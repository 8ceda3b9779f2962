"""The benchmark's ray engine and the sweep on one local Ray (2 CPUs, no dashboard)."""

from __future__ import annotations

import json
import os

import pytest

# read when ray is imported: its processes talk over 127.0.0.1 only (not this machine's
# network address), and send no usage statistics
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
ray = pytest.importorskip("ray")

from baselines.benchmark import run_benchmark  # noqa: E402
from wsl_gym.cli import main  # noqa: E402

POLICIES = ["supervised", "fixed-window", "coin-flip"]  # no SS: minutes an episode here
SETTINGS = {"retrain_every": 30}


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    """One local Ray for all the Ray tests, which are here (``address="local"``: never a
    cluster found on this machine), shut down after them; the engine and the sweep use
    it instead of starting their own."""
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def root(tiny_features):
    return tiny_features[0].root


def _rows(out) -> list[dict]:
    """results.json's rows less their costs (wall-clock time, and the stitched images CIV
    extracted: a second run finds the first one's in the cache)."""
    rows = json.loads((out / "results.json").read_text())["rows"]
    return [{k: v for k, v in r.items() if k not in ("wall_seconds", "civ_extracted")}
            for r in rows]


def test_the_ray_engine_writes_the_process_pools_rows(root, tmp_path):
    """Two trials (so each worker changes env, and coin-flip its seed) x three policies,
    rows in the same order."""
    for engine in ("process", "ray"):
        run_benchmark([root], 2, [2], tmp_path / engine, jobs=2, settings=SETTINGS,
                      policies=POLICIES, progress=False, engine=engine)
    assert len(_rows(tmp_path / "ray")) == 6
    assert _rows(tmp_path / "ray") == _rows(tmp_path / "process")
    assert ((tmp_path / "ray" / "table1.md").read_text()
            == (tmp_path / "process" / "table1.md").read_text())


def test_benchmark_engine_ray_on_the_command_line_resumes(root, tmp_path, capsys):
    """A partial row is kept, not rerun; the other job runs on Ray; the partial file goes."""
    def benchmark(policies: str) -> int:
        return main(["benchmark", "--scenario", str(root), "--trials", "1", "--budgets", "2",
                     "--policies", policies, "--out", str(tmp_path), "--jobs", "2",
                     "--engine", "ray"])

    assert benchmark("supervised") == 0
    first = json.loads((tmp_path / "results.json").read_text())["rows"][0]
    marked = {**first, "map_test": -1.0}
    (tmp_path / "results.partial.json").write_text(json.dumps({"rows": [marked]}))
    assert benchmark("supervised,fixed-window") == 0
    rows = json.loads((tmp_path / "results.json").read_text())["rows"]
    assert [(r["policy"], r["map_test"] == -1.0) for r in rows] == [
        ("supervised", True), ("fixed-window", False)]
    assert not (tmp_path / "results.partial.json").exists()
    assert "2 rows in" in capsys.readouterr().out


def test_two_trial_sweep_runs_locally(root, tmp_path):
    from baselines.sweep import sweep

    results = sweep("ppo", root, timesteps=64, samples=2, seeds=[0, 1], out=tmp_path,
                    env={"window": 20, "budget": 3, "cross_validate": False},
                    hyperparameters={"n_steps": 32, "batch_size": 32, "n_epochs": 1})
    assert len(results) == 4
    assert sorted((r["set"], r["seed"]) for r in results) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert results[0]["set_mean_return"] >= results[-1]["set_mean_return"]
    for r in results:  # each set trained with both seeds, with the same hyper-parameters
        twin = next(x for x in results if x["set"] == r["set"] and x["seed"] != r["seed"])
        assert twin["hyperparameters"] == r["hyperparameters"]
        assert r["set_mean_return"] == pytest.approx(
            (r["validation_return"] + twin["validation_return"]) / 2)
        assert {"learning_rate", "gamma", "ent_coef"} <= set(r["hyperparameters"])
        assert (tmp_path / r["model"]).exists()
    assert ray.is_initialized()  # the module's Ray, left running for the next test
