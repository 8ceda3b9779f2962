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
cache the first one filled). ``--seed-rows both`` also makes an env whose seed rows are
int16 and plays each episode on both, alternating, then prints the int16 env's figure and
its ratio to the float32 one's (the ``random policy`` line stays the float32 env's).
``--repeat K`` then plays the timed episodes K more times in the same process (the first
env's), each pass's figure with its ratio to the first time: a process's first read of a
stored slot maps its pages (``benchmarks/civ_first_read.py``), later ones do not.

    python benchmarks/env_speed.py [--scenario large-shift] [--episodes 2] [--query-only]
        [--observation v1] [--civ-rows-in-memory] [--civ-rows float32|int16]
        [--civ-proposals N] [--seed-rows float32|int16|both] [--repeat K]
"""

from __future__ import annotations

import argparse
import resource
import time

import gymnasium as gym
import torch
from episodes import random_episode

import wsl_gym
from wsl_gym.envs.assets import SEED_ROWS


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
    parser.add_argument("--civ-proposals", type=int, default=None,
                        help="CIVConfig.proposals (default: the env's, all RoIs)")
    parser.add_argument("--repeat", type=int, default=0,
                        help="play the timed episodes again this many times in this process "
                             "(every stitched image's slot read here before: the steady "
                             "state of a long-lived process, as in training)")
    parser.add_argument("--seed-rows", default=SEED_ROWS, choices=["float32", "int16", "both"],
                        help=f"the env's seed_rows (default {SEED_ROWS}); both: float32 and "
                        "int16 envs, alternating")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    civ = {**({} if args.civ_rows is None else {"rows": args.civ_rows}),
           **({} if args.civ_proposals is None else {"proposals": args.civ_proposals})}
    kinds = ["float32", "int16"] if args.seed_rows == "both" else [args.seed_rows]
    envs = {}
    for kind in kinds:
        start = time.perf_counter()
        envs[kind] = gym.make(
            wsl_gym.ENV_IDS[0], scenario=args.scenario, window=args.window,
            budget=args.budget, cross_validate=not args.query_only,
            allow_pseudo_label=not args.query_only, report_test=not args.no_test_report,
            device=args.device, observation=args.observation,
            civ_rows_on_disk=args.civ_rows_on_disk, seed_rows=kind,
            **({"civ": civ} if civ else {}))
        print(f"make ({kind} seed rows): {time.perf_counter() - start:.1f} s")
    for kind, e in envs.items():
        steps, seconds = run(e, "random", 0)
        print(f"warm-up episode ({kind} seed rows): {steps} steps in {seconds:.1f} s "
              f"({steps / seconds:.0f} steps/s)")
    rates = {kind: [] for kind in envs}
    totals = {kind: [0, 0.0] for kind in envs}
    for k in range(args.episodes):
        for kind, e in envs.items():
            steps, seconds = run(e, "random", k + 1)
            rates[kind].append(steps / seconds)
            totals[kind][0] += steps
            totals[kind][1] += seconds
    rate_of = {kind: steps / seconds for kind, (steps, seconds) in totals.items()}
    env, rate, rates = envs[kinds[0]], rate_of[kinds[0]], rates[kinds[0]]
    steps, seconds = run(env, "skip", 99)
    floor = steps / seconds
    goal = 1000 if args.query_only else 300
    print(f"random policy: {rate:.0f} steps/s over {args.episodes} episodes (goal {goal}; "
          f"slowest episode {min(rates):.0f}); skip-only {floor:.0f} steps/s "
          f"(ratio {rate / floor:.2f})")
    for r in range(args.repeat):
        steps, seconds = map(sum, zip(*(run(env, "random", k + 1)
                                        for k in range(args.episodes)), strict=True))
        again = steps / seconds
        print(f"the same episodes again in this process ({r + 1} of {args.repeat}): "
              f"{again:.0f} steps/s (ratio to the first time {again / rate:.2f})")
    if len(kinds) == 2:
        print(f"seed rows int16: {rate_of['int16']:.0f} steps/s over the same episodes, "
              f"alternating (ratio to float32 {rate_of['int16'] / rate:.2f})")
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
