"""Aggregate steps per second of N envs: in one process sharing products
(``vector_entry_point``), against N separate envs in one process (``sync``) and in N
processes (``async``), under random valid actions over whole episodes.

Each way runs ``--episodes`` episodes per env after one warm-up episode, on the same
settings (default: 300-frame windows, budget 10, query-only, as training runs), all
in this process's reference run: the printed ratios compare them on the same machine state.

    python benchmarks/vector_speed.py [--scenario large-shift] [--num-envs 4] [--episodes 3]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import wsl_gym


def masks_of(envs: gym.vector.VectorEnv) -> np.ndarray:
    if hasattr(envs.unwrapped, "action_masks"):
        return envs.unwrapped.action_masks()
    return np.stack(envs.call("action_masks"))


def run(envs: gym.vector.VectorEnv, steps: int, seed: int) -> float:
    """Seconds for ``steps`` vector steps of random valid actions."""
    rng = np.random.default_rng(seed)
    envs.reset(seed=seed)
    start = time.perf_counter()
    for _ in range(steps):
        actions = np.array([rng.choice(np.flatnonzero(m)) for m in masks_of(envs)])
        envs.step(actions)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="large-shift")
    parser.add_argument("--num-envs", type=int, default=4)
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--window", type=int, default=300)
    parser.add_argument("--budget", type=int, default=10)
    parser.add_argument("--test-report", action="store_true",
                        help="report_test=True (the env's default; training turns it off)")
    args = parser.parse_args()
    settings = {"scenario": args.scenario, "window": args.window, "budget": args.budget,
                "cross_validate": False, "allow_pseudo_label": False,
                "report_test": args.test_report}
    steps = (args.window + 1) * args.episodes  # NEXT_STEP autoreset: one reset step each
    rates = {}
    for mode in ("vector_entry_point", "sync", "async"):
        start = time.perf_counter()
        envs = gym.make_vec(wsl_gym.ENV_IDS[0], num_envs=args.num_envs,
                            vectorization_mode=mode, **settings)
        made = time.perf_counter() - start
        run(envs, args.window + 1, 0)  # warm-up
        seconds = run(envs, steps, 1)
        envs.close()
        rates[mode] = args.num_envs * steps / seconds
        print(f"{mode}: {rates[mode]:.0f} env steps/s in all ({args.num_envs} envs, "
              f"{args.episodes} episodes each; made in {made:.1f} s)")
    base = rates["vector_entry_point"]
    print(f"vector_entry_point / sync: {base / rates['sync']:.2f}; vector_entry_point / async: "
          f"{base / rates['async']:.2f}")


if __name__ == "__main__":
    main()
