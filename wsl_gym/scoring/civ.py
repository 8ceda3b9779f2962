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
under ``cache_dir`` (when given; its keys name the images by their paths relative to
``root``, the scenario's folder, so the cache serves the scenario however its path is
spelled and wherever it moves), and their kernel rows against the seed's Nyström centres
(which every copy and update of that seed keeps) in memory: with the cache warm, a trial
costs one product with the current model's coefficients. With ``rows_on_disk`` those rows
are also kept on disk, under ``cache_dir/rows-<basis fingerprint>/`` (~1.5 MB an image at
M = 1,000): a later episode or process then reads an image's rows (~1 ms,
``benchmarks/civ_cache_read.py``) instead of computing them again (~21 ms, one thread),
the same bits, for a disk cache that grows by GBs over a training run. The rows are the
raw kernel rows ``K``, scored as ``K alpha`` for the trial's class: the whitened rows the
banks hold (``Phi = K T^-1``, scored as ``Phi beta``) would cost a triangular solve per
image, ~40% of its scoring time, for the same scores up to float32 rounding. Processes
sharing a disk cache claim a stitched image before extracting it, so none redoes one that
another is making.
Trial draws come from a generator seeded by (``seed``, frame index, detection box,
class): the same frame and detection give the same trials, with or without the cache.
"""

from __future__ import annotations

import io
import os
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path, PurePosixPath

import cv2
import numpy as np

from wsl_gym._io import Claim, atomic_write_bytes
from wsl_gym._threads import over_ranges
from wsl_gym.data.boxes import paired_box_iou
from wsl_gym.data.images import read_image
from wsl_gym.data.scenario import Frame
from wsl_gym.detector.bank import Detections
from wsl_gym.detector.online import OnlineDetector
from wsl_gym.scoring import civ_wanted
from wsl_gym.scoring.civ_store import (
    ROWS_KINDS,
    RowsStore,
    civ_bound,
    quantise_rows,
    quantised_scores,
)
from wsl_gym.scoring.civ_wanted import image_key

__all__ = ["CIVConfig", "CIVResult", "CrossImageValidator", "Trial", "paste", "paste_box"]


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
    rows: str = "float32"
    """How the disk store of kernel rows keeps them (``rows_on_disk``):
    ``"float32"``, the exact path and the default (raw rows ``K``, the bits of rows
    computed in memory, their top RoI and its score ``K alpha`` in float64:
    :meth:`~wsl_gym.detector.online.OnlineDetector.kernel_top`); ``"int16"``, an
    approximation: whitened rows quantised per row, scored ``Phi beta`` (half the bytes,
    twice as fast to read and score, up to 5.6e-4 on a top score; every trial and frame
    verdict the exact path's on ``large-shift``'s first 300 stream frames,
    ``benchmarks/civ_scoring.py``; not the default, which stays exact)."""

    proposals: int | None = None
    """How many of a stitched image's RoIs are scored: ``None``, all of them (the
    extractor's 300, the exact path and the default); ``N``, an approximation: the first
    ``N`` by objectness (the RPN's order), so that an image's stored rows, refinement
    features and RoI file take ``N / 300`` of the bytes and a cache under one bound holds
    ``300 / N`` times the images. At ``N = 100`` the top RoI of a trial is among them in
    99.8% of trials on ``large-shift`` (``benchmarks/civ_scoring.py``)."""

    def __post_init__(self) -> None:
        if self.rows not in ROWS_KINDS:
            raise ValueError(f"CIVConfig.rows must be one of {ROWS_KINDS} (found "
                             f"{self.rows!r})")
        if self.proposals is not None and (
                isinstance(self.proposals, bool) or not isinstance(self.proposals, int)
                or self.proposals < 1):
            raise ValueError(f"CIVConfig.proposals must be None (all RoIs) or an int >= 1 "
                             f"(found {self.proposals!r})")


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


def paste_box(target_shape: tuple[int, ...], crop_shape: tuple[int, ...],
              rng: np.random.Generator, min_size: float = 0.2, max_size: float = 0.6
              ) -> np.ndarray:
    """Where :func:`paste` puts a crop of ``crop_shape`` into an image of ``target_shape``:
    the pasted box ``(4,)`` xyxy (VOC inclusive pixels), drawn from ``rng`` as
    :func:`paste` draws it (so planning a trial needs no pixels)."""
    H, W = target_shape[:2]
    h, w = crop_shape[:2]
    ratio = max(w / W, h / H)
    if ratio > max_size or ratio < min_size:
        f = max_size / ratio
        w, h = max(1, min(W, int(round(w * f)))), max(1, min(H, int(round(h * f))))
    x = int(rng.integers(0, W - w + 1))
    y = int(rng.integers(0, H - h + 1))
    return np.array([x, y, x + w - 1, y + h - 1], dtype=np.float64)


def paste(target: np.ndarray, crop: np.ndarray, rng: np.random.Generator,
          min_size: float = 0.2, max_size: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    """``target`` with ``crop`` pasted (hard overwrite) at a random position; returns the
    stitched image and the pasted box ``(4,)`` xyxy (VOC inclusive pixels)."""
    box = paste_box(target.shape, crop.shape, rng, min_size, max_size)
    return paste_at(target, crop, box), box


def paste_at(target: np.ndarray, crop: np.ndarray, box: np.ndarray) -> np.ndarray:
    """A copy of ``target`` with ``crop`` resized to ``box`` (xyxy, inclusive pixels, from
    :func:`paste_box`) and written over it there."""
    x, y, x2, y2 = (int(v) for v in box)
    w, h = x2 - x + 1, y2 - y + 1
    if crop.shape[:2] != (h, w):
        crop = cv2.resize(crop, (w, h), interpolation=cv2.INTER_LINEAR)
    out = target.copy()
    out[y:y + h, x:x + w] = crop
    return out


@dataclass(frozen=True)
class Trial:
    """One planned CIV trial: which detection, class, target frame, source pixel box and
    pasted box, and its stitched image's name (what its ``key`` hashes)."""

    detection: int
    label: int
    target: Frame
    source_box: tuple[int, int, int, int]
    pasted: np.ndarray
    key: str
    image: tuple


MEMORY_BYTES = 512 * 2**20
"""Bytes of stitched images' scoring inputs (kernel rows against the seed's centres and
refinement features: ~1.5 MB an image at M = 1,000) kept in memory; older ones are dropped
first and rebuilt from the disk cache of stitched RoIs when needed. Each image is scored
once per episode, so memory only serves later episodes of one process: with the bound, a
300-frame full-action large-shift episode (975 stitched images) peaks at 2.93 GB RSS
against 3.50 GB unbounded (``benchmarks/memory.py``)."""


ROWS_SHARE = 0.9
"""Share of the disk bound (``WSL_GYM_CIV_CACHE_GB``, default 8 GB) of one scenario's CIV
cache that its rows stores may take (least recently used slots reused). The stitched
images' RoI files take what the stores leave, and at least the rest of the bound (least
recently used deleted, :meth:`CrossImageValidator.prune_features`): with no store, the
whole bound; beside a full one, 10%. A slot holds what scoring an image needs (an image
falls out of a full store and is extracted again when its RoI file went too), so it is the
form worth the bytes: with ``proposals=100, rows="int16"`` a slot takes 0.25 MB, the
image's RoI file 0.22 MB."""

PLANNED_DETECTIONS = 200_000
"""Detections whose planned trials are kept in memory (then forgotten all at once)."""

PRUNE_EVERY = 64
"""RoI files written between two prunings."""


CACHE_SUFFIX = ".npys"
"""Suffix of CIV's cache files: a stitched image's RoI boxes and features, and (with
``rows_on_disk``) its boxes, kernel rows and refinement features, as ``.npy`` records one
after another (``np.load`` on the open file reads them in turn)."""


PARALLEL_TRIALS = 2
"""Stitched images per thread, at least, when a frame's trials are read and scored over
torch's threads (:func:`~wsl_gym._threads.over_ranges`): each is a pass over ~1.5 MB."""


def _each(fn, items) -> list:
    """``[fn(x) for x in items]``, its items split over torch's threads (compiled loops
    and BLAS products, which release the GIL); the same results in the same order."""
    items = list(items)
    parts = over_ranges(lambda lo, hi: [fn(x) for x in items[lo:hi]], len(items),
                        PARALLEL_TRIALS)
    return [x for part in parts for x in part]


def _read_arrays(path: Path, count: int) -> tuple[np.ndarray, ...] | None:
    """The ``count`` arrays :func:`_write_arrays` saved at ``path``, or None when there is
    no such file."""
    try:
        with open(path, "rb") as f:
            return tuple(np.load(f, allow_pickle=False) for _ in range(count))
    except FileNotFoundError:
        return None
    except (ValueError, EOFError) as e:
        raise ValueError(f"CIV cache file {path} is not {count} arrays ({e}); delete it "
                         "and it is made again") from None


def _write_arrays(path: Path, *arrays: np.ndarray) -> None:
    """``arrays`` one after another as ``.npy`` records in one file at ``path`` (no zip
    archive: a read costs no CRC), written whole or not at all."""
    buf = io.BytesIO()
    for a in arrays:
        np.save(buf, a, allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


class _RowsStore:
    """Scoring inputs by stitched image, oldest dropped first past ``limit`` bytes."""

    def __init__(self, limit: int = MEMORY_BYTES) -> None:
        self.limit, self.nbytes = limit, 0
        self._items: OrderedDict[str, tuple[np.ndarray, ...]] = OrderedDict()

    def __contains__(self, key: str) -> bool:
        return key in self._items

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, key: str) -> tuple[np.ndarray, ...]:
        return self._items[key]

    def put(self, key: str, value: tuple[np.ndarray, ...]) -> None:
        if key in self._items:
            self.nbytes -= sum(a.nbytes for a in self._items.pop(key))
        self._items[key] = value
        self.nbytes += sum(a.nbytes for a in value)
        while self.nbytes > self.limit and self._items:
            self.nbytes -= sum(a.nbytes for a in self._items.popitem(last=False)[1])


class CrossImageValidator:
    """CIV of stream frames against ``labeled`` frames, with a cache of stitched RoIs.

    ``extractor`` is the :class:`~wsl_gym.features.extractor.FeatureExtractor` whose cached
    features the detector was trained on; the stitched images' kernel rows are computed on
    its ``device``. ``root``: the folder the images' paths are named from in the cache's
    keys (default: their resolved absolute paths). ``validate(detector, frame_index, frame,
    detections)`` returns a :class:`CIVResult`. ``trials`` and ``extractions`` count the
    trials scored and the stitched images extracted for them so far, here or by another
    process (the others came from the caches); ``helped``, the images this process's helper
    extracted for others (:mod:`~wsl_gym.scoring.civ_wanted`).
    """

    def __init__(self, extractor, labeled: Sequence[Frame], config: CIVConfig | None = None,
                 cache_dir: str | Path | None = None, rows_on_disk: bool = False,
                 root: str | Path | None = None) -> None:
        self.extractor = extractor
        self.root = None if root is None else Path(root).resolve()
        self._names: dict[Path, str] = {}
        self._folders: dict[Path, str] = {}
        self.labeled = tuple(labeled)
        self.config = config or CIVConfig()
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        if rows_on_disk and self.cache_dir is None:
            raise ValueError("rows_on_disk needs a cache_dir")
        self.rows_on_disk = rows_on_disk
        self.bound = civ_bound(self.cache_dir)
        self._store_basis = None
        self._store_: RowsStore | None = None
        self._saved = 0
        self._planned: dict[tuple, list[Trial]] = {}
        self._images: dict[Path, np.ndarray] = {}
        self._rows_basis = None
        self._targets_of: dict[int, list[Frame]] = {}
        self.memory_bytes = MEMORY_BYTES
        self._rows = _RowsStore(self.memory_bytes)
        self.trials = 0
        self.extractions = 0
        self.helped = 0

    def _targets(self, c: int) -> list[Frame]:
        """The labeled frames holding no object of class ``c`` (computed once per class)."""
        if c not in self._targets_of:
            self._targets_of[c] = [t for t in self.labeled if c not in t.labels]
        return self._targets_of[c]

    def _name(self, path: Path) -> str:
        """How a key names the image at ``path`` (worked out once per path: a frame names
        its trials' images again each time it is planned): its resolved folder relative to
        ``root`` when it lies there, else its resolved absolute folder, and its name. A
        folder is resolved once (a scenario's thousands of images lie in a few)."""
        name = self._names.get(path)
        if name is None:
            parent = Path(path).parent
            base = self._folders.get(parent)
            if base is None:
                folder = parent.resolve()
                inside = self.root is not None and folder.is_relative_to(self.root)
                base = self._folders[parent] = (
                    folder.relative_to(self.root) if inside else folder).as_posix()
            name = self._names[path] = PurePosixPath(base, Path(path).name).as_posix()
        return name

    def _image(self, path: Path) -> np.ndarray:
        if path not in self._images:
            self._images[path] = read_image(path)
        return self._images[path]

    def _plan_trial(self, frame: Frame, detection: int, c: int, box: np.ndarray, target: Frame,
              rng: np.random.Generator) -> Trial:
        """A trial's draws and the key of its stitched image (no pixel work)."""
        x1, y1, x2, y2 = (int(v) for v in np.round(box))
        x1, y1 = max(x1, 0), max(y1, 0)
        x2, y2 = min(x2, frame.width - 1), min(y2, frame.height - 1)
        pasted = paste_box((target.height, target.width), (y2 - y1 + 1, x2 - x1 + 1), rng,
                           self.config.min_size, self.config.max_size)
        image = (self._name(frame.image_path), (x1, y1, x2, y2),
                 self._name(target.image_path), pasted.tolist())
        if self.config.proposals is not None:  # its own files: fewer RoIs than the exact path's
            image += (self.config.proposals,)
        return Trial(detection, c, target, (x1, y1, x2, y2), pasted, image_key(image), image)

    def _stitch(self, frame: Frame, trial: Trial) -> np.ndarray:
        """The stitched image of a trial: the source crop pasted at its drawn box."""
        x1, y1, x2, y2 = trial.source_box
        crop = self._image(frame.image_path)[y1:y2 + 1, x1:x2 + 1]
        return paste_at(self._image(trial.target.image_path), crop, trial.pasted)

    def _scoring_rows(self, detector: OnlineDetector, frame: Frame, trials: list[Trial]
                      ) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per stitched image of ``trials``: RoI boxes (P, 4), raw kernel rows against the
        detector's centres (P, M) and refinement features (P, r). From memory, else from
        the disk cache, else extracted, all missing images in one batch."""
        basis = detector.basis_
        if self._rows_basis is not basis:  # every copy and update of a seed shares its basis
            self._rows_basis, self._rows = basis, _RowsStore(self.memory_bytes)
        rows = {t.key: self._rows[t.key] for t in trials if t.key in self._rows}
        missing = [t for t in trials if t.key not in rows]
        found = self._features(frame, missing)
        if found:
            feats = np.concatenate([f for _, f in found.values()])
            K, R = basis.scoring_rows(feats, self.extractor.device, whiten=False)
            start = 0
            for key, (boxes, f) in found.items():
                stop = start + len(f)
                rows[key] = boxes, K[start:stop], R[start:stop]
                self._rows.put(key, rows[key])
                start = stop
        return {t.key: rows[t.key] for t in trials}

    def _features(self, frame: Frame, trials: list[Trial]
                  ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """RoI boxes and features of the stitched images of ``trials``: from the disk
        cache, else extracted (all missing images in one batch)."""
        missing = {t.key: t for t in trials}
        found = {key: self._load(key) for key in missing}
        todo = [t for key, t in missing.items() if found[key] is None]
        found = {key: v for key, v in found.items() if v is not None}
        self.extractions += len(todo)  # here, or by another process for it
        found.update(self._extract(frame, todo) if self.cache_dir is None
                     else self._extract_shared(frame, todo))
        return found

    def store(self, detector: OnlineDetector) -> RowsStore:
        """The disk store of kernel rows of ``detector``'s basis (``rows_on_disk``)."""
        basis = detector.basis_
        if self._store_basis is not basis:
            kind, n = self.config.rows, self.config.proposals
            path = self.cache_dir / (f"rows-{basis.fingerprint}-{kind}"
                                     + ("" if n is None else f"-p{n}"))
            others = sum(p.stat().st_size for p in self.cache_dir.glob("rows-*/slots")
                         if p.parent != path)
            capacity = int(self.bound * ROWS_SHARE) - others
            self._store_ = RowsStore(path, kind, n or self.extractor.num_proposals,
                                     basis.n_centers, basis.refine_dims(basis.centers.shape[1]),
                                     capacity)
            self._store_basis = basis
        return self._store_

    def _stored_rows(self, detector: OnlineDetector, frame: Frame, trials: list[Trial]
                     ) -> dict[str, tuple[dict[str, np.ndarray], tuple[int, int] | None]]:
        """Per stitched image of ``trials``: its arrays in the disk store (``boxes``,
        ``rows``, ``scale``, ``refine``) and their token (None: not in the store, kept
        here for this call); missing ones are read or extracted and written there."""
        store = self.store(detector)
        keys = list(dict.fromkeys(t.key for t in trials))
        # a process's first read of a slot checks its checksum: a pass over its pages
        out = {k: got for k, got in zip(keys, _each(store.get, keys), strict=True)
               if got is not None}
        if len(out) < len(keys):
            store.refresh()  # written by another process since?
            for t in trials:
                if t.key not in out and (got := store.get(t.key)) is not None:
                    out[t.key] = got
        missing = list({t.key: t for t in trials if t.key not in out}.values())
        found = self._features(frame, missing)
        if found:
            basis = detector.basis_
            feats = np.concatenate([f for _, f in found.values()])
            exact = self.config.rows == "float32"
            K, R = basis.scoring_rows(feats, self.extractor.device, whiten=not exact)
            start = 0
            for key, (boxes, f) in found.items():
                stop = start + len(f)
                if exact:
                    rows, scale, refine = K[start:stop], np.ones(stop - start, np.float32), \
                        R[start:stop]
                else:
                    rows, scale = quantise_rows(K[start:stop])
                    refine = R[start:stop].astype(np.float16)
                store.put(key, boxes, rows, scale, refine)
                got = store.get(key)
                out[key] = got if got is not None else (
                    {"boxes": boxes, "rows": rows, "scale": scale, "refine": refine}, None)
                start = stop
        return out

    def _extract(self, frame: Frame, trials: list[Trial]
                 ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """RoI boxes and features of the stitched images of ``trials``, extracted in one
        batch and saved to the disk cache (when there is one)."""
        if not trials:
            return {}
        results = self.extractor.extract([self._stitch(frame, t) for t in trials])
        return {t.key: self._save_extracted(t.key, r, self.config.proposals)
                for t, r in zip(trials, results, strict=True)}

    def _save_extracted(self, key: str, result, proposals: int | None
                        ) -> tuple[np.ndarray, np.ndarray]:
        """A stitched image's first ``proposals`` RoIs (None: all) and their float16
        features, from its extraction ``result``, saved to the disk cache."""
        return self._save(key, result.boxes[:proposals],
                          result.roi_features[:proposals].astype(np.float16))

    def _extract_shared(self, frame: Frame, trials: list[Trial]
                        ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """:meth:`_extract`, sharing the work with the other processes of this disk cache
        (a benchmark's SS baseline and SS positives-only episodes of one trial, run side
        by side, stitch mostly the same images): an image is claimed (:class:`Claim`)
        before it is extracted, half of those pending per round, and the rest posted as
        wanted for other processes' idle helpers (:mod:`~wsl_gym.scoring.civ_wanted`);
        those claimed elsewhere are loaded once written, waited for when nothing else is
        left, and extracted here when their claimer died first."""
        found: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        posted: set[str] = set()
        helping = civ_wanted.helping()
        if helping and trials:
            civ_wanted.start_helper(self)
        try:
            self._extract_rounds(frame, list(trials), found, posted if helping else None)
        finally:
            civ_wanted.withdraw(self.cache_dir, posted)
        return found

    def _extract_rounds(self, frame: Frame, pending: list[Trial],
                        found: dict[str, tuple[np.ndarray, np.ndarray]],
                        posted: set[str] | None) -> None:
        """The rounds of :meth:`_extract_shared` (``posted``: the keys posted as wanted so
        far, None when this process does not post)."""
        while pending:
            claimed, rest = [], []
            share = -(-len(pending) // 2)  # half a round: a process arriving at once takes the rest
            for t in pending:
                claim = Claim.take(self._claim_path(t.key)) if len(claimed) < share else None
                if claim is None:
                    rest.append(t)
                elif (cached := self._load(t.key)) is not None:  # written since we looked
                    claim.release(done=True)
                    found[t.key] = cached
                else:
                    claimed.append((t, claim))
            if claimed:
                if posted is not None:
                    posted |= civ_wanted.post(self.cache_dir, {
                        t.key: t.image for t in rest if t.key not in posted})
                try:
                    found.update(self._extract(frame, [t for t, _ in claimed]))
                finally:
                    for t, claim in claimed:
                        claim.release(done=t.key in found)
            elif rest:  # all of them are being extracted elsewhere: wait for the first
                t = rest.pop(0)
                claim = Claim.take(self._claim_path(t.key), wait=True)
                try:
                    cached = self._load(t.key)
                    found[t.key] = cached if cached is not None else self._extract(
                        frame, [t])[t.key]
                finally:
                    claim.release(done=t.key in found)
            pending = []
            for t in rest:
                if (cached := self._load(t.key)) is not None:
                    found[t.key] = cached
                else:
                    pending.append(t)

    def extract_wanted(self, want: Path) -> bool:
        """Extract and save the stitched image that ``want`` names, for the process that
        posted it (:mod:`~wsl_gym.scoring.civ_wanted`), unless it is claimed, written or
        gone; returns whether it was extracted here."""
        key = want.name.removesuffix(civ_wanted.WANT_SUFFIX)
        claim = Claim.take(self._claim_path(key))
        if claim is None:
            return False
        done = False
        try:
            if (self.cache_dir / f"{key}{CACHE_SUFFIX}").exists():
                done = True
                return False
            image = civ_wanted.read_want(want)
            if image is None:
                return False
            source, (x1, y1, x2, y2), target, pasted, *rois = image
            crop = read_image(self._path(source))[y1:y2 + 1, x1:x2 + 1]
            result = self.extractor.extract([paste_at(read_image(self._path(target)), crop,
                                                      pasted)])[0]
            self._save_extracted(key, result, rois[0] if rois else None)
            self.helped += 1
            done = True
            return True
        finally:
            claim.release(done=done)
            if done:
                want.unlink(missing_ok=True)

    def _path(self, name: str) -> Path:
        """The image a key's ``name`` (:meth:`_name`) names."""
        return Path(name) if self.root is None or PurePosixPath(name).is_absolute() \
            else self.root / name

    def _claim_path(self, key: str) -> Path:
        return self.cache_dir / f"{key}.claim"

    def _load(self, key: str) -> tuple[np.ndarray, np.ndarray] | None:
        if self.cache_dir is None:
            return None
        path = self.cache_dir / f"{key}{CACHE_SUFFIX}"
        found = _read_arrays(path, 2)
        if found is not None:
            try:
                os.utime(path)  # used: the last to go (prune_features)
            except FileNotFoundError:
                pass
        return found

    def _save(self, key: str, boxes: np.ndarray, feats: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        if self.cache_dir is not None:
            _write_arrays(self.cache_dir / f"{key}{CACHE_SUFFIX}", boxes, feats)
            self._saved += 1
            if self._saved % PRUNE_EVERY == 1:
                self.prune_features()
        return boxes, feats

    def prune_features(self) -> int:
        """Delete the least recently used stitched images' RoI files of the disk cache
        until they take at most what its rows stores leave of its bound (at least
        ``1 - ROWS_SHARE`` of it, :data:`ROWS_SHARE`); returns their bytes."""
        files, stores = [], 0
        for entry in os.scandir(self.cache_dir):
            if entry.name.startswith("rows-") and entry.is_dir():
                try:
                    stores += os.stat(os.path.join(entry.path, "slots")).st_size
                except FileNotFoundError:
                    pass
            elif entry.name.endswith(CACHE_SUFFIX):
                try:
                    st = entry.stat()
                except FileNotFoundError:
                    continue
                files.append((st.st_mtime, st.st_size, entry.path))
        total = sum(size for _, size, _ in files)
        limit = max(int(self.bound * (1 - ROWS_SHARE)), self.bound - stores)
        if total > limit:
            for _, size, path in sorted(files):
                if total <= 0.9 * limit:
                    break
                Path(path).unlink(missing_ok=True)
                total -= size
        return total

    def plan(self, frame_index: int, frame: Frame, detections: Detections
             ) -> tuple[np.ndarray, list[Trial]]:
        """The detections CIV checks (indices, best first) and their trials, drawn without
        touching pixels: each trial's ``key`` names the stitched image it needs."""
        cfg = self.config
        confident = np.flatnonzero(detections.scores >= cfg.threshold)
        checked = confident[np.argsort(-detections.scores[confident], kind="stable")]
        checked = checked[:cfg.max_detections]
        trials = []
        for k, d in enumerate(checked):
            c = int(detections.labels[d])
            box = detections.boxes[d]
            targets = self._targets(c)
            if not targets:
                continue
            rounded = tuple(int(v) for v in np.round(box))
            memo = (int(frame_index), str(frame.image_path), c, rounded)
            planned = self._planned.get(memo)
            if planned is None:  # the same draws whenever this detection comes again
                rng = np.random.default_rng((cfg.seed, int(frame_index), c, *rounded))
                planned = []
                for _ in range(cfg.trials):
                    target = targets[int(rng.integers(len(targets)))]
                    planned.append(self._plan_trial(frame, 0, c, box, target, rng))
                if len(self._planned) >= PLANNED_DETECTIONS:
                    self._planned.clear()
                self._planned[memo] = planned
            trials.extend(t if k == 0 else replace(t, detection=k) for t in planned)
        return checked, trials

    def _stored_top(self, detector: OnlineDetector, arrays: dict[str, np.ndarray],
                    label: int) -> tuple[int, float]:
        """The top RoI of one stored image for class ``label`` and its score
        (``self.config.rows``)."""
        if self.config.rows == "float32":
            return detector.kernel_top(arrays["rows"], label)
        s = quantised_scores(arrays["rows"], arrays["scale"], detector._beta32[:, label])
        top = int(np.argmax(s))
        return top, float(s[top])

    def successes(self, detector: OnlineDetector, trials: Sequence[Trial],
                  tops: Sequence[tuple[int, float]], boxes: Sequence[np.ndarray],
                  refine_features: Sequence[np.ndarray]) -> np.ndarray:
        """Per trial, ``(n,)`` bool: whether it succeeds, from its stitched image's top
        RoI for the trial's class (``tops``: index and score), that image's RoI ``boxes``
        and ``refine_features``: the top RoI scores above the threshold and its refined box
        overlaps the pasted one. The top RoIs above the threshold are refined in one batch
        (each as it would be alone)."""
        cfg = self.config
        out = np.zeros(len(trials), dtype=bool)
        above = [k for k, (_, score) in enumerate(tops) if score > cfg.threshold]
        if above:
            rows = [tops[k][0] for k in above]
            refined = detector.refine(
                np.stack([refine_features[k][r] for k, r in zip(above, rows, strict=True)]),
                np.stack([boxes[k][r] for k, r in zip(above, rows, strict=True)]),
                [trials[k].label for k in above], [trials[k].target.width for k in above],
                [trials[k].target.height for k in above])
            pasted = np.stack([trials[k].pasted for k in above])
            out[above] = paired_box_iou(refined, pasted) > cfg.iou
        return out

    def _judge(self, detector: OnlineDetector, trials: list[Trial],
               arrays: list[dict[str, np.ndarray]], top
               ) -> tuple[list[tuple[int, float]], np.ndarray]:
        """Each trial's top RoI (``top(arrays, label)``: index and score, over torch's
        threads) from its image's ``arrays`` (``boxes``, ``rows``, ``refine``), and
        whether it succeeds (:meth:`successes`)."""
        tops = _each(lambda pair: top(pair[1], pair[0].label),
                     zip(trials, arrays, strict=True))
        return tops, self.successes(detector, trials, tops, [a["boxes"] for a in arrays],
                                    [a["refine"] for a in arrays])

    def validate(self, detector: OnlineDetector, frame_index: int, frame: Frame,
                 detections: Detections) -> CIVResult:
        """CIV of ``frame`` (index ``frame_index`` of its split) and its ``detections``."""
        cfg = self.config
        checked, trials = self.plan(frame_index, frame, detections)
        self.trials += len(trials)
        tops: list[tuple[int, float]] = []
        ok = np.zeros(0, dtype=bool)
        if self.rows_on_disk and trials:
            for _ in range(3):  # again if another process overwrote a slot being scored
                rows = self._stored_rows(detector, frame, trials)
                arrays = [rows[t.key][0] for t in trials]
                tops, ok = self._judge(detector, trials, arrays, partial(
                    self._stored_top, detector))
                if all(tok is None or self._store_.valid(tok) for _, tok in rows.values()):
                    break
            else:
                raise RuntimeError(f"CIV rows store {self._store_.file}: slots overwritten "
                                   "while scored, three times")
        elif trials:
            rows = self._scoring_rows(detector, frame, trials)
            arrays = [dict(zip(("boxes", "rows", "refine"), rows[t.key], strict=True))
                      for t in trials]
            tops, ok = self._judge(detector, trials, arrays,
                                   lambda a, label: detector.kernel_top(a["rows"], label))
        scores: list[list[float]] = [[] for _ in checked]
        for t, success, (_, score) in zip(trials, ok, tops, strict=True):
            if success:
                scores[t.detection].append(score)
        successes = np.array([len(v) for v in scores], dtype=np.int64)
        consistency = np.array([np.mean(v) if v else 0.0 for v in scores])
        passed = successes >= cfg.min_successes
        return CIVResult(checked, successes, consistency, passed,
                         float(consistency.mean()) if len(checked) else 0.0,
                         bool(len(checked) and passed.all()))
