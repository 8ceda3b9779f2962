"""The seed / oracle figures of a scenario (``wsl-gym seed``), mean and std over seeds."""

from __future__ import annotations

import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from wsl_gym.data import load_scenario
from wsl_gym.detector.online import DETECTION_THRESHOLD, DetectorConfig
from wsl_gym.detector.protocol import oracle_detector, seed_detector, stream_report
from wsl_gym.features.cache import load_features

__all__ = ["format_seed_figures", "seed_figures"]

SUMMARY_KEYS = ("seed_map_test", "oracle_map_test", "seed_map_val", "stream_missed",
                "stream_frames_with_detection", "fit_seconds")


def seed_figures(scenario_dir: str | Path, seeds: tuple[int, ...] | list[int] = (0, 1, 2),
                 config: DetectorConfig | None = None, progress: bool = True) -> dict:
    """Seed and oracle test mAP and the seed's stream misses at ``DETECTION_THRESHOLD``,
    per detector seed."""
    scenario = load_scenario(scenario_dir)
    features = load_features(scenario)
    config = config or DetectorConfig()
    runs = []
    for seed in seeds:
        start = time.perf_counter()
        det = seed_detector(scenario, features, replace(config, seed=int(seed)))
        fit_seconds = time.perf_counter() - start
        test = det.bank(features["test"], scenario.test)
        stream = det.bank(features["stream"], scenario.stream).precompute()
        report = stream_report(det, stream)
        oracle = oracle_detector(det, stream, progress=progress)
        runs.append({
            "seed": int(seed),
            "seed_map_test": det.evaluate(test).map,
            "oracle_map_test": oracle.evaluate(test).map,
            "seed_map_val": det.evaluate(det.bank(features["val"], scenario.val)).map,
            "stream_missed": report.missed,
            "stream_objects": report.objects,
            "stream_correct": report.correct,
            "stream_false": report.false,
            "stream_frames_with_detection": report.frames_with_detection,
            "fit_seconds": fit_seconds,
        })
    summary = {key: {"mean": float(np.mean([r[key] for r in runs])),
                     "std": float(np.std([r[key] for r in runs]))} for key in SUMMARY_KEYS}
    return {"scenario": scenario.name, "config": asdict(config), "runs": runs,
            "summary": summary}


def format_seed_figures(figures: dict) -> str:
    """A short table of :func:`seed_figures`."""
    s = figures["summary"]
    runs = figures["runs"]

    def pm(key: str, fmt: str = ".3f") -> str:
        return f"{s[key]['mean']:{fmt}} ± {s[key]['std']:{fmt}}"

    objects = runs[0]["stream_objects"]
    t = DETECTION_THRESHOLD
    lines = [
        f"scenario {figures['scenario']!r}, {len(runs)} seed(s) "
        f"({', '.join(str(r['seed']) for r in runs)})",
        f"  seed   test mAP  {pm('seed_map_test')}",
        f"  oracle test mAP  {pm('oracle_map_test')}   (seed + every stream frame labeled)",
        f"  seed   val  mAP  {pm('seed_map_val')}",
        f"  stream objects missed at score {t:g}: {pm('stream_missed', '.0f')} of {objects}; "
        f"frames with a detection >= {t:g}: {pm('stream_frames_with_detection', '.1%')} "
        f"({runs[0]['stream_correct']} correct, {runs[0]['stream_false']} false, seed "
        f"{runs[0]['seed']})",
        f"  seed fit {pm('fit_seconds', '.1f')} s",
    ]
    return "\n".join(lines)
