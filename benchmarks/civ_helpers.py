"""CIV's helper threads against none: a training run's two workers, every stitched image new.

Two ``SubprocVecEnv`` workers on one torch thread each, as in ``wsl-gym train --n-envs
2``, take random valid actions on the training range (300-frame windows, budget 40, CIV
on with the training runs' ``proposals=100, rows="int16"``) in a view of the scenario
whose CIV cache is empty: a folder of links to the scenario's files, ``features/civ/``
left out. Runs alternate between ``$WSL_GYM_CIV_HELPERS=0`` (the reference: nothing
posted, no helpers) and the default, each in a fresh view and a process of its own (the
workers read the setting when they start), and print steps/s, how busy the machine's
cores were, the CIV trials and images (the same in both: the same episodes), and the
ratio of the helpers' steps/s to the reference's.

    python benchmarks/civ_helpers.py [--scenario out/scenarios/large-shift] [--steps 600]
        [--repeats 1]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def scenario_view(scenario: Path, folder: Path) -> Path:
    """A folder of links to ``scenario``'s files, with an empty CIV cache."""
    view = folder / scenario.name
    view.mkdir()
    for path in scenario.iterdir():
        if path.name != "features":
            (view / path.name).symlink_to(path.resolve())
    (view / "features").mkdir()
    for path in (scenario / "features").iterdir():
        if path.name != "civ" and not path.name.endswith(".tmp"):
            (view / "features" / path.name).symlink_to(path.resolve())
    return view


def busy_ticks() -> tuple[int, int]:
    """(busy, all) CPU ticks of the machine so far (Linux ``/proc/stat``)."""
    fields = [int(v) for v in Path("/proc/stat").read_text().split("\n")[0].split()[1:9]]
    return sum(fields) - fields[3] - fields[4], sum(fields)


def one_run(scenario: str, steps: int) -> dict:
    """``steps`` env steps (both workers') of random valid actions; what they cost."""
    from baselines.agents import make_vec_env

    settings = {"window": 300, "budget": 40, "report_test": False, "seed": 0,
                "stream_range": (0, 1000), "civ": {"proposals": 100, "rows": "int16"}}
    venv = make_vec_env(scenario, settings, 2, seed=1, threads=1)
    rng = np.random.default_rng(0)
    venv.reset()
    start, before = time.perf_counter(), busy_ticks()
    for _ in range(steps // 2):
        masks = venv.env_method("action_masks")
        venv.step(np.array([rng.choice(np.flatnonzero(m)) for m in masks]))
    seconds, after = time.perf_counter() - start, busy_ticks()
    counts = venv.get_attr("civ_counts")
    venv.close()
    return {"steps_per_second": 2 * (steps // 2) / seconds,
            "busy": (after[0] - before[0]) / (after[1] - before[1]),
            "trials": sum(t for t, _ in counts), "images": sum(e for _, e in counts)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="out/scenarios/large-shift")
    parser.add_argument("--steps", type=int, default=600, help="env steps of both workers")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one_run(args.scenario, args.steps)))
        return
    from wsl_gym.envs.assets import resolve_scenario

    scenario = resolve_scenario(args.scenario)
    results: dict[str, list[dict]] = {"reference (no helpers)": [], "helpers": []}
    for _ in range(args.repeats):
        for name, flag in (("reference (no helpers)", "0"), ("helpers", "1")):
            with tempfile.TemporaryDirectory() as tmp:
                view = scenario_view(scenario, Path(tmp))
                env = {**os.environ, "WSL_GYM_CIV_HELPERS": flag}
                out = subprocess.run([sys.executable, __file__, "--one", "--scenario",
                                      str(view), "--steps", str(args.steps)], env=env,
                                     check=True, capture_output=True, text=True).stdout
            run = json.loads(out.strip().splitlines()[-1])
            results[name].append(run)
            print(f"{name}: {run['steps_per_second']:.2f} steps/s, cores {100 * run['busy']:.0f}% "
                  f"busy, {run['trials']} CIV trials, {run['images']} stitched images "
                  "extracted", flush=True)
    reference, helpers = (np.mean([r["steps_per_second"] for r in results[k]])
                          for k in results)
    print(f"helpers / reference: {helpers / reference:.2f}x steps/s")


if __name__ == "__main__":
    main()
