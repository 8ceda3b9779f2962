"""The benchmark writes its files, and a rerun with the same seeds gives the same numbers."""

from __future__ import annotations

import json
import sys

import pytest
from civ_settings import FEW_TRIALS

from baselines.benchmark import paper_policies, run_benchmark, table1

POLICIES = ["supervised", "fixed-window", "adaptive-window+ss-positives"]


def test_rerun_gives_the_same_numbers_and_all_files(tiny_features, tmp_path):
    root = tiny_features[0].root
    settings = {"retrain_every": 10, "stream_range": (0, 20), "civ": FEW_TRIALS}
    a = run_benchmark([root], 1, [2], tmp_path / "a", jobs=1, settings=settings,
                      policies=POLICIES, progress=False)
    b = run_benchmark([root], 1, [2], tmp_path / "b", jobs=1, settings=settings,
                      policies=POLICIES, progress=False)
    assert len(a) == 3
    for ra, rb in zip(a, b, strict=True):
        for key in ("policy", "budget", "map_val", "map_test", "queries_used",
                    "queried_frames", "pseudo_labeled", "civ_trials"):
            assert ra[key] == rb[key]
        assert rb["civ_extracted"] <= ra["civ_extracted"] <= ra["civ_trials"]  # b: cached
    # only the SS policy runs CIV
    assert [r["civ_trials"] > 0 for r in a] == [False, False, True]
    for name in ("results.json", "results.csv", "table1.md", "fig3_tiny.png",
                 "al_ss_tiny.png"):
        assert (tmp_path / "a" / name).stat().st_size > 0
    assert len(json.loads((tmp_path / "a" / "results.json").read_text())["rows"]) == 3
    assert "| tiny |" in table1(a)


def test_every_paper_policy_is_listed_and_unknown_ones_refused(tmp_path):
    names = set(paper_policies())
    assert {"supervised", "ss-baseline", "ss-positives", "uniform-random", "k-means",
            "coin-flip", "fixed-window", "adaptive-window"} <= names
    assert sum(n.endswith("+ss-positives") for n in names) == 5
    with pytest.raises(ValueError, match="unknown policies"):
        run_benchmark(["x"], 1, [2], tmp_path, policies=["oracle"])


def test_unknown_engines_and_a_missing_ray_are_refused_by_name(tmp_path, monkeypatch, capsys):
    from wsl_gym.cli import main

    with pytest.raises(ValueError, match="unknown engine 'dask'; known: process, ray"):
        run_benchmark(["x"], 1, [2], tmp_path, engine="dask")
    with pytest.raises(ValueError, match="address .'auto'. needs the ray engine"):
        run_benchmark(["x"], 1, [2], tmp_path, address="auto")
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the extra were not installed
    hint = r"the ray engine needs Ray: pip install 'wsl-gym\[distributed\]'"
    with pytest.raises(ImportError, match=hint):
        run_benchmark(["x"], 1, [2], tmp_path, engine="ray")
    (tmp_path / "scenario.json").write_text("{}")  # the check comes before any work
    assert main(["benchmark", "--scenario", str(tmp_path), "--engine", "ray",
                 "--out", str(tmp_path)]) == 2
    assert "needs Ray: pip install" in capsys.readouterr().err


def test_an_interrupted_run_resumes_without_rerunning_finished_rows(tiny_features, tmp_path):
    root = tiny_features[0].root
    first = run_benchmark([root], 1, [2], tmp_path, jobs=1, policies=["supervised"],
                          progress=False)
    marked = {**first[0], "map_test": -1.0}  # a row the rerun must keep, not recompute
    (tmp_path / "results.partial.json").write_text(json.dumps({"rows": [marked]}))
    rows = run_benchmark([root], 1, [2], tmp_path, jobs=1,
                         policies=["supervised", "fixed-window"], progress=False)
    assert [r["policy"] for r in rows] == ["supervised", "fixed-window"]
    assert rows[0]["map_test"] == -1.0
    assert not (tmp_path / "results.partial.json").exists()
    # other settings: the partial rows are not reused
    (tmp_path / "results.partial.json").write_text(json.dumps({"rows": [marked]}))
    rows = run_benchmark([root], 1, [2], tmp_path, jobs=1, policies=["supervised"],
                         settings={"retrain_every": 30}, progress=False)
    (supervised,) = [r for r in rows if r["policy"] == "supervised"]
    assert supervised["map_test"] == first[0]["map_test"]


def test_a_rerun_replaces_only_the_rows_it_runs(tmp_path):
    """Rows of other budgets or trials of the same policy stay in results.json."""
    from baselines.benchmark import _previous_rows

    rows = [{"scenario": "w", "policy": "coin-flip", "budget": b, "trial": t}
            for b in (5, 10) for t in (0, 1)]
    (tmp_path / "results.json").write_text(json.dumps({"rows": rows}))
    kept = _previous_rows(tmp_path, {("w", "coin-flip", 10, 0), ("w", "k-means", 5, 0)})
    assert [(r["budget"], r["trial"]) for r in kept] == [(5, 0), (5, 1), (10, 1)]


def test_rows_of_an_interrupted_run_are_kept_and_old_results_never_resumed(tiny_features,
                                                                           tmp_path):
    """A partial file's rows of other jobs survive the next run; a results.json row of a
    job that runs is recomputed (only an interrupted run's rows are resumed)."""
    root = tiny_features[0].root
    first = run_benchmark([root], 1, [2], tmp_path, jobs=1, policies=["supervised"],
                          progress=False)
    stale = {**first[0], "map_test": -1.0}
    (tmp_path / "results.json").write_text(json.dumps({"rows": [stale]}))
    other = {**first[0], "policy": "coin-flip", "budget": 9, "map_test": -2.0}
    (tmp_path / "results.partial.json").write_text(json.dumps({"rows": [other]}))
    rows = run_benchmark([root], 1, [2], tmp_path, jobs=1, policies=["supervised"],
                         progress=False)
    assert sorted((r["policy"], r["map_test"]) for r in rows) == [
        ("coin-flip", -2.0), ("supervised", first[0]["map_test"])]
