"""Write the README's picture: one episode of AL + SS (adaptive window + SS positives-only)
as a strip of rendered frames, every action among them.

    .venv/bin/python docs/make_episode_strip.py SCENARIO [--out docs/assets/episode_strip.png]

SCENARIO is a prepared scenario directory (``wsl-gym make-scenario`` then ``wsl-gym
prepare``) or a preset name the env resolves. A short window keeps it to minutes on a CPU
(CIV extracts features of stitched images for every frame with confident detections).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import gymnasium as gym

import wsl_gym
from baselines.policies import AdaptiveWindow, Combined, SSPositives
from wsl_gym.envs.rendering import episode_strip


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenario", help="prepared scenario directory or preset name")
    parser.add_argument("--out", type=Path, default=Path("docs/assets/episode_strip.png"))
    parser.add_argument("--seed", type=int, default=0, help="episode seed")
    parser.add_argument("--start", type=int, default=None, help="first stream frame")
    parser.add_argument("--window", type=int, default=30, help="frames in the episode")
    parser.add_argument("--budget", type=int, default=4, help="queries in the episode")
    parser.add_argument("--frames", type=int, default=6, help="frames in the strip")
    parser.add_argument("--columns", type=int, default=3)
    parser.add_argument("--retrain-every", type=int, default=10)
    parser.add_argument("--score-threshold", type=float, default=None,
                        help="the env's score_threshold (default: the env's)")
    parser.add_argument("--max-width", type=int, default=1200, help="of the PNG, px")
    args = parser.parse_args(argv)

    started = time.perf_counter()
    env = gym.make(wsl_gym.ENV_IDS[0], scenario=args.scenario, render_mode="rgb_array",
                   window=args.window, budget=args.budget, retrain_every=args.retrain_every,
                   report_test=False, **({} if args.score_threshold is None else
                                         {"score_threshold": args.score_threshold}))
    policy = Combined(AdaptiveWindow(), SSPositives())
    options = {} if args.start is None else {"start": args.start}
    name = env.unwrapped.scenario.root.name

    def title(summary: dict) -> str:
        counts = ", ".join(f"{n} {a.lower()}" for a, n in summary["actions"].items())
        return (f"{name}: {policy.name}, stream frames {summary['first_frame']}-"
                f"{summary['first_frame'] + summary['steps'] - 1} ({counts}), "
                f"val mAP {summary['map_val']:.3f} at the end")

    image, summary = episode_strip(env, policy, seed=args.seed, n_frames=args.frames,
                                   columns=args.columns, options=options, title=title,
                                   max_width=args.max_width)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"{args.out}: {image.shape[1]} x {image.shape[0]}, "
          f"{args.out.stat().st_size / 1024:.0f} KB, steps {summary['picked']} of "
          f"{summary['steps']} ({summary['actions']}), {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
