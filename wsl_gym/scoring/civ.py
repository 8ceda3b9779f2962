"""Cross-image validation (CIV, from SSM): how consistent is a detection out of its context?

For each detection (box ``b``, class ``c``, score >= ``threshold``) of a stream frame,
``trials`` times: paste the pixels of ``b`` (hard overwrite) at a random position into a
random labeled image that holds no object of class ``c``, resizing the crop to 0.6 of
that image's size when it is larger than 0.6 or smaller than 0.2 of it (size = the larger
of the width and height ratios; the aspect ratio is kept); run the feature extractor on
the stitched image and score its RoIs with the current detector; the trial succeeds when
the top-scoring RoI for ``c`` scores > ``threshold`` and its refined box has IoU > 0.5
with the pasted box. A detection passes at >= ``min_successes`` (3 of 5); its consistency
is the mean score of its successful trials (0 when none); the frame's CIV score is the
mean consistency over its detections, and the frame passes when all of them do. Only the
``max_detections`` (5) best detections of a frame are checked: SSM checks every one, but
a weak model can have dozens above a low threshold, each costing 5 extractions.

The stitched image depends only on (source frame, pasted pixel box, target image,
position, size), never on the model, so its RoI boxes and features are cached on disk
under ``cache_dir`` (when given), and their kernel rows against the seed's Nyström centres
(which every copy and update of that seed keeps) in memory: with the cache warm, a trial
costs one product with the current model's coefficients. Trial draws come from a
generator seeded by (``seed``, frame index, detection box, class): the same frame and
detection give the same trials, with or without the cache.
"""

from __future__ import annotations

import hashlib
import io
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from wsl_gym._io import atomic_write_bytes
from wsl_gym.data.boxes import box_iou
from wsl_gym.data.images import read_image
from wsl_gym.data.scenario import Frame
from wsl_gym.detector.bank import Detections
from wsl_gym.detector.online import OnlineDetector

__all__ = ["CIVConfig", "CIVResult", "CrossImageValidator", "paste"]


@dataclass(frozen=True)
class CIVConfig:
    """SSM's constants: 5 trials, pass at 3 successes, score and IoU thresholds 0.5,
    resize to 0.6 outside [0.2, 0.6]; ``seed`` drives every trial. ``max_detections``:
    only a frame's best confident detections are checked (each costs ``trials``
    extractions the first time; a weak model can have dozens above the threshold)."""

    trials: int = 5
    min_successes: int = 3
    threshold: float = 0.5
    iou: float = 0.5
    min_size: float = 0.2
    max_size: float = 0.6
    max_detections: int = 5
    seed: int = 0


@dataclass(frozen=True)
class CIVResult:
    """CIV of one frame: per checked detection (the ``max_detections`` best of those >=
    threshold) its ``successes``, ``consistency`` and ``passed``; ``score`` (mean
    consistency, 0 without detections) and ``passed`` (every checked detection passed and
    there is at least one)."""

    detections: np.ndarray
    successes: np.ndarray
    consistency: np.ndarray
    detection_passed: np.ndarray
    score: float
    passed: bool


def paste(target: np.ndarray, crop: np.ndarray, rng: np.random.Generator,
          min_size: float = 0.2, max_size: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    """``target`` with ``crop`` pasted (hard overwrite) at a random position; returns the
    stitched image and the pasted box ``(4,)`` xyxy (VOC inclusive pixels)."""
    H, W = target.shape[:2]
    h, w = crop.shape[:2]
    ratio = max(w / W, h / H)
    if ratio > max_size or ratio < min_size:
        f = max_size / ratio
        w, h = max(1, min(W, int(round(w * f)))), max(1, min(H, int(round(h * f))))
        crop = cv2.resize(crop, (w, h), interpolation=cv2.INTER_LINEAR)
    x = int(rng.integers(0, W - w + 1))
    y = int(rng.integers(0, H - h + 1))
    out = target.copy()
    out[y:y + h, x:x + w] = crop
    return out, np.array([x, y, x + w - 1, y + h - 1], dtype=np.float64)


MEMORY_ENTRIES = 4000
"""Stitched images whose scoring inputs (kernel rows against the seed's centres and
refinement features: ~1.5 MB at M = 1,000) are kept in memory, about the confident
detections of a 1,500-frame stream; older ones are dropped first and rebuilt
from the disk cache of stitched RoIs when needed."""


def _bounded_put(store: OrderedDict, key: str, value) -> None:
    store[key] = value
    while len(store) > MEMORY_ENTRIES:
        store.popitem(last=False)


class CrossImageValidator:
    """CIV of stream frames against ``labeled`` frames, with a cache of stitched RoIs.

    ``extractor`` is the :class:`~wsl_gym.features.extractor.FeatureExtractor` whose cached
    features the detector was trained on. ``validate(detector, frame_index, frame,
    detections)`` returns a :class:`CIVResult`.
    """

    def __init__(self, extractor, labeled: Sequence[Frame], config: CIVConfig | None = None,
                 cache_dir: str | Path | None = None) -> None:
        self.extractor = extractor
        self.labeled = tuple(labeled)
        self.config = config or CIVConfig()
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self._images: dict[Path, np.ndarray] = {}
        self._rows_basis = None
        self._targets_of: dict[int, list[Frame]] = {}
        self._rows: OrderedDict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()
        self.extractions = 0

    def _targets(self, c: int) -> list[Frame]:
        """The labeled frames holding no object of class ``c`` (computed once per class)."""
        if c not in self._targets_of:
            self._targets_of[c] = [t for t in self.labeled if c not in t.labels]
        return self._targets_of[c]

    def _image(self, path: Path) -> np.ndarray:
        if path not in self._images:
            self._images[path] = read_image(path)
        return self._images[path]

    def _stitched_rois(self, detector: OnlineDetector, frame: Frame, box: np.ndarray,
                       target: Frame, rng: np.random.Generator
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(pasted box, RoI boxes (P, 4), their kernel rows against ``detector``'s centres
        (P, M) and refinement features (P, r)) of one trial."""
        x1, y1, x2, y2 = (int(v) for v in np.round(box))
        source = self._image(frame.image_path)
        x1, y1 = max(x1, 0), max(y1, 0)
        x2, y2 = min(x2, source.shape[1] - 1), min(y2, source.shape[0] - 1)
        crop = source[y1:y2 + 1, x1:x2 + 1]
        stitched, pasted = paste(self._image(target.image_path), crop, rng,
                                 self.config.min_size, self.config.max_size)
        key = hashlib.sha256(repr((str(frame.image_path), (x1, y1, x2, y2),
                                   str(target.image_path), pasted.tolist())).encode()
                             ).hexdigest()[:32]
        basis = detector.basis_
        if self._rows_basis is not basis:  # every copy and update of a seed shares its basis
            self._rows_basis, self._rows = basis, OrderedDict()
        if key not in self._rows:
            boxes, feats = self._load(key) or self._extract(key, stitched)
            _bounded_put(self._rows, key, (boxes, basis.kernel_rows(feats),
                                           basis.refine_features(feats)))
        boxes, K, R = self._rows[key]
        return pasted, boxes, K, R

    def _load(self, key: str) -> tuple[np.ndarray, np.ndarray] | None:
        if self.cache_dir is None:
            return None
        path = self.cache_dir / f"{key}.npz"
        if not path.exists():
            return None
        with np.load(path) as data:
            return data["boxes"], data["features"]

    def _extract(self, key: str, stitched: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        (result,) = self.extractor.extract([stitched])
        self.extractions += 1
        boxes, feats = result.boxes, result.roi_features.astype(np.float16)
        if self.cache_dir is not None:
            buf = io.BytesIO()
            np.savez(buf, boxes=boxes, features=feats)
            atomic_write_bytes(self.cache_dir / f"{key}.npz", buf.getvalue())
        return boxes, feats

    def validate(self, detector: OnlineDetector, frame_index: int, frame: Frame,
                 detections: Detections) -> CIVResult:
        """CIV of ``frame`` (index ``frame_index`` of its split) and its ``detections``."""
        cfg = self.config
        confident = np.flatnonzero(detections.scores >= cfg.threshold)
        checked = confident[np.argsort(-detections.scores[confident], kind="stable")]
        checked = checked[:cfg.max_detections]
        successes = np.zeros(len(checked), dtype=np.int64)
        consistency = np.zeros(len(checked))
        for k, d in enumerate(checked):
            c = int(detections.labels[d])
            box = detections.boxes[d]
            targets = self._targets(c)
            if not targets:
                continue
            seed = (cfg.seed, int(frame_index), c, *(int(v) for v in np.round(box)))
            rng = np.random.default_rng(seed)
            scores = []
            for _ in range(cfg.trials):
                target = targets[int(rng.integers(len(targets)))]
                pasted, boxes, K, R = self._stitched_rois(detector, frame, box, target, rng)
                s = detector.score_rows(K)[:, c]
                top = int(np.argmax(s))
                refined = detector.refine(R[top:top + 1], boxes[top:top + 1], c, target.width,
                                          target.height)
                if s[top] > cfg.threshold and box_iou(refined, pasted[None])[0, 0] > cfg.iou:
                    scores.append(float(s[top]))
            successes[k] = len(scores)
            consistency[k] = float(np.mean(scores)) if scores else 0.0
        passed = successes >= cfg.min_successes
        return CIVResult(checked, successes, consistency, passed,
                         float(consistency.mean()) if len(checked) else 0.0,
                         bool(len(checked) and passed.all()))
