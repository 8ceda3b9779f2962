"""What starting the benchmark's worker processes costs: one benchmark over 2 workers, then
the same benchmark again in the same process.

The benchmark's workers fork from a forkserver, one per process, that imports their module
(torch, SB3, the env) once (:func:`wsl_gym._fork.forkserver_context`): the first pool waits
for that import, a later pool in the same process (a notebook, a script running several
benchmarks, the test suite) starts at once. Reference in the same process: the same jobs
run here without workers (``jobs=1``), after the pools. Every run writes to its own
temporary folder, so none resumes another's rows; the seed detectors are fitted before
the first run.

    python benchmarks/pool_start.py [--scenario tiny] [--trials 2] [--runs 3]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from baselines.benchmark import run_benchmark

POLICIES = ["supervised", "fixed-window", "coin-flip"]
SETTINGS = {"retrain_every": 30}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="tiny")
    parser.add_argument("--trials", type=int, default=2)
    parser.add_argument("--runs", type=int, default=3, help="benchmarks over the pool")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        def seconds(jobs: int, k: int) -> float:
            start = time.perf_counter()
            rows = run_benchmark([args.scenario], args.trials, [2], Path(tmp) / f"{jobs}-{k}",
                                 jobs=jobs, policies=POLICIES, settings=SETTINGS,
                                 progress=False)
            assert len(rows) == args.trials * len(POLICIES)
            return time.perf_counter() - start

        seconds(1, -1)  # the scenario, its features and the seed detectors, made here
        pools = [seconds(2, k) for k in range(args.runs)]
        alone = seconds(1, 0)
    jobs = args.trials * len(POLICIES)
    print(f"{jobs} episodes over 2 workers: first pool {pools[0]:.1f} s, later pools in this "
          f"process " + ", ".join(f"{s:.1f}" for s in pools[1:]) + f" s; here without "
          f"workers {alone:.1f} s (ratio of a later pool to it "
          f"{min(pools[1:], default=pools[0]) / alone:.2f})")


if __name__ == "__main__":
    main()
