"""The model zoo: every shipped model loads and acts in the env it was trained for, is
listed by ``wsl-gym zoo`` and runs through ``evaluate --policy zoo:NAME``; ``add`` picks
the seed with the best validation score."""

from __future__ import annotations

import json

import gymnasium as gym
import pytest

from baselines.agents import load_agent
from wsl_gym import zoo
from wsl_gym.cli import main


@pytest.fixture(scope="module")
def root(tiny_features):
    return tiny_features[0].root


def test_the_zoo_ships_models_with_their_run_records():
    assert zoo.names(), "the package ships no zoo model"
    total = 0
    for name in zoo.names():
        record = json.loads(zoo.path(name).with_suffix(".json").read_text())
        assert record["config"]["algo"] and record["env_steps"] >= 200_000
        picked = record["zoo"]
        assert picked["candidates"][picked["picked"]] == max(picked["candidates"].values())
        assert round(zoo.validation_score(record), 4) == picked["candidates"][picked["picked"]]
        total += zoo.path(name).stat().st_size
    assert total < 8 * 2**20, "the zoo should stay a few MB"


@pytest.mark.parametrize("name", zoo.names())
def test_every_zoo_model_acts_in_its_env(name, root):
    config = json.loads(zoo.path(name).with_suffix(".json").read_text())["config"]["env"]
    env = gym.make(f"wsl_gym/StreamLabeling-{config['observation']}", scenario=root, window=20,
                   budget=config["budget"], cross_validate=False,
                   allow_pseudo_label=config["allow_pseudo_label"])
    agent = load_agent(f"zoo:{name}", env)
    obs, info = env.reset(seed=0)
    agent.reset(env)
    for _ in range(5):
        action = agent.predict(obs, info)
        assert action in (0, 1, 2)
        valid = bool(info["action_mask"][action])  # a model without masks may pick a masked one
        obs, _, terminated, truncated, info = env.step(action)
        assert info["invalid_action"] == (not valid) and not (terminated or truncated)


def test_cli_lists_the_zoo_name_first_and_evaluates_a_zoo_model(root, tmp_path, capsys):
    assert main(["zoo"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == zoo.names()
    name = zoo.names()[0]
    assert main(["evaluate", "--policy", f"zoo:{name}", "--scenario", str(root), "--trials",
                 "1", "--budgets", "2", "--window", "20", "--out", str(tmp_path),
                 "--jobs", "1"]) == 0
    out = capsys.readouterr().out
    rows = json.loads((tmp_path / "results.json").read_text())["rows"]
    algo = json.loads(zoo.path(name).with_suffix(".json").read_text())["config"]["algo"]
    assert [r["policy"] for r in rows] == [f"{algo}:{name}"]
    assert f"1 rows of {algo}:{name}" in out


def test_an_unknown_zoo_name_is_refused_with_the_known_ones(root, tmp_path, capsys):
    with pytest.raises(ValueError, match="no zoo model 'nope'.*" + zoo.names()[0]):
        load_agent("zoo:nope")
    assert main(["evaluate", "--policy", "zoo:nope", "--scenario", str(root), "--out",
                 str(tmp_path)]) == 2
    assert "no zoo model 'nope'" in capsys.readouterr().err


def _run(folder, seed, returns):
    model = folder / f"agent_s{seed}.zip"
    model.write_bytes(f"model of seed {seed}".encode())
    record = {"config": {"algo": "ppo", "seed": seed,
                         "scenario": "scenarios/x,scenarios/y",
                         "env": {"budget": 10, "window": 300, "observation": "v1"}},
              "env_steps": 1000, "evaluations": [{"timesteps": 100 * (k + 1), "mean_return": r}
                                                 for k, r in enumerate(returns)]}
    model.with_suffix(".json").write_text(json.dumps(record))
    return model


def test_add_picks_the_best_mean_of_the_last_evaluations(tmp_path):
    runs = {0: [9.0, 0, 0, 0, 0, 1.0], 1: [0, 0.5, 0.5, 0.5, 0.5, 0.5], 2: [0, 0, 0, 0, 0, 0.9]}
    models = [_run(tmp_path, seed, returns) for seed, returns in runs.items()]
    # by brute force: the mean of the last 5 returns of each seed
    best = max(runs, key=lambda s: sum(runs[s][-5:]) / 5)
    zoo_dir = tmp_path / "zoo"
    target = zoo.add("agent", models, zoo_dir)
    assert best == 1 and target.read_bytes() == b"model of seed 1"
    assert zoo.names(zoo_dir) == ["agent"]
    assert json.loads(target.with_suffix(".json").read_text())["zoo"]["picked"] == "agent_s1"
    assert zoo.describe("agent", zoo_dir).startswith("agent  ppo  observation v1  "
                                                     "query+pseudo-label  budget 10")
    assert "(seed 1, best of 3)" in zoo.describe("agent", zoo_dir)
    assert "trained on x,y  1,000 env steps" in zoo.describe("agent", zoo_dir)  # two worlds
    record = json.loads(target.with_suffix(".json").read_text())
    record["config"]["env"]["budgets"] = [10, 40]
    target.with_suffix(".json").write_text(json.dumps(record))
    assert "query+pseudo-label  budgets 10,40  window 300" in zoo.describe("agent", zoo_dir)
    with pytest.raises(ValueError, match="zoo name"):
        zoo.add("bad name", models, zoo_dir)
    with pytest.raises(FileNotFoundError, match="run record"):
        zoo.add("agent", [tmp_path / "missing.zip"], zoo_dir)
