"""How many stitched images CIV needs: distinct per episode, and new against earlier ones.

Random valid actions (query, pseudo-label, skip) over the whole stream (or ``--window``
frames), CIV on, as in ``env_speed.py`` without ``--query-only``. CIV's scoring is replaced
by its planning (:meth:`~wsl_gym.scoring.civ.CrossImageValidator.plan`: each trial's
stitched image named without touching pixels) and every frame is reported as failing; a
random policy's actions do not read CIV (its action mask does not depend on it), so the
episodes, their retrains and the detections CIV is asked about are those of the real run.
What it prints bounds any cache of stitched images: each one costs an extraction the first
time (``benchmarks/extraction_speed.py``) and its kernel rows (300 x M float32) after.
``--capacities`` replays the trials through least-recently-used caches holding that many
images (what CIV's disk bound does) and prints the share of trials each one serves.

    python benchmarks/civ_demand.py [--scenario large-shift] [--episodes 6] [--budget 20]
        [--window 300] [--stream-range 0 1000] [--capacities 3300 10000 20000]
"""

from __future__ import annotations

import argparse
import time
from collections import OrderedDict

import gymnasium as gym
import numpy as np
import torch
from episodes import random_episode

import wsl_gym
from wsl_gym.scoring import civ


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="large-shift")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--budget", type=int, default=20)
    parser.add_argument("--window", type=int, default=None, help="frames per episode")
    parser.add_argument("--stream-range", type=int, nargs=2, default=None,
                        metavar=("START", "STOP"),
                        help="the stream frames episodes come from (training: 0 1000)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--capacities", type=int, nargs="*", default=[],
                        help="stitched images held by the LRU caches to replay the trials in")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    planned: list[set[str]] = []
    calls = [0]
    lru: dict[int, OrderedDict] = {c: OrderedDict() for c in args.capacities}
    served = dict.fromkeys(args.capacities, 0)
    trials_seen = [0]

    def replay(keys: list[str]) -> None:
        """``keys`` (a frame's trials, in order) through each LRU cache."""
        trials_seen[0] += len(keys)
        for capacity, cache in lru.items():
            for key in dict.fromkeys(keys):
                if key in cache:
                    served[capacity] += keys.count(key)
                    cache.move_to_end(key)
                else:
                    served[capacity] += keys.count(key) - 1  # the frame's later trials
                    cache[key] = None
                    if len(cache) > capacity:
                        cache.popitem(last=False)

    def plan_only(self, detector, frame_index, frame, detections) -> civ.CIVResult:
        checked, trials = self.plan(frame_index, frame, detections)
        planned[-1].update(t.key for t in trials)
        replay([t.key for t in trials])
        calls[0] += 1
        none = np.zeros(len(checked))
        return civ.CIVResult(checked, none.astype(np.int64), none, none.astype(bool), 0.0,
                             False)

    civ.CrossImageValidator.validate = plan_only
    env = gym.make(wsl_gym.ENV_IDS[0], scenario=args.scenario, window=args.window,
                   budget=args.budget, report_test=False,
                   stream_range=tuple(args.stream_range) if args.stream_range else None)
    seen: set[str] = set()
    for episode in range(args.episodes):
        planned.append(set())
        calls[0] = 0
        start = time.perf_counter()
        steps = random_episode(env, episode)
        keys = planned[-1]
        print(f"episode {episode}: {steps} frames, {calls[0]} cross-validated, "
              f"{len(keys)} stitched images ({len(keys - seen)} not in earlier episodes); "
              f"{time.perf_counter() - start:.0f} s", flush=True)
        seen |= keys
    print(f"stitched images over {args.episodes} episodes: {len(seen)}")
    for capacity in args.capacities:
        print(f"an LRU cache of {capacity} images serves "
              f"{100 * served[capacity] / max(trials_seen[0], 1):.1f}% of the "
              f"{trials_seen[0]} trials")


if __name__ == "__main__":
    main()
