"""Learned agents: train + evaluate round-trip, determinism, refused models (the Ray
sweep is in test_ray.py)."""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import EvalCallback

import wsl_gym
from baselines.agents import (
    RUN_STATE,
    TRAINING_LOCK,
    ResumableCheckpoints,
    TrainConfig,
    checkpoint_folder,
    checkpoints,
    evaluation_on_free_cores,
    heldout_gains,
    heldout_reference_gains,
    load_agent,
    make_vec_env,
    resume_seed,
    stream_split,
    train,
    validation_env,
)
from baselines.benchmark import run_benchmark
from baselines.evaluation import run_episode
from wsl_gym._io import Claim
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
    assert [c["timesteps"] for c in record["evaluation_costs"]] == [
        e["timesteps"] for e in record["evaluations"]]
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
        for key in ("map_test", "queries_used", "queried_frames", "pseudo_labeled",
                    "pseudo_label_frames"):
            assert ra[key] == rb[key]
        assert len(ra["pseudo_label_frames"]) == ra["pseudo_label_actions"]
        assert not set(ra["pseudo_label_frames"]) & set(ra["queried_frames"])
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


def test_each_env_plays_its_world_and_a_run_over_two_worlds_records_both(root, tmp_path):
    """Several worlds: env k plays world k mod W with that world's settings, in training and
    in validation, and the record keeps each world's frame ranges."""
    other = shutil.copytree(root, tmp_path / "other")
    worlds = f"{root},{other}"
    settings = [{"window": 6, "budget": 2, "cross_validate": False, "stream_range": r}
                for r in ((0, 20), (20, 40))]
    venv = make_vec_env(worlds, settings, n_envs=4, seed=0, in_process=True)
    venv.reset()
    envs = [e.unwrapped for e in venv.venv.envs]
    assert [e.scenario.root for e in envs] == [root, other, root, other]
    assert [e.config.stream_range for e in envs] == [(0, 20), (20, 40)] * 2
    venv.close()
    with pytest.raises(ValueError, match="3 settings for the 2 worlds"):
        make_vec_env(worlds, settings + settings[:1], n_envs=2, seed=0)
    out = tmp_path / "two_worlds"
    config = TrainConfig(scenario=[str(root), str(other)], timesteps=128, n_envs=2,
                         eval_every=128, eval_episodes=2, hyperparameters=HYPER,
                         env={"window": 6, "budget": 2, "cross_validate": False})
    assert config.scenario == worlds and config.worlds == [str(root), str(other)]
    record = train(config, out, progress=False)
    assert record["train_range"] == [[0, 40], [0, 40]]
    assert record["validation_range"] == [[40, 60], [40, 60]]
    assert record["evaluations"] and record["env_steps"] >= 128
    with pytest.raises(ValueError, match="multiples of the worlds"):
        TrainConfig(scenario=worlds, n_envs=3)
    with pytest.raises(ValueError, match="multiples of the worlds"):
        TrainConfig(scenario=worlds, n_envs=2, eval_episodes=1)
    with pytest.raises(ValueError, match="empty world"):
        TrainConfig(scenario=f"{root},", n_envs=2)
    with pytest.raises(ValueError, match="single training world"):
        TrainConfig(scenario=worlds, imitate="adaptive-window")


def test_a_run_over_several_budgets_validates_each_and_its_agent_sees_its_budget(
        root, tmp_path, capsys, recwarn):
    """``--budget 1,3``: validation plays each world at each budget, the record keeps
    both (and the largest as ``budget``), and the v2 agent acts at either budget."""
    settings = {"window": 6, "budget": 3, "budgets": [1, 3], "cross_validate": False}
    config = TrainConfig(scenario=str(root), eval_episodes=2, env=settings)
    venv = validation_env(config, [(40, 60)], settings)
    for _ in range(2):
        venv.reset()
        envs = [e.unwrapped for e in venv.venv.envs]
        assert [(e.budget, e.config.stream_range) for e in envs] == [(1, (40, 60)),
                                                                      (3, (40, 60))]
    venv.close()
    with pytest.raises(ValueError, match=r"multiple of the worlds \(1\) x the budgets \[1, 3\]"):
        TrainConfig(scenario=str(root), eval_episodes=3, env=settings)
    out = tmp_path / "budgets"
    args = ["train", "--scenario", str(root), "--timesteps", "64", "--n-envs", "1",
            "--eval-every", "64", "--eval-episodes", "2", "--window", "6", "--query-only",
            "--observation", "v2", "--hyperparameters", json.dumps(HYPER), "--out", str(out)]
    assert main([*args, "--budget", "1,3"]) == 0
    assert not [w for w in recwarn if "not of the same type" in str(w.message)]
    record = json.loads(out.with_suffix(".json").read_text())
    assert (record["config"]["env"]["budgets"], record["config"]["env"]["budget"]) == ([1, 3], 3)
    assert record["observation_shape"] == [20] and record["evaluations"]
    env = gym.make("wsl_gym/StreamLabeling-v2", scenario=root, window=6, cross_validate=False,
                   allow_pseudo_label=False)
    agent = load_agent(out.with_suffix(".zip"), env)
    for budget in (1, 3):
        row = run_episode(agent, env, seed=0, options={"budget": budget})
        assert row["queries_used"] <= budget
    assert main([*args, "--budget", "1,x"]) == 2
    assert "--budget must be comma-separated integers >= 0 (found '1,x')" in \
        capsys.readouterr().err


def test_bad_training_settings_are_refused(root):
    with pytest.raises(ValueError, match="unknown algorithm"):
        TrainConfig(algo="sac")
    with pytest.raises(ValueError, match="train_share"):
        TrainConfig(train_share=1.0)
    assert stream_split(str(root), 0.5) == ((0, 30), (30, 60))


@pytest.mark.parametrize("algo", ["ppo", "a2c", "dqn"])
def test_every_algorithm_trains(algo, root, tmp_path, monkeypatch):
    hyper = {"ppo": HYPER, "a2c": {"n_steps": 8}, "dqn": {"learning_starts": 16}}[algo]
    config = TrainConfig(algo=algo, scenario=str(root), timesteps=70, n_envs=1,
                         env={"window": 20, "budget": 3, "cross_validate": False},
                         eval_every=64, eval_episodes=1, hyperparameters=hyper)
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    record = train(config, tmp_path / algo, progress=False)
    assert not list(scratch.glob("SB3-*"))  # SB3's default logger leaves a folder per run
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
    seed_maps = {}  # shared: each trial's Supervised episode played once
    gains = heldout_gains(copy, root, trials=2, window=20, seed_maps=seed_maps)
    assert sorted(seed_maps) == [(str(root), 0, 20), (str(root), 1, 20)]
    level = heldout_reference_gains("fixed-window", root, trials=2, window=20, budget=3,
                                    seed_maps=seed_maps)
    rows = run_benchmark([root], 2, [3], tmp_path / "bench", jobs=1, progress=False,
                         policies=["supervised", "fixed-window", str(copy)],
                         settings={"window": 20})
    test = {(r["policy"], r["trial"]): r["map_test"] for r in rows}
    expected = [100 * (test["maskable_ppo:agent_s0", t] - test["supervised", t]) for t in (0, 1)]
    assert gains[64] == gains[steps] == pytest.approx(expected, abs=1e-9)
    assert level == pytest.approx(
        [100 * (test["fixed-window", t] - test["supervised", t]) for t in (0, 1)], abs=1e-9)
    out = tmp_path / "curves.png"
    assert main(["curves", "--models", str(copy), "--out", str(out), "--heldout", str(root),
                 "--trials", "1", "--window", "20", "--reference", "fixed-window"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    capsys.readouterr()
    assert main(["curves", "--models", str(copy), "--out", str(out),
                 "--reference", "fixed-window"]) == 2
    assert "give --heldout too" in capsys.readouterr().err
    assert main(["curves", "--models", str(copy), "--out", str(out), "--heldout", str(root),
                 "--reference", "no-such-policy"]) == 2
    assert "no-such-policy" in capsys.readouterr().err


def test_checkpoints_every_keeps_the_first_past_each_multiple(model, tmp_path, capsys):
    """`every` thins the checkpoints a held-out curve plays: the first at or past each
    multiple of it (the first checkpoint included), then the final model; `--every`
    without `--heldout` is refused."""
    copy = tmp_path / "agent_s0.zip"
    copy.write_bytes(model.read_bytes())
    copy.with_suffix(".json").write_text(model.with_suffix(".json").read_text())
    folder = tmp_path / "agent_s0_checkpoints"
    folder.mkdir()
    saved = [12, 20, 31, 40, 41, 52, 95]
    for steps in saved:
        (folder / f"agent_s0_{steps}_steps.zip").write_bytes(b"")
    final = json.loads(model.with_suffix(".json").read_text())["env_steps"]
    assert [s for s, _ in checkpoints(copy)] == [*saved, final]
    assert [s for s, _ in checkpoints(copy, every=20)] == [12, 20, 40, 95, final]
    assert [s for s, _ in checkpoints(copy, every=1000)] == [12, final]
    with pytest.raises(ValueError, match="positive"):
        checkpoints(copy, every=0)
    assert main(["curves", "--models", str(copy), "--out", str(tmp_path / "c.png"),
                 "--every", "20"]) == 2
    assert "give --heldout too" in capsys.readouterr().err


def _stop_at(steps: int):
    """A ResumableCheckpoints._on_step that kills the run once it reaches ``steps``."""
    def on_step(self) -> bool:
        if self.model.num_timesteps >= steps:
            raise KeyboardInterrupt
        return True
    return on_step


def _weights(path) -> list[np.ndarray]:
    from sb3_contrib import MaskablePPO

    return [t.numpy() for t in MaskablePPO.load(path, device="cpu").policy.state_dict().values()]


def test_a_stopped_run_resumes_from_its_checkpoint_on_the_unbroken_runs_schedule(
        root, tmp_path, monkeypatch):
    config = TrainConfig(scenario=str(root), timesteps=128, n_envs=1, eval_every=32,
                         eval_episodes=1, checkpoint_every=64,
                         hyperparameters={"n_steps": 32, "batch_size": 32, "n_epochs": 1},
                         env={"window": 20, "budget": 3, "cross_validate": False})
    whole = train(config, tmp_path / "whole", progress=False)
    out = tmp_path / "parts"
    with monkeypatch.context() as m:
        m.setattr(ResumableCheckpoints, "_on_step", _stop_at(80))
        with pytest.raises(KeyboardInterrupt):
            train(config, out, progress=False)
    assert not out.with_suffix(".zip").exists()
    # the stopped run's checkpoint is the unbroken run's: same seed, same first 64 steps
    folder = checkpoint_folder(out)
    for a, b in zip(_weights(folder / "parts_64_steps.zip"),
                    _weights(checkpoint_folder(tmp_path / "whole") / "whole_64_steps.zip"),
                    strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(FileExistsError, match="--resume"):
        train(config, out, progress=False)
    with pytest.raises(ValueError, match="budget"):
        train(replace(config, env={**config.env, "budget": 4}), out, progress=False,
              resume=True)
    copy = tmp_path / "copy" / "parts"  # the stopped run, to resume a second time
    shutil.copytree(folder, checkpoint_folder(copy))
    record = train(config, out, progress=False, resume=True)
    assert record["env_steps"] == record["timesteps_planned"] == whole["env_steps"] == 128
    assert [s for s, _ in checkpoints(out.with_suffix(".zip"))] == [64, 128]
    # evaluated at the same steps; up to the checkpoint with the same returns
    assert [e["timesteps"] for e in record["evaluations"]] == [
        e["timesteps"] for e in whole["evaluations"]] == [32, 64, 96, 128]
    assert record["evaluations"][:2] == whole["evaluations"][:2]
    parts = record["parts"]
    assert [(p["from_steps"], p["to_steps"], p["seed"]) for p in parts] == [
        (0, 64, 0), (64, 128, resume_seed(0, 64))]
    assert record["train_seconds"] == pytest.approx(sum(p["seconds"] for p in parts))
    # a resume is deterministic: the same checkpoint gives the same model
    again = train(config, copy, progress=False, resume=True)
    assert again["evaluations"] == record["evaluations"]
    for a, b in zip(_weights(out.with_suffix(".zip")), _weights(copy.with_suffix(".zip")),
                    strict=True):
        np.testing.assert_array_equal(a, b)


def _as_written_before_imitation(path):
    """Rewrite a run record or state as versions before ``imitate`` wrote it."""
    content = json.loads(path.read_text())
    for key in ("imitate", "imitate_episodes"):
        del content["config"][key]
    path.write_text(json.dumps(content))


def test_resume_restores_dqns_replay_buffer_and_keeps_the_latest_only(root, tmp_path,
                                                                       monkeypatch):
    from stable_baselines3 import DQN
    from stable_baselines3.common.save_util import load_from_pkl

    config = TrainConfig(algo="dqn", scenario=str(root), timesteps=160, n_envs=1,
                         eval_every=1000, eval_episodes=1, checkpoint_every=64,
                         hyperparameters={"learning_starts": 16},
                         env={"window": 20, "budget": 3, "cross_validate": False})
    out = tmp_path / "dqn"
    with monkeypatch.context() as m:
        m.setattr(ResumableCheckpoints, "_on_step", _stop_at(100))
        with pytest.raises(KeyboardInterrupt):
            train(config, out, progress=False)
    folder = checkpoint_folder(out)
    assert [p.name for p in folder.glob("*.pkl")] == ["dqn_replay_buffer_64_steps.pkl"]
    _as_written_before_imitation(folder / RUN_STATE)  # resumable all the same
    record = train(config, out, progress=False, resume=True)
    assert record["env_steps"] == 160
    assert [p.name for p in folder.glob("*.pkl")] == ["dqn_replay_buffer_128_steps.pkl"]
    # the buffer at 128 steps holds all 128 transitions: the first part's came back
    assert load_from_pkl(folder / "dqn_replay_buffer_128_steps.pkl").pos == 128
    assert DQN.load(folder / "dqn_128_steps.zip", device="cpu").num_timesteps == 128


def test_cli_resume_of_a_finished_run_trains_nothing_and_a_busy_one_is_refused(model, root,
                                                                              tmp_path, capsys):
    args = ["train", "--algo", "maskable_ppo", "--scenario", str(root), "--timesteps", "192",
            "--n-envs", "1", "--eval-every", "128", "--eval-episodes", "1",
            "--hyperparameters", json.dumps(HYPER), *MODEL_ENV, "--resume"]
    before = model.read_bytes()
    assert main([*args, "--out", str(model.with_suffix(""))]) == 0
    assert "trained to 192 env steps already" in capsys.readouterr().out
    assert model.read_bytes() == before
    earlier = tmp_path / "earlier"  # the same run, recorded before the imitate settings
    shutil.copy(model, earlier.with_suffix(".zip"))
    shutil.copy(model.with_suffix(".json"), earlier.with_suffix(".json"))
    _as_written_before_imitation(earlier.with_suffix(".json"))
    assert main([*args, "--out", str(earlier)]) == 0
    assert "trained to 192 env steps already" in capsys.readouterr().out
    (tmp_path / "old_checkpoints").mkdir()  # checkpoints of a version that could not resume
    (tmp_path / "old_checkpoints" / "old_64_steps.zip").write_bytes(before)
    assert main([*args, "--out", str(tmp_path / "old")]) == 2
    assert "old_checkpoints has checkpoints but no run.json" in capsys.readouterr().err
    busy = Claim.take(checkpoint_folder(tmp_path / "busy") / TRAINING_LOCK)  # another trainer
    assert main([*args, "--out", str(tmp_path / "busy")]) == 2
    assert "busy is being trained by another process" in capsys.readouterr().err
    busy.release(done=False)


def _scalars(folder) -> dict[str, list[int]]:
    """The steps of each scalar tag of the TensorBoard event files in ``folder``."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(folder))
    events.Reload()
    return {tag: [e.step for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def test_tensorboard_logs_sb3s_figures_and_the_envs_and_a_resume_goes_on_in_them(
        root, tmp_path, monkeypatch, capsys):
    pytest.importorskip("tensorboard")
    config = TrainConfig(scenario=str(root), timesteps=128, n_envs=1, eval_every=64,
                         eval_episodes=1, checkpoint_every=64,
                         hyperparameters={"n_steps": 32, "batch_size": 32, "n_epochs": 1},
                         env={"window": 20, "budget": 3, "cross_validate": False})
    logs, out = tmp_path / "tb", tmp_path / "run"
    with monkeypatch.context() as m:  # stopped after its checkpoint at 64 steps
        m.setattr(ResumableCheckpoints, "_on_step", _stop_at(80))
        with pytest.raises(KeyboardInterrupt):
            train(config, out, progress=False, tensorboard=logs)
    record = train(config, out, progress=False, resume=True, tensorboard=logs)
    assert record["tensorboard"] == str(logs / "run_1")
    assert [p.name for p in logs.iterdir()] == ["run_1"]  # the resume went on in it
    scalars = _scalars(logs / "run_1")
    for tag in ("rollout/ep_rew_mean", "train/loss", "train/entropy_loss", "eval/mean_reward",
                "env/map_val", "env/queries_used", "env/pseudo_labeled"):
        assert tag in scalars, f"{tag} not logged: {sorted(scalars)}"
    assert scalars["rollout/ep_rew_mean"] == [32, 64, 96, 128]  # both parts'
    monkeypatch.setitem(sys.modules, "tensorboard", None)  # as if the extra were missing
    assert main(["train", "--scenario", str(root), "--out", str(tmp_path / "none"),
                 "--tensorboard", str(logs)]) == 2
    assert "--tensorboard needs TensorBoard: pip install 'wsl-gym[tensorboard]'" in \
        capsys.readouterr().err
    assert not checkpoint_folder(tmp_path / "none").exists()


def test_the_run_records_the_share_of_civ_trials_served_from_the_cache(root):
    """An env's CIV counts are its validator's own; an episode replayed by a fresh env on
    the same disk cache extracts nothing; the callback turns several envs' counts into
    per-mark deltas and shares."""
    def episode() -> tuple[int, int]:
        env = gym.make(wsl_gym.ENV_IDS[0], scenario=root, window=5, budget=1,
                       report_test=False)
        env.reset(seed=3)
        for action in (2, 1, 2, 0, 2):
            env.step(action)
        civ = env.unwrapped.civ
        assert env.unwrapped.civ_counts == (civ.trials, civ.extractions) and civ.trials > 0
        return env.unwrapped.civ_counts

    first, again = episode(), episode()
    assert again == (first[0], 0)

    from baselines.agents import CIVCacheShare

    class Envs:  # the get_attr of SB3's vector envs
        counts = [(0, 0), (0, 0)]

        def get_attr(self, name):
            assert name == "civ_counts"
            return list(self.counts)

    class Model:  # what a callback reads of its model
        num_timesteps = 0

        def get_env(self):
            return Envs()

    earlier = [{"timesteps": 2, "civ_trials": 1, "stitched_images_extracted": 1,
                "share_from_cache": 0.0}]  # a part before, as the checkpoints' state holds it
    callback = CIVCacheShare(every=10, marks=earlier)
    callback.model = Model()
    for steps, counts in ((4, [(8, 8), (0, 0)]), (10, [(20, 12), (10, 3)]),
                          (16, [(30, 12), (10, 3)])):
        callback.num_timesteps, Envs.counts = steps, counts
        callback._on_step()
    callback._on_training_end()
    assert callback.marks is earlier and callback.marks[1:] == [
        {"timesteps": 10, "civ_trials": 30, "stitched_images_extracted": 15,
         "share_from_cache": 0.5},
        {"timesteps": 16, "civ_trials": 10, "stitched_images_extracted": 0,
         "share_from_cache": 1.0}]


def test_an_evaluation_runs_on_the_free_cores_and_records_its_cost(root, tmp_path):
    class Spy(EvalCallback):
        seen: list = []

        def _on_step(self):
            self.seen.append(torch.get_num_threads())
            return super()._on_step()

    settings = {"window": 8, "budget": 3, "civ": {"trials": 1, "min_successes": 1,
                                                  "max_detections": 1}}
    # the training env's own CIV (a cold extraction, ~50 s here) is not what is tested
    env = make_vec_env(str(root), {**settings, "stream_range": (0, 40), "cross_validate": False},
                       1, 0)
    evaluation = evaluation_on_free_cores(Spy, 3)(
        validation_env(TrainConfig(scenario=str(root), env=settings), [(40, 60)], settings),
        n_eval_episodes=1, eval_freq=32, log_path=str(tmp_path), verbose=0)
    own = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        PPO("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0).learn(
            64, callback=evaluation)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(own)
    # every step passes through the callback; the two evaluations ran on 3 threads
    assert Spy.seen.count(3) == 2 and set(Spy.seen) == {1, 3}
    costs = evaluation.costs
    assert len(costs) == len(evaluation.evaluations_timesteps) == 2
    assert all(c["seconds"] > 0 and c["civ_trials"] >= c["stitched_images_extracted"] >= 0
               for c in costs)
    assert sum(c["civ_trials"] for c in costs) > 0, "the validation episodes ran no CIV trial"
