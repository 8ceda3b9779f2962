"""Seed rows in int16 against float32: the same fixed actions, the mAP each gives.

Two envs on the whole stream (``--budget`` queries), one with ``seed_rows="float32"`` and
one with ``"int16"``, play the same actions: a query every ``--every`` frames and, in the
second sequence, a pseudo-label every 7th frame besides (no CIV). Prints the seed's val
mAP, the final val and test mAP of each, their differences (the goal: within 0.002) and the
bytes of each format's seed files. ``--table1 N`` also runs the demo's short benchmark
(its policies and budgets on the first 300 stream frames) with N trials in each format
and prints, per (policy, budget), each format's test mAP (mean and std over the trials)
and whether int16's mean is within one float32 std.

    python benchmarks/seed_rows.py [--scenario large-shift] [--budget 40] [--every 30]
        [--table1 3]
"""

from __future__ import annotations

import argparse
import tempfile
from collections import defaultdict

import gymnasium as gym
import numpy as np
import torch

import wsl_gym
from baselines.benchmark import run_benchmark
from wsl_gym.cli import DEMO_BUDGETS, DEMO_FRAMES, DEMO_POLICIES


def play(env: gym.Env, every: int, budget: int, pseudo: bool) -> tuple[float, float, float]:
    """The seed's val mAP and the last val and test mAP of one episode of fixed actions."""
    env.reset(seed=0)
    u = env.unwrapped
    seed_map = u._map_val
    t, done, info = 0, False, {}
    while not done:
        query = t % every == 0 and t // every < budget
        action = 1 if query else (2 if pseudo and t % 7 == 3 else 0)
        _, _, done, _, info = env.step(action)
        t += 1
    return seed_map, u._map_val, info["map_test"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="large-shift")
    parser.add_argument("--budget", type=int, default=40)
    parser.add_argument("--every", type=int, default=30)
    parser.add_argument("--table1", type=int, default=0, metavar="TRIALS",
                        help="also the demo's short benchmark with TRIALS trials per format")
    args = parser.parse_args()
    torch.set_num_threads(2)
    envs = {kind: gym.make(wsl_gym.ENV_IDS[0], scenario=args.scenario, budget=args.budget,
                           cross_validate=False, seed_rows=kind)
            for kind in ("float32", "int16")}
    for pseudo in (False, True):
        got = {kind: play(env, args.every, args.budget, pseudo) for kind, env in envs.items()}
        name = "queries and pseudo-labels" if pseudo else "queries"
        for kind, (seed, val, test) in got.items():
            print(f"{name}, {kind} seed rows: seed val mAP {seed:.4f}, val mAP {val:.4f}, "
                  f"test mAP {test:.4f}")
        diff = [abs(a - b) for a, b in zip(got["float32"], got["int16"], strict=True)]
        print(f"{name}: |int16 - float32| seed val {diff[0]:.1e}, val {diff[1]:.1e}, test "
              f"{diff[2]:.1e} (goal <= 0.002)")
    cache = envs["float32"].unwrapped.seed_cache
    for kind, parts in (("float32", ["kernel", "refine"]),
                        ("int16", ["kernel-int16", "refine", "scale-int16"])):
        files = [cache.with_name(f"{cache.name}.{split}.{part}.npy")
                 for split in ("stream", "val", "test") for part in parts]
        print(f"{kind} seed rows: {sum(f.stat().st_size for f in files) / 1e9:.2f} GB "
              "(stream, val and test kernel rows and refinement features)")
    if args.table1:
        table1(args.scenario, args.table1)


def table1(scenario: str, trials: int) -> None:
    """The demo's short benchmark with ``trials`` trials in each format, compared."""
    maps = {}
    for kind in ("float32", "int16"):
        with tempfile.TemporaryDirectory() as out:
            rows = run_benchmark([scenario], trials, DEMO_BUDGETS, out, progress=False,
                                 settings={"stream_range": (0, DEMO_FRAMES), "seed_rows": kind},
                                 policies=DEMO_POLICIES)
        by_key = defaultdict(list)
        for row in rows:
            by_key[row["policy"], row["budget"]].append(100 * row["map_test"])
        maps[kind] = by_key
    within = 0
    for key, exact in sorted(maps["float32"].items()):
        half = maps["int16"][key]
        std = np.std(exact, ddof=1) if len(exact) > 1 else 0.0
        close = abs(np.mean(half) - np.mean(exact)) <= std
        within += close
        print(f"{key[0]} budget {key[1]}: float32 {np.mean(exact):.2f} +- {std:.2f}, int16 "
              f"{np.mean(half):.2f} ({'within' if close else 'outside'} one std)")
    print(f"Table I rows within one float32 std: {within} of {len(maps['float32'])}")


if __name__ == "__main__":
    main()
