"""How far the seed's figures move when the features move in their last bit: what another
CPU's rounding (another instruction set in the extractor's convolutions and products) can
do to a run. Each trial moves every cached RoI feature of the labeled, val and test splits
by -1, 0 or +1 float16 ulp at random, refits the seed (detector seed 0) and prints its val
and test mAP next to the unperturbed reference of the same run.

    python benchmarks/rounding_sensitivity.py [scenarios/large-shift] [--trials 3]
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import torch

from wsl_gym.data import load_scenario
from wsl_gym.detector.online import DetectorConfig
from wsl_gym.detector.protocol import seed_detector
from wsl_gym.features.cache import load_features


def one_ulp_apart(a: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``a`` (float16) with each entry moved by -1, 0 or +1 ulp."""
    a = np.asarray(a, dtype=np.float16)
    step = rng.integers(-1, 2, size=a.shape)
    up, down = np.nextafter(a, np.float16(np.inf)), np.nextafter(a, np.float16(-np.inf))
    return np.where(step > 0, up, np.where(step < 0, down, a)).astype(np.float16)


def seed_maps(scenario, features) -> tuple[float, float]:
    det = seed_detector(scenario, features, DetectorConfig())
    return tuple(det.evaluate(det.bank(features[s], scenario.splits[s]).precompute()).map
                 for s in ("val", "test"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("scenario_dir", nargs="?", default="scenarios/large-shift")
    parser.add_argument("--trials", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(2)
    scenario = load_scenario(args.scenario_dir)
    features = load_features(scenario)
    val, test = seed_maps(scenario, features)
    print(f"reference: seed val mAP {val:.4f}, test mAP {test:.4f}")
    moved = []
    for trial in range(args.trials):
        rng = np.random.default_rng(trial)
        perturbed = {split: replace(f, roi_features=one_ulp_apart(f.roi_features, rng),
                                    gt_features=one_ulp_apart(f.gt_features, rng))
                     if split in ("labeled", "val", "test") else f
                     for split, f in features.items()}
        v, t = seed_maps(scenario, perturbed)
        moved.append((v - val, t - test))
        print(f"features 1 ulp apart, trial {trial}: val {v:.4f} ({v - val:+.4f}), "
              f"test {t:.4f} ({t - test:+.4f})")
    largest = np.abs(np.array(moved)).max(0)
    print(f"largest move: val {largest[0]:.4f}, test {largest[1]:.4f}")


if __name__ == "__main__":
    main()
