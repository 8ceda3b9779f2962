"""The seed / oracle figures of a scenario (``wsl-gym seed``), mean and std over seeds."""

from __future__ import annotations

from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from wsl_gym.data import load_scenario
from wsl_gym.detector.online import DETECTION_THRESHOLD, DetectorConfig
from wsl_gym.detector.protocol import oracle_detector, stream_report
from wsl_gym.features.cache import load_features

__all__ = ["format_seed_figures", "seed_figures"]

SUMMARY_KEYS = ("seed_map_test", "oracle_map_test", "seed_map_val", "stream_missed",
                "stream_frames_with_detection", "fit_seconds")


def seed_figures(scenario_dir: str | Path, seeds: tuple[int, ...] | list[int] = (0, 1, 2),
                 config: DetectorConfig | None = None, progress: bool = True) -> dict:
    """Seed and oracle test mAP and the seed's stream misses at ``DETECTION_THRESHOLD``,
    per detector seed. The seeds and their kernel rows come from (and go to) the caches
    the environment uses (:func:`~wsl_gym.envs.assets.load_assets`), so an env made on
    the scenario afterwards computes none of them again."""
    from wsl_gym.envs.assets import load_assets

    load_features(load_scenario(scenario_dir))  # refuses a missing cache, naming the fix
    config = config or DetectorConfig()
    runs = []
    for seed in seeds:
        assets = load_assets(scenario_dir, replace(config, seed=int(seed)))
        det = assets.seed
        test, stream = assets.bank("test"), assets.bank("stream")
        report = stream_report(det, stream)
        oracle = oracle_detector(det, stream, progress=progress)
        runs.append({
            "seed": int(seed),
            "seed_map_test": det.evaluate(test).map,
            "oracle_map_test": oracle.evaluate(test).map,
            "seed_map_val": det.evaluate(assets.bank("val")).map,
            "stream_missed": report.missed,
            "stream_objects": report.objects,
            "stream_correct": report.correct,
            "stream_false": report.false,
            "stream_frames_with_detection": report.frames_with_detection,
            "fit_seconds": assets.fit_seconds,
        })
    summary = {key: _mean_std([r[key] for r in runs]) for key in SUMMARY_KEYS}
    return {"scenario": assets.scenario.name, "config": asdict(config), "runs": runs,
            "summary": summary}


def _mean_std(values: list[float | None]) -> dict[str, float | None]:
    """Mean and std of the values that are there (a seed loaded from its cache has no fit
    time); None when none is."""
    known = [v for v in values if v is not None]
    if not known:
        return {"mean": None, "std": None}
    return {"mean": float(np.mean(known)), "std": float(np.std(known))}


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
        ("  seed fit: loaded from its cache" if s["fit_seconds"]["mean"] is None
         else f"  seed fit {pm('fit_seconds', '.1f')} s"),
    ]
    return "\n".join(lines)
