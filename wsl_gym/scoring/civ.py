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
mean consistency over its detections, and the frame passes when all of them do.

The stitched image depends only on (source frame, pasted pixel box, target image,
position, size), never on the model, so its RoI boxes and features are cached (in memory,
and on disk under ``cache_dir`` when given); with the cache warm, CIV of a frame costs
kernel evaluations only. Trial draws come from a generator seeded by (``seed``, frame
index, detection box, class): the same frame and detection give the same trials, with or
without the cache.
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
    resize to 0.6 outside [0.2, 0.6]; ``seed`` drives every trial."""

    trials: int = 5
    min_successes: int = 3
    threshold: float = 0.5
    iou: float = 0.5
    min_size: float = 0.2
    max_size: float = 0.6
    seed: int = 0


@dataclass(frozen=True)
class CIVResult:
    """CIV of one frame: per checked detection (those >= threshold) its ``successes``,
    ``consistency`` and ``passed``; ``score`` (mean consistency, 0 without detections) and
    ``passed`` (every detection passed and there is at least one)."""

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


MEMORY_ENTRIES = 2000
"""Stitched images kept in memory (each ~0.8 MB of features + ~1.2 MB of kernel rows);
older ones are dropped first and re-read from the disk cache when needed."""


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
        self._memory: OrderedDict[str, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._images: dict[Path, np.ndarray] = {}
        self._rows_basis = None
        self._targets_of: dict[int, list[Frame]] = {}
        self._rows: OrderedDict[str, np.ndarray] = OrderedDict()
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

    def _stitched_rois(self, frame: Frame, box: np.ndarray, target: Frame,
                       rng: np.random.Generator
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
        """(pasted box, RoI boxes (P, 4), RoI features (P, D), cache key) of one trial."""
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
        if key not in self._memory:
            _bounded_put(self._memory, key, self._load(key) or self._extract(key, stitched))
        boxes, feats = self._memory[key]
        return pasted, boxes, feats, key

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

    def _kernel_rows(self, detector: OnlineDetector, key: str, feats: np.ndarray) -> np.ndarray:
        """Kernel rows of a stitched image's RoIs against ``detector``'s fixed centres,
        kept per basis (every copy and update of one seed model shares its basis)."""
        basis = detector.basis_
        if self._rows_basis is not basis:
            self._rows_basis, self._rows = basis, OrderedDict()
        if key not in self._rows:
            _bounded_put(self._rows, key, basis.kernel_rows(feats))
        return self._rows[key]

    def validate(self, detector: OnlineDetector, frame_index: int, frame: Frame,
                 detections: Detections) -> CIVResult:
        """CIV of ``frame`` (index ``frame_index`` of its split) and its ``detections``."""
        cfg = self.config
        checked = np.flatnonzero(detections.scores >= cfg.threshold)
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
                pasted, boxes, feats, key = self._stitched_rois(frame, box, target, rng)
                K = self._kernel_rows(detector, key, feats)
                s = detector.score_rows(K)[:, c]
                top = int(np.argmax(s))
                refined = detector.refine(feats[top:top + 1], boxes[top:top + 1], c,
                                          target.width, target.height)
                if s[top] > cfg.threshold and box_iou(refined, pasted[None])[0, 0] > cfg.iou:
                    scores.append(float(s[top]))
            successes[k] = len(scores)
            consistency[k] = float(np.mean(scores)) if scores else 0.0
        passed = successes >= cfg.min_successes
        return CIVResult(checked, successes, consistency, passed,
                         float(consistency.mean()) if len(checked) else 0.0,
                         bool(len(checked) and passed.all()))
