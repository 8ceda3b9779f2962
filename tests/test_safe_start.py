"""The environment starts safely however it is started: from a script without a main guard,
from two processes at once on a fresh machine, and in forked vector-env workers.

Each case runs in a subprocess with a timeout, so that a hang fails instead of blocking.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from wsl_gym.data import load_scenario
from wsl_gym.data.synthetic import generate, get_preset, is_intact, make_scenario
from wsl_gym.features import cache as cache_module
from wsl_gym.features.cache import prepare_features

TIMEOUT = 600
"""Seconds a fresh start may take (rendering, features and seed: tens of seconds)."""

UNGUARDED = textwrap.dedent("""\
    import gymnasium as gym, wsl_gym
    env = gym.make("wsl_gym/StreamLabeling-v0", scenario="tiny", budget=10)
    env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(1)
    print("reward", reward)
    print("obs", obs.tolist())
""")
"""A new user's first script: no ``if __name__ == "__main__"`` guard, the preset by name."""


def _env(home: Path, threads: int | None = 1) -> dict[str, str]:
    """The environment of a run with ``home`` as ``WSL_GYM_HOME``, on ``threads`` OpenMP
    threads (None: torch's default); one is much faster on a busy machine."""
    env = {**os.environ, "WSL_GYM_HOME": str(home), "CI": "true"}
    env.pop("OMP_NUM_THREADS", None)
    return env if threads is None else {**env, "OMP_NUM_THREADS": str(threads)}


def _check(code: int, out: str, err: str, what: str) -> str:
    """``out``, the stdout of a run that must have exited 0 and printed a reward."""
    assert code == 0, f"{what} exited {code}:\n{err[-3000:]}"
    assert "reward " in out, f"{what} printed no reward:\n{out}\n{err[-3000:]}"
    return out


VECTOR = textwrap.dedent("""\
    import sys
    import numpy as np, gymnasium as gym, torch, wsl_gym
    torch.set_num_threads(2)  # the parent's dummy env starts an OpenMP team, as on any multicore
    ACTIONS = np.array([[2, 1], [1, 0], [0, 2]])
    SETTINGS = dict(scenario=sys.argv[1], budget=5)

    envs = gym.make_vec("wsl_gym/StreamLabeling-v0", num_envs=2, vectorization_mode="async",
                        **SETTINGS)  # Gymnasium's default context: fork on Linux
    forked = [envs.reset(seed=[0, 1])[0][0]]
    for actions in ACTIONS:
        obs, reward, terminated, truncated, info = envs.step(actions)
        forked += [obs[0], reward[0]]
    envs.close()
    print("reward", forked[-1])

    env = gym.make("wsl_gym/StreamLabeling-v0", **SETTINGS)  # the first worker, in-process
    alone = [env.reset(seed=0)[0]]
    for action in ACTIONS[:, 0]:
        obs, reward, terminated, truncated, info = env.step(action)
        alone += [obs, reward]
    print("same as in-process", all(np.array_equal(a, b) for a, b in zip(forked, alone)))
""")


BENCHMARK = textwrap.dedent("""\
    import sys
    from baselines.benchmark import run_benchmark
    rows = run_benchmark([sys.argv[1]], 1, [2], sys.argv[2], jobs=2, progress=False,
                         policies=["supervised", "fixed-window"], settings={"retrain_every": 30})
    print("rows", len(rows))
""")
"""The benchmark over 2 worker processes from ``python -``, unguarded: its forkserver workers
must not re-run the caller's ``__main__`` (``<stdin>``, which is no file)."""


class _Run:
    """A started ``python ARGS`` (its stdin the text of ``stdin_text`` when given), its
    output in files (no pipe that fills up while it waits for its test)."""

    def __init__(self, folder: Path, args: list, home: Path, threads: int | None = 1,
                 stdin_text: str | None = None) -> None:
        folder.mkdir(parents=True)
        self.out, self.err = folder / "stdout", folder / "stderr"
        script = folder / "stdin.py"
        if stdin_text is not None:
            script.write_text(stdin_text)
        with (open(script if stdin_text is not None else os.devnull) as stdin,
              open(self.out, "w") as out, open(self.err, "w") as err):
            self.process = subprocess.Popen([sys.executable, *map(str, args)], stdin=stdin,
                                            stdout=out, stderr=err, text=True, cwd=folder,
                                            env=_env(home, threads))

    def finish(self, timeout: float = TIMEOUT) -> tuple[int, str, str]:
        """Exit code, stdout and stderr, within ``timeout`` seconds."""
        code = self.process.wait(timeout=timeout)
        return code, self.out.read_text(), self.err.read_text()

    def kill(self) -> None:
        self.process.kill()
        self.process.wait()


@pytest.fixture(scope="module")
def started(tiny_features, tmp_path_factory):
    """This module's subprocesses, started at once (they overlap on the cores; each test
    awaits its own): the unguarded script piped to ``python -`` (no ``__main__`` file) on
    one empty home, the same script saved as a file and run twice at once on another, and
    the forked vector env and the benchmark over 2 workers from ``python -`` on the prepared
    ``tiny``. (Started instead as the session
    begins, beside the other tests, they made the suite slower: 5 threads on 2 cores.)"""
    tmp = tmp_path_factory.mktemp("safe_start")
    script = tmp / "first_try.py"
    script.write_text(UNGUARDED)
    runs = {"home_stdin": tmp / "home_stdin", "home_pair": tmp / "home_pair"}
    runs["stdin"] = _Run(tmp / "stdin", ["-"], runs["home_stdin"], stdin_text=UNGUARDED)
    runs["pair"] = [_Run(tmp / f"file{k}", [script], runs["home_pair"]) for k in range(2)]
    runs["vector"] = _Run(tmp / "vector", ["-", tiny_features[0].root], tmp, threads=None,
                          stdin_text=VECTOR)
    runs["benchmark"] = _Run(tmp / "benchmark", ["-", tiny_features[0].root, tmp / "rows"], tmp,
                             stdin_text=BENCHMARK)
    yield runs
    for run in (runs["stdin"], *runs["pair"], runs["vector"], runs["benchmark"]):
        run.kill()


def test_unguarded_script_piped_to_python_makes_a_preset_on_a_fresh_home(started):
    home = started["home_stdin"]
    _check(*started["stdin"].finish(), "the unguarded script (stdin)")
    assert is_intact(home / "scenarios" / "tiny", get_preset("tiny"), 0)


def test_two_processes_making_the_same_preset_at_once_share_the_work(started):
    """The unguarded script saved as a file, run twice at once on a fresh home."""
    home = started["home_pair"]
    outs = [_check(*run.finish(), f"process {k}") for k, run in enumerate(started["pair"])]
    assert outs[0] == outs[1]
    assert is_intact(home / "scenarios" / "tiny", get_preset("tiny"), 0)
    features = home / "scenarios" / "tiny" / "features"
    assert not (features / "chunks").exists()
    assert len(list(features.glob("seed-detector-*.pkl"))) == 1
    manifest = json.loads((features / "manifest.json").read_text())
    assert all(entry["complete"] for entry in manifest["splits"].values())


def test_async_vector_env_with_forked_workers_steps_like_a_sync_one(started):
    out = _check(*started["vector"].finish(timeout=300), "make_vec(vectorization_mode='async')")
    assert "same as in-process True" in out, out


def test_benchmark_workers_start_from_python_stdin(started):
    code, out, err = started["benchmark"].finish()
    assert code == 0 and "rows 2" in out, f"exited {code}:\n{out}\n{err[-3000:]}"


PRELOADED = textwrap.dedent("""\
    from concurrent.futures import ProcessPoolExecutor
    from wsl_gym._fork import forkserver_context
    seen = "'colorsys' in __import__('sys').modules"
    for module in ("colorsys", "json"):
        with ProcessPoolExecutor(1, mp_context=forkserver_context(module)) as pool:
            print(pool.submit(eval, seen).result())
""")
"""Two pools, the first one's forkserver importing ``colorsys``, which nothing else here
imports; the second pool is served by the same forkserver."""


def test_forkserver_workers_start_with_its_modules_imported(tmp_path):
    run = subprocess.run([sys.executable, "-c", PRELOADED], capture_output=True, text=True,
                         env=_env(tmp_path), timeout=TIMEOUT)
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.split() == ["True", "True"]


def test_render_interrupted_midway_leaves_nothing_to_trust(tmp_path, monkeypatch):
    real, rendered = generate._render, []

    def interrupted(args):
        if len(rendered) == 3:
            raise KeyboardInterrupt
        rendered.append(args)
        return real(args)

    monkeypatch.setattr(generate, "_render", interrupted)
    root = tmp_path / "tiny"
    with pytest.raises(KeyboardInterrupt):
        make_scenario("tiny", root, n_jobs=1, progress=False)
    assert list(tmp_path.iterdir()) == []  # neither the scenario nor its temp folder
    assert not is_intact(root, get_preset("tiny"), 0)
    monkeypatch.setattr(generate, "_render", real)
    make_scenario("tiny", root, n_jobs=1, progress=False)
    assert is_intact(root, get_preset("tiny"), 0)


def test_prepare_crashed_after_writing_arrays_is_not_trusted(tiny_dir, tmp_path, monkeypatch):
    root = tmp_path / "tiny"
    shutil.copytree(tiny_dir, root, ignore=shutil.ignore_patterns("features"))
    scenario = load_scenario(root)
    real = cache_module._consolidate

    def crash_after(*args):
        real(*args)
        raise KeyboardInterrupt  # killed before the manifest says "complete"

    monkeypatch.setattr(cache_module, "_consolidate", crash_after)
    with pytest.raises(KeyboardInterrupt):
        prepare_features(scenario, splits=("val",), progress=False)
    manifest_path = root / "features" / "manifest.json"
    assert (root / "features" / "val.roi_features.npy").exists()
    assert json.loads(manifest_path.read_text())["splits"]["val"]["complete"] is False
    monkeypatch.setattr(cache_module, "_consolidate", real)
    prepare_features(scenario, splits=("val",), progress=False)
    assert json.loads(manifest_path.read_text())["splits"]["val"]["complete"] is True
