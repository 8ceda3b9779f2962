"""The `wsl-gym` command: every subcommand has --help, the scenario commands run, bad input
gives exit code 2 and a message naming the culprit."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

from wsl_gym.cli import build_parser, main

SUBCOMMANDS = ["make-scenario", "show-scenario", "train-rpn", "prepare", "seed", "benchmark",
               "train", "evaluate", "compare", "curves", "diagnose", "sweep", "zoo", "demo",
               "cache"]


def test_every_subcommand_is_listed():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert sorted(sub.choices) == sorted(SUBCOMMANDS)


@pytest.mark.parametrize("command", SUBCOMMANDS)
def test_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([command, "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "usage: wsl-gym " + command in out
    assert "%%" not in out  # a description is printed as written, not %-formatted


def test_make_and_show_scenario(tmp_path, capsys):
    out = tmp_path / "tiny"
    assert main(["make-scenario", "tiny", "--out", str(out), "--jobs", "1"]) == 0
    sheet = tmp_path / "sheet.png"
    assert main(["show-scenario", str(out), "--out", str(sheet)]) == 0
    text = capsys.readouterr().out
    assert "labeled" in text and "boxes per class" in text
    assert sheet.stat().st_size > 1000


def test_bad_input_exits_2_naming_the_culprit(tmp_path, capsys):
    assert main(["show-scenario", str(tmp_path / "nowhere")]) == 2
    assert "nowhere/scenario.json" in capsys.readouterr().err
    assert main(["make-scenario", "huge", "--out", str(tmp_path / "x")]) == 2
    assert "unknown preset 'huge'" in capsys.readouterr().err


def test_seed_prints_and_writes_the_figures(tiny_features, tmp_path, capsys):
    scenario, _ = tiny_features
    out = tmp_path / "seed.json"
    assert main(["seed", str(scenario.root), "--seeds", "0", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "seed   test mAP" in text and "oracle test mAP" in text
    figures = json.loads(out.read_text())
    run = figures["runs"][0]
    assert 0 <= run["seed_map_test"] <= 1 and run["oracle_map_test"] > run["seed_map_test"]
    assert figures["summary"]["seed_map_test"]["std"] == 0.0


def test_seed_without_features_says_what_to_run(tiny_dir, capsys):
    assert main(["seed", str(tiny_dir)]) == 2
    assert "wsl-gym prepare" in capsys.readouterr().err


def test_compare_writes_agents_md_and_refuses_results_without_agents(tmp_path, capsys):
    rows = [{"scenario": "w", "policy": p, "budget": 10, "trial": t, "map_test": m}
            for p, m in (("k-means", 0.8), ("adaptive-window", 0.7), ("ppo:a_s0", 0.6))
            for t in range(2)]
    (tmp_path / "results.json").write_text(json.dumps({"rows": rows[:4]}))
    assert main(["compare", "--results", str(tmp_path), "--budgets", "10"]) == 2
    assert "no rows of a trained agent" in capsys.readouterr().err
    (tmp_path / "results.json").write_text(json.dumps({"rows": rows}))
    assert main(["compare", "--results", str(tmp_path), "--budgets", "10"]) == 0
    table = (tmp_path / "agents.md").read_text()
    assert "| w | ppo:a | learned | 60.0 ± 0.0 |" in table
    assert main(["compare", "--results", str(tmp_path / "none")]) == 2
    assert "none/results.json" in capsys.readouterr().err


def test_diagnose_writes_diagnostics_md(tiny_features, tmp_path, capsys):
    root = tiny_features[0].root
    errors = {"correct": 1, "localisation": 0, "confusion": 0, "background": 1, "ignored": 0,
              "n_boxes": 2}
    rows = [{"scenario": root.name, "policy": "ss-baseline", "budget": 0, "trial": 0,
             "map_test": 0.5, "test_errors": errors},
            {"scenario": root.name, "policy": "k-means", "budget": 2, "trial": 0,
             "map_test": 0.5, "queries_used": 2, "queried_frames": [3, 40]}]
    (tmp_path / "results.json").write_text(json.dumps({"rows": rows}))
    assert main(["diagnose", "--results", str(tmp_path), "--scenario", str(root)]) == 0
    text = (tmp_path / "diagnostics.md").read_text()
    assert "| tiny | ss-baseline | 0 | 1 | 50.0 | 50% |" in text
    assert "| tiny | k-means | 2 | 2.0 |" in text
    assert main(["diagnose", "--results", str(tmp_path / "none")]) == 2
    assert "none/results.json" in capsys.readouterr().err


def test_training_env_settings_carry_the_label_cost(tiny_features):
    from wsl_gym.cli import _env_settings

    args = build_parser().parse_args(["train", "--out", "m", "--query-only", "--label-cost", "0"])
    settings = _env_settings(args)
    assert settings["label_cost"] == 0.0 and not settings["allow_pseudo_label"]
    rewards = []
    for cost in (0.0, 0.1):
        env = gym.make("wsl_gym/StreamLabeling-v0", scenario=tiny_features[0].root,
                       **{**settings, "label_cost": cost})
        env.reset(seed=0)
        rewards.append(env.step(1)[1])  # the same query, charged 0 and 0.1
    assert rewards[0] - rewards[1] == pytest.approx(0.1)


def test_civ_rows_on_disk_reaches_the_env_of_train_benchmark_and_evaluate(tiny_features):
    from wsl_gym.cli import _benchmark_settings, _env_settings

    parser = build_parser()
    train = parser.parse_args(["train", "--out", "m", "--civ-rows-on-disk"])
    bench = parser.parse_args(["benchmark", "--window", "30", "--civ-rows-on-disk"])
    evaluate = parser.parse_args(["evaluate", "--policy", "m.zip", "--civ-rows-on-disk"])
    assert _env_settings(train)["civ_rows_on_disk"]
    assert _benchmark_settings(bench) == {"window": 30, "civ_rows_on_disk": True}
    assert _benchmark_settings(evaluate) == {"civ_rows_on_disk": True}
    # off by default, and then absent: the run records and rows of earlier runs still match
    assert "civ_rows_on_disk" not in _env_settings(parser.parse_args(["train", "--out", "m"]))
    assert _benchmark_settings(parser.parse_args(["benchmark"])) == {}
    env = gym.make("wsl_gym/StreamLabeling-v0", scenario=tiny_features[0].root,
                   **_benchmark_settings(bench))
    assert env.unwrapped.civ.rows_on_disk


def test_civ_and_seed_row_settings_reach_the_env_only_when_named(tiny_features):
    from wsl_gym.cli import _benchmark_settings, _env_settings

    parser = build_parser()
    flags = ["--civ-rows", "int16", "--civ-proposals", "100", "--seed-rows", "float32"]
    train = parser.parse_args(["train", "--out", "m", *flags])
    bench = parser.parse_args(["benchmark", *flags])
    evaluate = parser.parse_args(["evaluate", "--policy", "m.zip", "--civ-proposals", "50"])
    assert _env_settings(train)["civ"] == {"rows": "int16", "proposals": 100}
    assert _env_settings(train)["seed_rows"] == "float32"
    assert _benchmark_settings(bench) == {"civ": {"rows": "int16", "proposals": 100},
                                          "seed_rows": "float32"}
    assert _benchmark_settings(evaluate) == {"civ": {"proposals": 50}}
    assert "civ" not in _env_settings(parser.parse_args(["train", "--out", "m"]))
    env = gym.make("wsl_gym/StreamLabeling-v0", scenario=tiny_features[0].root,
                   **_benchmark_settings(bench))
    assert env.unwrapped.civ.config.rows == "int16"
    assert env.unwrapped.civ.config.proposals == 100
    env.reset(seed=0)
    assert env.unwrapped._val._kernel.dtype == np.float32  # the default is int16
    assert gym.make("wsl_gym/StreamLabeling-v0", scenario=tiny_features[0].root
                    ).unwrapped.config.seed_rows == "int16"
    with pytest.raises(SystemExit):
        parser.parse_args(["train", "--out", "m", "--civ-proposals", "0"])


def test_seed_figures_share_the_envs_caches(tiny_features, tmp_path):
    """`wsl-gym seed` (and the demo's step 4) fit the seed and its kernel rows into the
    caches an env reads, with the figures of a seed fitted apart from any cache."""
    from shutil import copytree

    from wsl_gym.data import load_scenario
    from wsl_gym.detector.figures import seed_figures
    from wsl_gym.detector.online import DetectorConfig
    from wsl_gym.detector.protocol import seed_detector
    from wsl_gym.envs.assets import load_assets
    from wsl_gym.features.cache import load_features

    scenario, _ = tiny_features
    root = copytree(scenario.root, tmp_path / "tiny",
                    ignore=lambda _, names: [n for n in names if n.startswith("seed-")])
    run = seed_figures(root, seeds=[1], progress=False)["runs"][0]
    assert run["fit_seconds"] > 0
    again = load_assets(root, DetectorConfig(seed=1))
    assert again.fit_seconds is None  # loaded, not fitted
    assert all(again.cache.with_name(f"{again.cache.name}.{s}.kernel-int16.npy").exists()
               for s in ("stream", "val", "test"))
    loaded = load_scenario(root)
    direct = seed_detector(loaded, load_features(loaded), DetectorConfig(seed=1))
    test = direct.bank(load_features(loaded)["test"], loaded.test)
    assert run["seed_map_test"] == pytest.approx(direct.evaluate(test).map, abs=1e-9)
    assert again.seed.evaluate(again.bank("test")).map == run["seed_map_test"]


def test_a_reader_that_leaves_the_pipe_stops_the_command_quietly(monkeypatch, capsys):
    """`wsl-gym cache list | head`: stdout closed under the command is exit 141 and no
    error message, not a traceback or "error: Broken pipe"."""
    import wsl_gym.cli as cli

    def closed(args):
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(cli, "_cmd_cache_list", closed)  # main builds its parser after this
    assert cli.main(["cache", "list"]) == 141
    assert capsys.readouterr().err == ""


def test_progress_off_a_terminal_is_plain_lines_and_nothing_under_ci(monkeypatch, capsys):
    """A log (stderr not a terminal: nohup, a batch job) gets whole lines, one per interval
    and one at the end, with the count; ``CI=true`` gets nothing at all."""
    from wsl_gym._progress import ProgressLines, progress_bar

    monkeypatch.delenv("CI", raising=False)
    with progress_bar(5, "benchmark", unit="episode") as bar:  # capsys: not a terminal
        assert isinstance(bar, ProgressLines)
        for _ in range(5):
            bar.update()
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("benchmark: 100%") and "5/5" in lines[0]
    with ProgressLines(3, "train", "step", interval=0.0) as bar:
        for _ in range(3):
            bar.update()
    lines = capsys.readouterr().err.splitlines()
    assert [line.split()[2] for line in lines] == ["1/3", "2/3", "3/3"]
    monkeypatch.setenv("CI", "true")
    with progress_bar(2, "benchmark") as bar:
        bar.update(2)
    assert capsys.readouterr().err == ""
