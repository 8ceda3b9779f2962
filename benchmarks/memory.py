"""Memory of the environment: one env through a full-action episode (CIV on), and N
query-only envs as SubprocVecEnv workers against N members of one in-process vector env.

Memory-mapped caches (kernel rows, features) are shared by processes through the page
cache, so each process's RSS counts them in full: the figure for several processes is
their summed PSS (proportional set size: a shared page counts 1/n in each of the n
processes mapping it), read from ``/proc/<pid>/smaps_rollup`` (Linux). Goals: <= 3 GB peak
RSS for the one env (against a reference run whose CIV keeps every stitched image's
scoring rows in memory), <= 6 GB PSS in all for 4 workers.

    python benchmarks/memory.py [--scenario large-shift] [--num-envs 4] [--window 300]
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from episodes import random_episode

GB = 2**30


def pss_bytes(pid: int) -> int:
    """Proportional set size of a process (its shared pages split among their users)."""
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
        if line.startswith("Pss:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"no Pss line in /proc/{pid}/smaps_rollup")


def one_env(args: argparse.Namespace) -> int:
    """Runs in a fresh process: peak RSS (bytes) of a full-action episode; as part
    ``one-env-unbounded``, of the reference whose CIV keeps every stitched image's scoring
    rows in memory."""
    import gymnasium as gym

    import wsl_gym
    from wsl_gym.scoring import civ

    if args.part == "one-env-unbounded":
        civ.MEMORY_BYTES = 2**62
    env = gym.make(wsl_gym.ENV_IDS[0], scenario=args.scenario, window=args.window,
                   budget=args.budget)
    start = time.perf_counter()
    steps = random_episode(env, 0)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    store = ("CIV memory unbounded (reference)" if args.part == "one-env-unbounded"
             else f"CIV memory {civ.MEMORY_BYTES / 2**20:.0f} MB")
    print(f"one env, full actions with CIV, {store}, {steps} steps in "
          f"{time.perf_counter() - start:.0f} s: peak RSS {peak / GB:.2f} GB (goal 3), PSS now "
          f"{pss_bytes(os.getpid()) / GB:.2f} GB", flush=True)
    return peak


def workers(args: argparse.Namespace) -> None:
    """Runs in a fresh process: N SubprocVecEnv workers, then N in-process members."""
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from baselines.agents import _make_env, make_vec_env

    settings = {"window": args.window, "budget": 10, "cross_validate": False,
                "allow_pseudo_label": False, "report_test": True}

    def run(venv) -> None:
        rng = np.random.default_rng(0)
        venv.reset()
        for _ in range(args.window + 1):  # every env through a whole episode
            masks = np.stack(venv.env_method("action_masks"))
            venv.step(np.array([rng.choice(np.flatnonzero(m)) for m in masks]))

    fns = [_make_env(args.scenario, settings, k, 1, 0.0) for k in range(args.num_envs)]
    venv = SubprocVecEnv(fns, start_method="forkserver")
    run(venv)
    pids = [p.pid for p in venv.processes]
    total = sum(pss_bytes(p) for p in pids) + pss_bytes(os.getpid())
    print(f"{args.num_envs} SubprocVecEnv workers after an episode each: PSS {total / GB:.2f} GB "
          f"in all, this process included (goal 6)")
    venv.close()
    before = pss_bytes(os.getpid())
    venv = make_vec_env(args.scenario, settings, args.num_envs, 0)
    run(venv)
    print(f"{args.num_envs} members of one in-process vector env: PSS "
          f"{pss_bytes(os.getpid()) / GB:.2f} GB (this process, {before / GB:.2f} GB before)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="large-shift")
    parser.add_argument("--num-envs", type=int, default=4)
    parser.add_argument("--window", type=int, default=300)
    parser.add_argument("--budget", type=int, default=20)
    parser.add_argument("--part", choices=["one-env", "one-env-unbounded", "workers"],
                        default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.part in ("one-env", "one-env-unbounded"):
        print(f"peak {one_env(args)}")  # read by the parent below
        return None
    if args.part == "workers":
        return workers(args)
    peaks = {}
    for part in ("one-env", "one-env-unbounded", "workers"):  # fresh processes: peaks apart
        out = subprocess.run([sys.executable, __file__, *sys.argv[1:], "--part", part],
                             check=True, capture_output=True, text=True).stdout
        for line in out.splitlines():
            if line.startswith("peak "):
                peaks[part] = int(line.split()[1])
            else:
                print(line)
    print(f"one env: peak RSS ratio to the unbounded reference "
          f"{peaks['one-env'] / peaks['one-env-unbounded']:.2f}")


if __name__ == "__main__":
    main()
