"""Policies of one's own in the benchmark: by import path (here and in the pool's workers)
or entry point, named as given; bad names refused before any seed is fitted."""

from __future__ import annotations

import json
from importlib import metadata

import pytest
from civ_settings import FEW_TRIALS

import baselines.benchmark as benchmark
from baselines.benchmark import (
    ENTRY_POINT_GROUP,
    check_policies,
    make_policy,
    run_benchmark,
)
from baselines.policies import CoinFlip
from wsl_gym.cli import main

EXAMPLE = '''\
"""A policy of one's own: query every k-th AL candidate (no confident detection)."""

from baselines.policies import Policy
from wsl_gym.envs import Action
from wsl_gym.envs.stream_labeling import OBSERVATION_NAMES

AL_CANDIDATE = OBSERVATION_NAMES.index("al_candidate")


class EveryKth(Policy):
    """Stream-based: query the k-th, 2k-th, ... AL candidate of the episode."""

    def __init__(self, k: int = 2) -> None:
        self.k = k

    def reset(self, env) -> None:
        self.candidates = 0  # AL candidates seen this episode

    def predict(self, obs, info) -> int:
        if obs[AL_CANDIDATE] > 0.5:
            self.candidates += 1
            if self.candidates % self.k == 0 and info["budget_left"] > 0:
                return int(Action.QUERY)
        return int(Action.SKIP)
'''
"""The docs' example of a user policy (<= 25 lines), run here as it is shown."""

HELPERS = '''\
from baselines.policies import CoinFlip

K = 3


class Thing:
    """Not a policy: no predict, no reset."""


def seeded(seed):
    return CoinFlip(p=1.0, seed=seed)


def by_trial(t):
    return CoinFlip(p=0.5, seed=100 + t)


def fixed():
    return CoinFlip(p=0.25)


def two(a, b):
    return CoinFlip()
'''

SETTINGS = {"retrain_every": 10, "stream_range": (0, 20), "civ": FEW_TRIALS}


@pytest.fixture
def modules(tmp_path, monkeypatch):
    """``every_kth`` (the example) and ``helpers`` importable from a folder on sys.path."""
    folder = tmp_path / "modules"
    folder.mkdir()
    (folder / "every_kth.py").write_text(EXAMPLE)
    (folder / "helpers.py").write_text(HELPERS)
    monkeypatch.syspath_prepend(str(folder))
    return folder


@pytest.fixture
def no_fitting(monkeypatch):
    """Any env made or seed fitted fails the test: the checks come before them."""
    def fail(*args, **kwargs):
        raise AssertionError("a seed was fitted before the policies were checked")

    monkeypatch.setattr(benchmark, "_make_env", fail)
    monkeypatch.setattr(benchmark, "_make_seeds", fail)
    monkeypatch.setattr("wsl_gym.envs.assets.resolve_scenario", fail)


def test_the_example_runs_in_the_pools_workers_under_its_import_path(modules, tiny_features,
                                                                   tmp_path):
    assert len(EXAMPLE.splitlines()) <= 25
    root = tiny_features[0].root
    rows = run_benchmark([root], 1, [2], tmp_path / "out", jobs=2, settings=SETTINGS,
                         policies=["every_kth:EveryKth", "supervised"], progress=False)
    assert [(r["policy"], r["budget"]) for r in rows] == [("supervised", 0),
                                                          ("every_kth:EveryKth", 2)]
    mine = rows[1]  # built from its import path in a worker, played on all 20 frames
    assert mine["frames"] == 20 and mine["queries_used"] <= 2 and mine["pseudo_labeled"] == 0
    saved = json.loads((tmp_path / "out" / "results.json").read_text())["rows"]
    assert "every_kth:EveryKth" in {r["policy"] for r in saved}
    assert "| tiny | every_kth:EveryKth |" in (tmp_path / "out" / "table1.md").read_text()


def test_the_trial_seed_reaches_a_policy_by_seed_keyword_or_its_one_argument(modules):
    assert make_policy("every_kth:EveryKth", 5).k == 2  # no seed argument: built as is
    assert make_policy("helpers:seeded", 4).seed == 4
    assert make_policy("helpers:by_trial", 4).seed == 104
    assert make_policy("helpers:fixed", 4).p == 0.25
    assert make_policy("baselines.policies:CoinFlip", 7).seed == 7  # a class taking seed=
    assert isinstance(make_policy("coin-flip", 1), CoinFlip)  # paper names first
    with pytest.raises(ValueError, match=r"'helpers:two'.*needs the arguments \['a', 'b'\]"):
        make_policy("helpers:two", 0)


@pytest.mark.parametrize(("name", "message"), [
    ("foo.bar:Baz", r"--policies 'foo.bar:Baz': module 'foo.bar' cannot be imported "
                    r"\(No module named 'foo'\)"),
    ("every_kth:Nope", r"--policies 'every_kth:Nope': module 'every_kth' has no attribute "
                       r"'Nope'"),
    ("helpers:K", r"--policies 'helpers:K': 3 is not a policy class or factory"),
    ("helpers:Thing", r"--policies 'helpers:Thing': <helpers.Thing object .*> is not a "
                      r"policy \(no callable reset, predict, episode_options"),
    ("oracle", r"unknown policies \['oracle'\]; known: .*wsl_gym.policies"),
])
def test_bad_names_are_refused_by_name_before_any_seed_is_fitted(name, message, modules,
                                                                  no_fitting, tmp_path):
    with pytest.raises(ValueError, match=message):
        run_benchmark(["x"], 1, [2], tmp_path, jobs=2, policies=["supervised", name],
                      progress=False)
    assert not (tmp_path / "results.partial.json").exists()


def test_the_cli_refuses_bad_policies_and_models_without_a_run_record_first(
        modules, no_fitting, tmp_path, capsys):
    out = str(tmp_path / "out")
    assert main(["benchmark", "--policies", "supervised,foo.bar:Baz", "--out", out]) == 2
    assert "--policies 'foo.bar:Baz': module 'foo.bar' cannot be imported" in \
        capsys.readouterr().err
    model = tmp_path / "m.zip"
    model.write_bytes(b"PK")  # a model whose run record is missing
    for args in (["benchmark", "--policies", f"fixed-window,{model}"],
                 ["evaluate", "--policy", str(model)]):
        assert main([*args, "--out", out]) == 2
        assert f"{tmp_path / 'm.json'} is missing or has no config.algo" in \
            capsys.readouterr().err
    (tmp_path / "m.json").write_text(json.dumps({"config": {}}))
    with pytest.raises(ValueError, match="m.json is missing or has no config.algo"):
        check_policies([str(model)])
    with pytest.raises(FileNotFoundError, match="no model at"):
        check_policies([str(tmp_path / "none.zip")])


def test_an_installed_packages_policy_is_found_by_its_entry_point_name(
        modules, tiny_features, tmp_path, monkeypatch):
    entries = [metadata.EntryPoint("every-kth", "every_kth:EveryKth", ENTRY_POINT_GROUP),
               metadata.EntryPoint("broken", "nowhere:Policy", ENTRY_POINT_GROUP)]
    real = metadata.entry_points

    def entry_points(**selection):
        if selection == {"group": ENTRY_POINT_GROUP}:
            return metadata.EntryPoints(entries)
        return real(**selection)

    monkeypatch.setattr("importlib.metadata.entry_points", entry_points)
    assert make_policy("every-kth", 0).k == 2
    with pytest.raises(ValueError, match="entry point 'nowhere:Policy' of wsl_gym.policies "
                                         "cannot be loaded"):
        check_policies(["broken"])
    with pytest.raises(ValueError, match=r"entry points of wsl_gym.policies \(\['broken', "
                                         r"'every-kth'\]\)"):
        check_policies(["oracle"])
    root = tiny_features[0].root
    rows = run_benchmark([root], 1, [2], tmp_path, jobs=1, settings=SETTINGS,
                         policies=["every-kth"], progress=False)
    assert [r["policy"] for r in rows] == ["every-kth"]
    assert "| tiny | every-kth |" in (tmp_path / "table1.md").read_text()
