"""Learned agents: train + evaluate round-trip, determinism, refused models (the Ray
sweep is in test_ray.py)."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO

import wsl_gym
from baselines.agents import (
    TrainConfig,
    checkpoints,
    heldout_gains,
    load_agent,
    make_vec_env,
    stream_split,
    train,
)
from baselines.benchmark import run_benchmark
from baselines.evaluation import run_episode
from wsl_gym.cli import main

# CIV is tested elsewhere; the model sees observation v1, which loading, the benchmark and
# evaluate must then give it
MODEL_ENV = ["--window", "20", "--budget", "3", "--no-civ", "--observation", "v1"]
HYPER = {"n_steps": 64, "batch_size": 32, "n_epochs": 2}


@pytest.fixture(scope="module")
def root(tiny_features):
    return tiny_features[0].root


@pytest.fixture(scope="module")
def model(root, tmp_path_factory):
    out = tmp_path_factory.mktemp("models") / "mppo"
    code = main(["train", "--algo", "maskable_ppo", "--scenario", str(root), "--timesteps",
                 "192", "--n-envs", "1", "--eval-every", "128", "--eval-episodes", "1",
                 "--out", str(out), "--hyperparameters", json.dumps(HYPER), *MODEL_ENV])
    assert code == 0
    return out.with_suffix(".zip")


def test_train_writes_a_loadable_model_and_its_run(model, root):
    record = json.loads(model.with_suffix(".json").read_text())
    assert record["config"]["algo"] == "maskable_ppo"
    assert record["env_steps"] >= 192
    assert record["train_range"] == [0, 40] and record["validation_range"] == [40, 60]
    assert record["evaluations"], "the periodic evaluation never ran"
    assert record["observation_shape"] == [18]
    with pytest.raises(ValueError, match="observation_space"):
        load_agent(model, gym.make(wsl_gym.ENV_IDS[0], scenario=root, window=20, budget=3))
    env = gym.make("wsl_gym/StreamLabeling-v1", scenario=root, window=20, budget=3)
    agent = load_agent(model, env)
    obs, info = env.reset(seed=0)
    agent.reset(env)
    assert agent.predict(obs, info) in (0, 1, 2)


def test_evaluation_is_deterministic_by_seed_and_joins_the_tables(model, root, tmp_path):
    runs = [run_benchmark([root], 1, [2, 4], tmp_path / name, jobs=1, policies=[str(model)],
                          progress=False) for name in ("a", "b")]
    assert [r["policy"] for r in runs[0]] == ["maskable_ppo:mppo"] * 2
    for ra, rb in zip(*runs, strict=True):
        for key in ("map_test", "queries_used", "queried_frames", "pseudo_labeled"):
            assert ra[key] == rb[key]
    assert [r["queries_used"] <= r["budget"] for r in runs[0]] == [True, True]
    table = (tmp_path / "a" / "table1.md").read_text()
    assert "| tiny | maskable_ppo:mppo |" in table
    # a paper policy run later into the same folder keeps the agent's rows
    run_benchmark([root], 1, [2], tmp_path / "a", jobs=1, policies=["fixed-window"],
                  progress=False)
    rows = json.loads((tmp_path / "a" / "results.json").read_text())["rows"]
    assert {r["policy"] for r in rows} == {"maskable_ppo:mppo", "fixed-window"}


def test_cli_evaluate_adds_rows(model, root, tmp_path, capsys):
    assert main(["evaluate", "--policy", str(model), "--scenario", str(root), "--trials", "1",
                 "--budgets", "1", "--out", str(tmp_path), "--jobs", "1"]) == 0
    assert "1 rows of maskable_ppo:mppo" in capsys.readouterr().out


def test_a_model_for_another_observation_size_is_refused(root, tmp_path):
    path = tmp_path / "cartpole.zip"
    PPO("MlpPolicy", "CartPole-v1", device="cpu").save(path)
    path.with_suffix(".json").write_text(json.dumps({"config": {"algo": "ppo"}}))
    env = gym.make(wsl_gym.ENV_IDS[0], scenario=root, window=20)
    with pytest.raises(ValueError, match="observation_space"):
        load_agent(path, env)
    with pytest.raises(FileNotFoundError, match="no model"):
        load_agent(tmp_path / "missing.zip", env)


def test_cached_action_masks_are_the_envs_own_through_autoresets(root):
    """MaskablePPO's masks come from the step infos: the same as asking each env."""
    venv = make_vec_env(str(root), {"window": 6, "budget": 2, "cross_validate": False},
                        n_envs=1, seed=0)
    venv.reset()
    rng = np.random.default_rng(0)
    for _ in range(20):  # three episodes and more
        cached = venv.env_method("action_masks")
        np.testing.assert_array_equal(cached, venv.venv.env_method("action_masks"))
        venv.step(np.array([rng.choice(np.flatnonzero(cached[0]))]))
    venv.close()


def test_bad_training_settings_are_refused(root):
    with pytest.raises(ValueError, match="unknown algorithm"):
        TrainConfig(algo="sac")
    with pytest.raises(ValueError, match="train_share"):
        TrainConfig(train_share=1.0)
    assert stream_split(str(root), 0.5) == ((0, 30), (30, 60))


@pytest.mark.parametrize("algo", ["ppo", "a2c", "dqn"])
def test_every_algorithm_trains(algo, root, tmp_path):
    hyper = {"ppo": HYPER, "a2c": {"n_steps": 8}, "dqn": {"learning_starts": 16}}[algo]
    config = TrainConfig(algo=algo, scenario=str(root), timesteps=70, n_envs=1,
                         env={"window": 20, "budget": 3, "cross_validate": False},
                         eval_every=64, eval_episodes=1, hyperparameters=hyper)
    record = train(config, tmp_path / algo, progress=False)
    # SB3 rounds up to whole rollouts (64 steps for this PPO, 8 for A2C, train_freq 4 for
    # DQN): what train announced is what SB3 ran
    assert record["env_steps"] == record["timesteps_planned"] == {"ppo": 128, "a2c": 72,
                                                                  "dqn": 72}[algo]
    # DQN's sampled actions are exploration from numpy's global generator: it is evaluated
    # greedily, so that every algorithm's evaluation repeats by seed
    env = gym.make(wsl_gym.ENV_IDS[0], scenario=root, window=20, budget=3, cross_validate=False)
    agent = load_agent(tmp_path / f"{algo}.zip", env)
    assert agent.deterministic == (algo == "dqn")
    runs = [run_episode(agent, env, seed=3) for _ in range(2)]
    assert runs[0]["queried_frames"] == runs[1]["queried_frames"]
    assert runs[0]["map_test"] == runs[1]["map_test"]



def test_learning_curves_pool_seeds_into_one_band(model, tmp_path, capsys):
    """`wsl-gym curves` draws one curve per agent: NAME_s0 and NAME_s1 are its seeds."""
    record = json.loads(model.with_suffix(".json").read_text())
    for seed, shift in ((0, 0.0), (1, 1.0)):
        moved = [{**e, "mean_return": e["mean_return"] + shift} for e in record["evaluations"]]
        (tmp_path / f"agent_s{seed}.json").write_text(json.dumps({**record,
                                                                  "evaluations": moved}))
    (tmp_path / "other.json").write_text(json.dumps(record))
    out = tmp_path / "curves.png"
    models = [tmp_path / n for n in ("agent_s0.zip", "agent_s1.zip", "other.zip")]
    assert main(["curves", "--models", *map(str, models), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "2 agent(s) (agent: 2 seed(s), other: 1 seed(s))" in capsys.readouterr().out
    assert main(["curves", "--models", str(tmp_path / "missing.zip"), "--out", str(out)]) == 2
    assert "missing.json is missing or holds no evaluations" in capsys.readouterr().err


def test_heldout_gains_are_the_benchmarks_gain_over_supervised(model, root, tmp_path, capsys):
    """Each checkpoint plays the benchmark's episode: its gain is the benchmark's test mAP
    of the model minus Supervised's, trial by trial; `curves --heldout` draws them."""
    copy = tmp_path / "agent_s0.zip"
    copy.write_bytes(model.read_bytes())
    copy.with_suffix(".json").write_text(model.with_suffix(".json").read_text())
    (tmp_path / "agent_s0_checkpoints").mkdir()
    (tmp_path / "agent_s0_checkpoints" / "agent_s0_64_steps.zip").write_bytes(model.read_bytes())
    steps = json.loads(model.with_suffix(".json").read_text())["env_steps"]
    assert [s for s, _ in checkpoints(copy)] == [64, steps]
    gains = heldout_gains(copy, root, trials=2, window=20)
    rows = run_benchmark([root], 2, [3], tmp_path / "bench", jobs=1, progress=False,
                         policies=["supervised", str(copy)], settings={"window": 20})
    test = {(r["policy"], r["trial"]): r["map_test"] for r in rows}
    expected = [100 * (test["maskable_ppo:agent_s0", t] - test["supervised", t]) for t in (0, 1)]
    assert gains[64] == gains[steps] == pytest.approx(expected, abs=1e-9)
    out = tmp_path / "curves.png"
    assert main(["curves", "--models", str(copy), "--out", str(out), "--heldout", str(root),
                 "--trials", "1", "--window", "20"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
