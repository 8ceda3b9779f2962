"""The paper's supervised phase on a scenario: the seed model, its oracle, its misses.

``seed_detector`` fits the seed on the labeled (handheld) split; ``oracle_detector`` adds
every stream frame with its ground truth (the label-everything upper bound);
``stream_report`` counts what the seed finds on the stream at the detection threshold
(the false negatives that make the SS baseline's negatives harmful).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from wsl_gym._progress import progress_bar
from wsl_gym.data.boxes import box_iou
from wsl_gym.data.scenario import Scenario
from wsl_gym.detector.bank import FrameBank, ground_truth_examples
from wsl_gym.detector.online import DETECTION_THRESHOLD, DetectorConfig, OnlineDetector

__all__ = ["StreamReport", "oracle_detector", "seed_detector", "stream_report"]


def seed_detector(scenario: Scenario, features: dict, config: DetectorConfig | None = None
                  ) -> OnlineDetector:
    """The seed model: an :class:`OnlineDetector` fitted on the labeled split."""
    config = config or DetectorConfig()
    examples = ground_truth_examples(features["labeled"], scenario.labeled,
                                     config.negative_iou, config.refine_min_iou)
    return OnlineDetector(len(scenario.class_names), config).fit(examples)


def oracle_detector(seed: OnlineDetector, stream: FrameBank, progress: bool = True
                    ) -> OnlineDetector:
    """A copy of ``seed`` with every stream frame added with its ground truth, retrained."""
    oracle = seed.copy()
    with progress_bar(len(stream), "oracle", enabled=progress, unit="frame") as bar:
        for i in range(len(stream)):
            oracle.add(stream.ground_truth(i))
            bar.update()
    return oracle.retrain()


@dataclass(frozen=True)
class StreamReport:
    """What a detector finds on a split at ``threshold``: ``frames_with_detection`` (share
    of frames with a detection >= threshold), ``correct`` and ``false`` such detections
    (correct: right class, IoU > 0.5 with a box), ``objects``, ``missed`` (non-difficult
    boxes no correct detection covers: the false negatives)."""

    threshold: float
    frames_with_detection: float
    correct: int
    false: int
    objects: int
    missed: int

    def as_dict(self) -> dict:
        return asdict(self)


def stream_report(detector: OnlineDetector, bank: FrameBank,
                  threshold: float = DETECTION_THRESHOLD, step: int = 1) -> StreamReport:
    """Count detections >= ``threshold`` and missed objects over every ``step``-th frame of
    ``bank``."""
    frames = correct = false = objects = found = 0
    indices = range(0, len(bank), step)
    for i in indices:
        frame = bank.frames[i]
        d = detector.predict(bank, i)
        sel = d.scores >= threshold
        frames += bool(sel.any())
        boxes, labels = d.boxes[sel], d.labels[sel]
        iou = box_iou(boxes, frame.boxes) if len(frame.boxes) else np.zeros((len(boxes), 0))
        match = (iou > 0.5) & (labels[:, None] == frame.labels[None, :])
        hit = match.any(1)
        correct += int(hit.sum())
        false += int((~hit).sum())
        counted = ~frame.difficult
        objects += int(counted.sum())
        found += int((match.any(0) & counted).sum())
    return StreamReport(threshold, frames / max(len(indices), 1), correct, false, objects,
                        objects - found)
