"""What the detection threshold does to the seed model's table-top detections and to CIV.

For each ``--thresholds`` value, on a prepared scenario (default ``scenarios/large-shift``)
with detector seed 0: on every ``--step``-th stream frame, the share of frames with a
detection >= the threshold, how many of those detections are correct / false, and how
many of the stream's objects are missed; then, on the first ``--civ-frames`` frames of a
skip-only episode (the seed model throughout), the share of frames whose confident
detections all pass CIV at that threshold (the paper pseudo-labels ~12% of the stream
under large shift, ~35% under small shift). Reference in the same run: the paper's 0.5.

    python benchmarks/detection_threshold.py --scenario scenarios/large-shift \
        --thresholds 0.5 0.2 0 -0.2
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import torch

import wsl_gym
from wsl_gym.detector.protocol import stream_report


def civ_pass_share(scenario: str, threshold: float, frames: int) -> float:
    env = gym.make(wsl_gym.ENV_IDS[0], scenario=scenario, score_threshold=threshold,
                   window=frames)
    obs, _ = env.reset(seed=0, options={"start": 0})
    passed, done = float(obs[5]), False
    for _ in range(frames - 1):
        obs, _, done, _, _ = env.step(0)
        passed += float(obs[5])
    return passed / frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="scenarios/large-shift")
    parser.add_argument("--thresholds", type=float, nargs="+", default=[0.5, 0.2, 0.0, -0.2])
    parser.add_argument("--step", type=int, default=3, help="every step-th stream frame")
    parser.add_argument("--civ-frames", type=int, default=500, help="0: skip the CIV pass")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    env = gym.make(wsl_gym.ENV_IDS[0], scenario=args.scenario, cross_validate=False)
    u = env.unwrapped
    print(f"{args.scenario}: seed 0, one stream frame in {args.step} "
          f"({len(range(0, len(u._stream), args.step))} frames); CIV on the first "
          f"{args.civ_frames}")
    print("| threshold | frames with a detection | correct / false | objects missed "
          "| frames passing CIV |")
    print("|---|---|---|---|---|")
    for t in args.thresholds:
        r = stream_report(u.seed_detector, u._stream, t, step=args.step)
        civ = (f"{civ_pass_share(args.scenario, t, args.civ_frames):.1%}"
               if args.civ_frames else "-")
        print(f"| {t:+.1f} | {r.frames_with_detection:.1%} | {r.correct} / {r.false} | "
              f"{r.missed} of {r.objects} | {civ} |", flush=True)


if __name__ == "__main__":
    main()
