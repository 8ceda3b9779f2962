"""Seed rows in int16 against float32: the same fixed actions, the mAP each gives.

Two envs on the whole stream (``--budget`` queries), one with ``seed_rows="float32"`` and
one with ``"int16"``, play the same actions: a query every ``--every`` frames and, in the
second sequence, a pseudo-label every 7th frame besides (no CIV). Prints the seed's val
mAP, the final val and test mAP of each, their differences (the goal: within 0.002) and the
bytes of each format's seed files.

    python benchmarks/seed_rows.py [--scenario large-shift] [--budget 40] [--every 30]
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import torch

import wsl_gym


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


if __name__ == "__main__":
    main()
