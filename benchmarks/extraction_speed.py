"""Feature extraction speed at the large-shift resolution, and feature-cache load time.

Prints images/s of `FeatureExtractor.extract` (backbone + RPN + RoIAlign, batches of 8,
320 x 240) with 2 torch threads, the ratio to the backbone's feature maps alone measured in
the same process (the floor), the backbone's speed against the same network with its
BatchNorms left unfolded (the reference), the backbone alone on one whole image and on
smaller windows with one thread (the least a CIV trial's re-extraction can cost), and, when
a prepared scenario is given, the cache load time.

    python benchmarks/extraction_speed.py [SCENARIO_DIR]
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch

from wsl_gym.features.backbone import load_backbone
from wsl_gym.features.extractor import FeatureExtractor


def best_of(fn, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    torch.set_num_threads(2)
    extractor = FeatureExtractor()
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (240, 320, 3), dtype=np.uint8) for _ in range(16)]
    extractor.extract(images[:8])  # warm-up
    full = best_of(lambda: extractor.extract(images))
    floor = best_of(lambda: [extractor.backbone_maps(images[k:k + 8]) for k in (0, 8)])
    print(f"extract: {len(images) / full:.1f} images/s at 320x240 "
          f"({1000 * full / len(images):.1f} ms/image); backbone alone "
          f"{len(images) / floor:.1f} images/s; ratio extract/backbone time {full / floor:.2f}")
    unfolded = load_backbone(extractor.config.backbone, fold_batchnorm=False)
    batches = [unfolded.preprocess(images[k:k + 8], None) for k in (0, 8)]
    reference = best_of(lambda: [unfolded.feature_maps(x) for x in batches])
    folded = best_of(lambda: [extractor.backbone.feature_maps(x) for x in batches])
    print(f"backbone with its BatchNorms folded: {len(images) / folded:.1f} images/s; "
          f"unfolded (reference) {len(images) / reference:.1f} images/s; "
          f"ratio {reference / folded:.2f}")
    torch.set_num_threads(1)  # as in a benchmark worker: CIV's floor per stitched image
    windows = {}
    for h, w in ((240, 320), (120, 160), (64, 96)):
        x = extractor.backbone.preprocess([images[0][:h, :w]], None)
        with torch.inference_mode():
            windows[f"{w}x{h}"] = best_of(lambda x=x: extractor.backbone.feature_maps(x))
    print("backbone alone on one image, 1 thread (a window around a pasted crop would cost "
          "at least this): " + ", ".join(f"{k} {1000 * v:.1f} ms" for k, v in windows.items()))
    torch.set_num_threads(2)
    n_large = 1500 + 1500 + 200 + 500
    minutes = n_large * full / len(images) / 60
    print(f"projected prepare of large-shift ({n_large} images): {minutes:.1f} min")
    if len(sys.argv) > 1:
        from wsl_gym.data import load_scenario
        from wsl_gym.features.cache import load_features

        scenario = load_scenario(sys.argv[1])
        start = time.perf_counter()
        feats = load_features(scenario)
        load = time.perf_counter() - start
        start = time.perf_counter()
        total = sum(float(np.asarray(f.roi_features[:, :1, :1]).sum()) for f in feats.values())
        touch = time.perf_counter() - start
        print(f"cache load of {scenario.name}: {load:.2f} s (hash check + memory map), "
              f"first touch {touch:.2f} s [{total:.0f}]")


if __name__ == "__main__":
    main()
