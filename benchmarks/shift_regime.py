"""Does a seed model trained on handheld frames make the paper's mistake on the table top?

For each ``--shift`` value, renders a reduced large-shift world (600 labeled, 500 stream,
40 val, 200 test frames) into a temp folder (or ``--out``), prepares its features, fits
the seed :class:`~wsl_gym.detector.OnlineDetector` (``--sigma``, ``--penalty``; the rest
the defaults) and prints its test mAP, an oracle's (seed + every stream frame with its
ground truth), and on the stream the share of frames with a detection >= 0.5, how many of
those are correct, and how many stream objects are missed. The paper's regime: a decent
seed whose confident detections are precise but find few of the objects.

    python benchmarks/shift_regime.py --shift 0.25 0.5
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace
from pathlib import Path

import torch

from wsl_gym.data import load_scenario
from wsl_gym.data.synthetic import get_preset, make_scenario
from wsl_gym.data.synthetic.presets import ALL_VIEWS, HandheldPart, SplitSpec, TabletopPart
from wsl_gym.detector import DetectorConfig
from wsl_gym.detector.protocol import oracle_detector, seed_detector, stream_report
from wsl_gym.features.cache import load_features, prepare_features


def reduced_world(shift: float):
    return replace(get_preset("large-shift", shift=shift), name=f"shift-{shift}", splits={
        "labeled": SplitSpec((HandheldPart(2, 25, ALL_VIEWS),)),
        "stream": SplitSpec((TabletopPart(5, 100, ("white",)),)),
        "val": SplitSpec((TabletopPart(2, 20, ("pois",), frame_step=5),)),
        "test": SplitSpec((TabletopPart(10, 20, ("pois",), frame_step=5),)),
    })


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--shift", type=float, nargs="+", default=[0.25, 0.5])
    parser.add_argument("--out", type=Path, default=None, help="keep the worlds here")
    parser.add_argument("--sigma", type=float, default=DetectorConfig.sigma)
    parser.add_argument("--penalty", type=float, default=DetectorConfig.penalty)
    args = parser.parse_args()
    torch.set_num_threads(2)
    base = args.out or Path(tempfile.mkdtemp(prefix="shift-regime-"))
    config = DetectorConfig(sigma=args.sigma, penalty=args.penalty)
    for shift in args.shift:
        root = make_scenario(reduced_world(shift), base / f"shift-{shift}", seed=0)
        scenario = load_scenario(root)
        prepare_features(scenario)
        feats = load_features(scenario)
        seed = seed_detector(scenario, feats, config)
        test = seed.bank(feats["test"], scenario.test)
        stream = seed.bank(feats["stream"], scenario.stream)
        oracle = oracle_detector(seed, stream)
        print(f"shift {shift} (sigma {args.sigma}, penalty {args.penalty:g}): seed test mAP "
              f"{seed.evaluate(test).map:.3f}, oracle {oracle.evaluate(test).map:.3f}")
        for t in (0.5, 0.0):
            r = stream_report(seed, stream, t)
            print(f"  score >= {t:+.1f}: {r.frames_with_detection:.0%} of stream frames, "
                  f"{r.correct} correct / {r.false} false detections, {r.missed} of "
                  f"{r.objects} stream objects missed")


if __name__ == "__main__":
    main()
