"""Steps per second of StreamLabelingEnv under a random policy, amortised over episodes.

Runs one warm-up episode (its time printed apart: it fills the CIV cache where CIV is on)
and ``--episodes`` whole episodes (retrains, val mAP and the end-of-episode test report
included) on a scenario (default ``large-shift``) with random valid actions. Making the env
computes the seed's kernel rows once per seed (cached on disk and memory-mapped after).
Reference in the same process: the skip-only policy (no retrains, no labels), the floor
of the env's per-step cost. Goals: >= 1,000 steps/s for ``--window 300 --budget 10
--query-only`` (the regime the learned agents train in: 300-frame windows, no pseudo-labels,
no CIV) and >= 300 steps/s warm with CIV and pseudo-labels (``--window 300 --budget 20
--no-test-report``, run twice: the second run reads every stitched image from the disk
cache the first one filled).

    python benchmarks/env_speed.py [--scenario large-shift] [--episodes 2] [--query-only]
        [--observation v1] [--civ-rows-in-memory] [--civ-rows float32|int16]
"""

from __future__ import annotations

import argparse
import resource
import time

import gymnasium as gym
import torch
from episodes import random_episode

import wsl_gym


def run(env: gym.Env, policy: str, seed: int) -> tuple[int, float]:
    start = time.perf_counter()
    steps = random_episode(env, seed, skip_only=policy == "skip")
    return steps, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="large-shift")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--window", type=int, default=None, help="frames per episode")
    parser.add_argument("--budget", type=int, default=20)
    parser.add_argument("--query-only", action="store_true", help="no pseudo-labels, no CIV")
    parser.add_argument("--device", default="cpu", help="the env's device (cpu or cuda)")
    parser.add_argument("--observation", default="v0", choices=["v0", "v1"],
                        help="the observation's version (the -v0 or -v1 id)")
    parser.add_argument("--no-test-report", action="store_true",
                        help="report_test=False (as training runs: no test mAP at episode end)")
    parser.add_argument("--civ-rows-on-disk", action="store_true", default=True,
                        help="keep CIV's stitched images' kernel rows in the disk store "
                             "(civ_rows_on_disk, the env's default)")
    parser.add_argument("--civ-rows-in-memory", dest="civ_rows_on_disk",
                        action="store_false",
                        help="civ_rows_on_disk=False: rows computed from the cached RoI "
                             "features, kept in memory only")
    parser.add_argument("--civ-rows", default=None, choices=["float32", "int16"],
                        help="CIVConfig.rows (default: the env's, float32)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    env = gym.make(wsl_gym.ENV_IDS[0], scenario=args.scenario, window=args.window,
                   budget=args.budget, cross_validate=not args.query_only,
                   allow_pseudo_label=not args.query_only, report_test=not args.no_test_report,
                   device=args.device, observation=args.observation,
                   civ_rows_on_disk=args.civ_rows_on_disk,
                   **({} if args.civ_rows is None else {"civ": {"rows": args.civ_rows}}))
    print(f"make: {time.perf_counter() - start:.1f} s")
    steps, seconds = run(env, "random", 0)
    print(f"warm-up episode: {steps} steps in {seconds:.1f} s ({steps / seconds:.0f} steps/s)")
    rates = []
    total_steps = total_seconds = 0.0
    for k in range(args.episodes):
        steps, seconds = run(env, "random", k + 1)
        rates.append(steps / seconds)
        total_steps += steps
        total_seconds += seconds
    rate = total_steps / total_seconds
    steps, seconds = run(env, "skip", 99)
    floor = steps / seconds
    goal = 1000 if args.query_only else 300
    print(f"random policy: {rate:.0f} steps/s over {args.episodes} episodes (goal {goal}; "
          f"slowest episode {min(rates):.0f}); skip-only {floor:.0f} steps/s "
          f"(ratio {rate / floor:.2f})")
    # where a step's time goes: a retrain pays the val mAP, every step a prediction
    u = env.unwrapped
    start = time.perf_counter()
    for _ in range(3):
        u.detector.evaluate(u._val)
    val_ms = (time.perf_counter() - start) / 3 * 1e3
    start = time.perf_counter()
    for i in range(100):
        u.detector.predict(u._stream, i)
    print(f"val mAP ({len(u._val)} frames): {val_ms:.0f} ms per retrain; predict one frame: "
          f"{(time.perf_counter() - start) * 10:.2f} ms; peak RSS "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GB")


if __name__ == "__main__":
    main()
