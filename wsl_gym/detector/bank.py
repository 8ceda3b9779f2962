"""What the on-line detector fixes at seed time, and a split's features seen through it.

:class:`FeatureBasis` is everything the seed fit freezes: the feature normalisation
``x <- (x - mu) * 20 / mean ||x - mu||``, the Nyström centres with FALKON's whitening
``T``, and the projection the box refiner works in. Because it never changes
afterwards, the whitened kernel rows ``Phi = k(x, centres) T^{-1}`` of a cached RoI are
fixed for the detector's whole life (every copy, every update), so :class:`FrameBank`
computes them once per frame (or maps them from its disk cache) and keeps them: scoring a
frame is then one ``(P, M) x (M, k)`` product with the detector's ``beta = T alpha``, and
training on it adds ``Phi^T Phi`` to the Gram matrix with no solve.

:class:`FrameExamples` is what one annotated frame teaches the detector (classifier
positives and background candidates, box-refinement pairs), made by
:meth:`FrameBank.ground_truth` (a query: the oracle's boxes) or :meth:`FrameBank.pseudo`
(the detector's own confident detections).
"""

from __future__ import annotations

import functools
import hashlib
from contextlib import ExitStack
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from wsl_gym._device import checked_device
from wsl_gym._io import atomic_npy, file_lock
from wsl_gym.data.boxes import as_boxes, box_iou
from wsl_gym.data.scenario import Frame, frame_annotations
from wsl_gym.detector.falkon import GaussianKernel, whiten
from wsl_gym.detector.rows import quantise_rows, quantised_matmul, rows_matmul
from wsl_gym.metrics.voc import StackedBoxes, stack_records

__all__ = ["BANK_ROWS", "Detections", "FeatureBasis", "FrameBank", "FrameExamples",
           "ground_truth_examples"]

BANK_ROWS = ("float32", "int16")
"""How a :class:`FrameBank` keeps its kernel rows."""

NORM_TARGET = 20.0
"""Mean norm of the centred seed features after normalisation (the reference code's 20)."""


@dataclass(frozen=True)
class Detections:
    """One frame's detections, best first: boxes (n, 4) float64 xyxy (VOC inclusive
    pixels), scores (n,), labels (n,) int64, rois (n,) the proposal each one came from."""

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    rois: np.ndarray

    def __len__(self) -> int:
        return len(self.scores)

    def as_dict(self) -> dict[str, np.ndarray]:
        """The format of :func:`wsl_gym.metrics.evaluate_detections`."""
        return {"boxes": self.boxes, "scores": self.scores, "labels": self.labels}


class FeatureBasis:
    """Normalisation, Nyström centres, whitening and refinement projection of a seed.

    ``mean: (D,)``, ``scale`` (so that normalised seed features have mean norm 20),
    ``centers: (M, D)`` normalised float32, ``T: (M, M)`` float64 torch, upper triangular
    with ``T^T T = K_MM + eps M I`` (:func:`wsl_gym.detector.falkon.precondition`),
    ``projection: (D, r)`` or ``None`` (the
    refiner then sees the normalised features themselves). Kernel rows are computed in
    float32 (relative error ~1e-7, :class:`~wsl_gym.detector.falkon.GaussianKernel`).
    """

    def __init__(self, mean: np.ndarray, scale: float, centers: np.ndarray, sigma: float,
                 T: torch.Tensor, projection: np.ndarray | None) -> None:
        self.mean = mean.astype(np.float32)
        self.scale = float(scale)
        self.centers = centers.astype(np.float32)
        self.kernel = GaussianKernel(sigma, dtype="float32")
        self.T = T
        self.projection = None if projection is None else projection.astype(np.float32)

    @property
    def n_centers(self) -> int:
        return len(self.centers)

    @functools.cached_property
    def fingerprint(self) -> str:
        """16 hex digits naming what the rows of :meth:`scoring_rows` depend on (the
        normalisation, centres, kernel width and projection): a disk cache of such rows
        keyed by it serves every copy of this basis, and no other."""
        h = hashlib.sha256()
        for a in (self.mean, np.float64(self.scale), self.centers,
                  np.float64(self.kernel.sigma), self.projection):
            h.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:16]

    def normalise(self, X: np.ndarray) -> np.ndarray:
        """``(X - mean) * scale`` as float32 (a new array: one pass, no temporary)."""
        out = np.subtract(X, self.mean, dtype=np.float32)
        out *= np.float32(self.scale)
        return out

    def phi(self, X: np.ndarray, device: torch.device | str = "cpu") -> np.ndarray:
        """Whitened kernel rows ``k(normalise(X), centers) T^{-1}: (n, M)`` float32 of raw
        features ``X: (n, D)`` (:meth:`phi_normalised`)."""
        return self.phi_normalised(self.normalise(X), device)

    def phi_normalised(self, Xn: np.ndarray, device: torch.device | str = "cpu") -> np.ndarray:
        """Whitened kernel rows ``Phi = k(Xn, centers) T^{-1}: (n, M)`` float32 of
        normalised ``Xn``: the kernel block in float32, the triangular solve in float64.

        Everything the detector trains on and the banks score is a ``Phi`` row (scores are
        ``Phi beta``, the Gram matrix is ``Phi^T Phi``): its rows have norm <= 1, so their
        float32 rounding moves a score by ~1e-6, where the same rounding of the raw kernel
        rows, multiplied by ``alpha = T^{-1} beta`` (entries up to ~20), moved it by
        ~2e-4 (measured on the large-shift val split). ``device``: where the kernel blocks
        and the solve run (e.g. ``"cuda"``); the rows come back as numpy."""
        return self._kernel_rows(Xn, device, self.T.to(device))

    def refine_dims(self, n_features: int) -> int:
        """Columns of :meth:`refine_features` for ``n_features``-dim raw features."""
        return n_features if self.projection is None else self.projection.shape[1]

    def refine_features(self, X: np.ndarray) -> np.ndarray:
        """What the box refiner regresses from: normalised (and projected) ``X``, float32."""
        return self._project(self.normalise(X))

    def kernel_normalised(self, Xn: np.ndarray, device: torch.device | str = "cpu"
                          ) -> np.ndarray:
        """Raw kernel rows ``K = k(Xn, centers): (n, M)`` float32 of normalised ``Xn``: the
        rows :meth:`phi_normalised` whitens, without the triangular solve. ``K alpha``
        (in float64) is the score ``Phi beta`` with the same kernel values, a little more
        precisely (no float32 rounding of ``Phi``)."""
        return self._kernel_rows(Xn, device, None)

    def _kernel_rows(self, Xn: np.ndarray, device: torch.device | str,
                     T: torch.Tensor | None) -> np.ndarray:
        """``k(Xn, centers)`` as float32 numpy, a block at a time, whitened by ``T``
        unless it is None (the raw rows: float32 values, so the cast is exact)."""
        out = np.empty((len(Xn), self.n_centers), dtype=np.float32)
        for start, block in self.kernel.blocks(Xn, self.centers, device):
            out[start:start + len(block)] = (block if T is None else whiten(block, T)
                                             ).cpu().numpy()
        return out

    def scoring_rows(self, X: np.ndarray, device: torch.device | str = "cpu",
                     whiten: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """``(phi(X), refine_features(X))``, normalising ``X`` once; with ``whiten``
        False the raw kernel rows (:meth:`kernel_normalised`) instead of ``phi(X)``."""
        Xn = self.normalise(X)
        K = self.phi_normalised(Xn, device) if whiten else self.kernel_normalised(Xn, device)
        return K, self._project(Xn)

    def _project(self, Xn: np.ndarray) -> np.ndarray:
        return Xn if self.projection is None else Xn @ self.projection


@dataclass(frozen=True)
class FrameExamples:
    """What one frame teaches the detector.

    ``positives: (p, D)`` raw features of its labelled boxes, ``positive_labels: (p,)``.
    The frame's proposals ``roi_boxes: (P, 4)`` and ``roi_features: (P, D)`` (a view of the
    feature cache), of which ``negative_rois`` are background candidates (IoU below the
    detector's ``negative_iou`` with every box of the frame) and ``refine_rois`` are
    box-refinement pairs (IoU above ``refine_min_iou`` with a box), each to be moved onto
    ``refine_targets: (r, 4)`` of class ``refine_labels``. ``basis``, ``positive_kernel``
    and ``roi_kernel: (P, M)`` are set when the examples come from a :class:`FrameBank`,
    so the detector need not recompute kernel rows it already has.
    """

    positives: np.ndarray
    positive_labels: np.ndarray
    roi_boxes: np.ndarray
    roi_features: np.ndarray
    negative_rois: np.ndarray
    refine_rois: np.ndarray
    refine_targets: np.ndarray
    refine_labels: np.ndarray
    basis: FeatureBasis | None = None
    positive_kernel: np.ndarray | None = None
    roi_kernel: np.ndarray | None = None

    def positive_rows(self, basis: FeatureBasis) -> np.ndarray:
        """Kernel rows of ``positives`` against ``basis``'s centres."""
        if self.positive_kernel is not None and self.basis is basis:
            return self.positive_kernel
        return basis.phi(self.positives)

    def negative_rows(self, basis: FeatureBasis, rois: np.ndarray | None = None) -> np.ndarray:
        """Kernel rows of the background candidates (or of ``rois`` among them)."""
        rois = self.negative_rois if rois is None else rois
        if self.roi_kernel is not None and self.basis is basis:
            return self.roi_kernel[rois]
        return basis.phi(self.roi_features[rois])


def frame_examples(roi_boxes: np.ndarray, roi_features: np.ndarray, boxes: np.ndarray,
                   labels: np.ndarray, positives: np.ndarray, ignore: np.ndarray,
                   negative_iou: float, refine_min_iou: float) -> FrameExamples:
    """Examples of a frame whose labelled boxes are ``boxes: (m, 4)`` of ``labels``.

    ``positives: (m', D)`` are the features of the boxes not in ``ignore`` (difficult);
    every box, ignored or not, keeps its RoIs out of the negatives; only the others are
    refinement targets.
    """
    boxes = as_boxes(boxes, "boxes")
    labels = np.asarray(labels, dtype=np.int64)
    iou = box_iou(roi_boxes, boxes) if len(boxes) else np.zeros((len(roi_boxes), 0))
    kept = ~np.asarray(ignore, dtype=bool)
    iou_kept = iou[:, kept]
    best = iou_kept.argmax(1) if kept.any() else np.zeros(len(roi_boxes), dtype=np.int64)
    refine = np.flatnonzero(iou_kept.max(1, initial=0.0) > refine_min_iou)
    return FrameExamples(
        positives=positives,
        positive_labels=labels[kept],
        roi_boxes=roi_boxes,
        roi_features=roi_features,
        negative_rois=np.flatnonzero(iou.max(1, initial=0.0) < negative_iou),
        refine_rois=refine,
        refine_targets=boxes[kept][best[refine]],
        refine_labels=labels[kept][best[refine]],
    )


def ground_truth_examples(features, frames, negative_iou: float = 0.3,
                          refine_min_iou: float = 0.6) -> list[FrameExamples]:
    """Examples of every frame of a split with its ground truth (e.g. the seed's frames)."""
    if len(features) != len(frames):
        raise ValueError(f"features cover {len(features)} frames but {len(frames)} frames "
                         f"were given")
    out = []
    for i, frame in enumerate(frames):
        roi_boxes, _, X = features.proposals(i)
        gt = _checked_gt(features, i, frame)
        out.append(frame_examples(roi_boxes, X, frame.boxes, frame.labels,
                                  gt[~frame.difficult], frame.difficult, negative_iou,
                                  refine_min_iou))
    return out


def _checked_gt(features, i: int, frame: Frame) -> np.ndarray:
    gt = features.gt(i)
    if len(gt) != len(frame.boxes):
        raise ValueError(f"frame {frame.frame_id!r}: the feature cache holds {len(gt)} "
                         f"ground-truth boxes but the annotation has {len(frame.boxes)}; "
                         f"run `wsl-gym prepare` again")
    return gt


class FrameBank:
    """One split's cached features with their kernel rows against a :class:`FeatureBasis`.

    ``features`` is a :class:`~wsl_gym.features.cache.SplitFeatures`; ``frames`` the
    split's frames (image sizes for clipping, ground truth for :meth:`ground_truth`).
    Kernel rows ``(P_i, M)`` and refinement features ``(P_i, r)`` are computed per frame on
    first use and kept (``precompute()`` does all frames at once); memory ``P (M + r)``
    float32 per frame. With ``cache`` (a path prefix), ``precompute()`` writes them to
    ``<cache>.kernel.npy`` and ``<cache>.refine.npy`` once (temp file + rename, under a
    lock) and every bank made later with the same prefix memory-maps them: processes
    share one copy in the page cache and nothing is recomputed. ``device`` (e.g.
    ``"cuda"``): where kernel rows are computed and where :meth:`scores_block` multiplies
    them (the split's rows are copied there on first use); ``"cpu"`` keeps everything in
    (shared) host memory. ``rows``: how the kernel rows are kept, ``"float32"`` (the
    default) or ``"int16"`` (each row quantised with a scale of its own,
    :func:`~wsl_gym.detector.rows.quantise_rows`, and multiplied as it is:
    :func:`~wsl_gym.detector.rows.quantised_matmul`): half the rows' bytes, in memory and
    in ``<cache>.kernel-int16.npy`` beside ``<cache>.scale-int16.npy`` (the refinement
    features stay float32: float16 ones, converted at each prediction, cost a third of the
    query-only env's speed).
    """

    def __init__(self, features, frames: tuple[Frame, ...] | list[Frame], basis: FeatureBasis,
                 negative_iou: float = 0.3, refine_min_iou: float = 0.6,
                 cache: str | Path | None = None, device: torch.device | str = "cpu",
                 rows: str = "float32") -> None:
        if rows not in BANK_ROWS:
            raise ValueError(f"FrameBank rows must be one of {BANK_ROWS} (found {rows!r})")
        if len(features) != len(frames):
            raise ValueError(f"features cover {len(features)} frames but {len(frames)} frames "
                             f"were given")
        self.features = features
        self.frames = tuple(frames)
        self.basis = basis
        self.negative_iou = negative_iou
        self.refine_min_iou = refine_min_iou
        self.cache = None if cache is None else Path(cache)
        self.rows = rows
        self.device = checked_device(device)
        self._device_kernel: torch.Tensor | None = None
        self._ground_truth: dict[int, FrameExamples] = {}
        self._gt_kernel: np.ndarray | None = None
        n, p = features.boxes.shape[:2]
        self.counts = np.asarray(features.num_proposals, dtype=np.int64)
        self.sizes = np.array([[f.width, f.height] for f in self.frames],
                              dtype=np.float64).reshape(n, 2)
        cached = self._open_cache() if self.cache is not None else None
        self._ready = np.full(n, cached is not None)
        self._kernel, self._refine, self._scale = cached or self._arrays(
            [np.zeros(shape, dtype) for shape, dtype in self._layout()])

    def __len__(self) -> int:
        return len(self.frames)

    @functools.cached_property
    def annotations(self) -> StackedBoxes:
        """The frames' ground truth as the metrics take it (validated once)."""
        return stack_records(frame_annotations(self.frames), "annotations", "difficult")

    def _layout(self) -> list[tuple[tuple[int, ...], type]]:
        """Shapes and dtypes of the kernel rows, the refinement features and, for int16
        rows, the rows' scales."""
        n, p = self.features.boxes.shape[:2]
        layout = [((n, p, self.basis.n_centers), np.dtype(self.rows)),
                  ((n, p, self.basis.refine_dims(self.features.roi_features.shape[2])),
                   np.dtype(np.float32))]
        return layout + ([((n, p), np.dtype(np.float32))] if self.rows == "int16" else [])

    @staticmethod
    def _arrays(arrays: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(kernel rows, refinement features, scales or None) of :meth:`_layout`'s arrays."""
        return arrays[0], arrays[1], arrays[2] if len(arrays) == 3 else None

    def _cache_paths(self) -> tuple[Path, ...]:
        """The files of :meth:`_layout`'s arrays; the first (kernel rows) marks the cache."""
        parts = (["kernel", "refine"] if self.rows == "float32"  # the same refine file
                 else ["kernel-int16", "refine", "scale-int16"])
        return tuple(self.cache.with_name(f"{self.cache.name}.{part}.npy") for part in parts)

    def _open_cache(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
        """The cached arrays, memory-mapped copy-on-write, checked against this split;
        None when they are not there (never written, or pruned: a map opened before its
        file was deleted stays valid)."""
        # copy-on-write maps (never written): shared page cache, and torch takes them
        # without its warning about read-only arrays; plain ndarray views index faster
        try:
            arrays = tuple(np.load(path, mmap_mode="c").view(np.ndarray)
                           for path in self._cache_paths())
        except FileNotFoundError:
            return None
        found = [(a.shape, a.dtype) for a in arrays]
        if found != self._layout():
            raise ValueError(f"kernel-row cache {self.cache} holds arrays (shape, dtype) "
                             f"{found}, expected {self._layout()}; delete it to rebuild")
        return self._arrays(list(arrays))

    def _check_index(self, i: int) -> int:
        if not (isinstance(i, int | np.integer) and 0 <= i < len(self)):
            raise IndexError(f"frame index {i!r} is out of range for a split of "
                             f"{len(self)} frames")
        return int(i)

    def _fill(self, indices: np.ndarray, kernel: np.ndarray | None = None,
              refine: np.ndarray | None = None, scale: np.ndarray | None = None) -> None:
        indices = np.asarray(indices, dtype=np.int64)
        todo = indices[~self._ready[indices]]
        if not len(todo):
            return
        kernel = self._kernel if kernel is None else kernel
        refine = self._refine if refine is None else refine
        scale = self._scale if scale is None else scale
        counts = self.counts[todo]
        X = np.concatenate([self.features.proposals(i)[2] for i in todo])
        K, R = self.basis.scoring_rows(X, self.device)
        if self.rows == "int16":
            K, S = quantise_rows(K)
        offsets = np.concatenate([[0], np.cumsum(counts)])
        for i, lo, hi in zip(todo, offsets[:-1], offsets[1:], strict=True):
            kernel[i, :hi - lo] = K[lo:hi]
            refine[i, :hi - lo] = R[lo:hi]
            if scale is not None:
                scale[i, :hi - lo] = S[lo:hi]
            self._ready[i] = True

    def precompute(self, batch: int = 32) -> FrameBank:
        """Compute the kernel rows of every frame now (or map them from ``cache``);
        returns ``self``."""
        if self._ready.all():
            return self
        if self.cache is None:
            self._fill_all(batch, self._kernel, self._refine, self._scale)
            return self
        with file_lock(self.cache.with_name(self.cache.name + ".lock")):  # pruning waits
            cached = self._open_cache()
            if cached is None:  # never written, pruned, or a file of it gone
                self._write_cache(batch)
                cached = self._open_cache()
            self._kernel, self._refine, self._scale = cached
        self._ready[:] = True
        return self

    def _write_cache(self, batch: int) -> None:
        done = self._ready.copy()
        try:
            with ExitStack() as stack:  # the kernel file, which marks the cache, renamed last
                files = [stack.enter_context(atomic_npy(path, shape, dtype)) for path,
                         (shape, dtype) in zip(self._cache_paths(), self._layout(), strict=True)]
                mine = [a for a in (self._kernel, self._refine, self._scale) if a is not None]
                for file, array in zip(files, mine, strict=True):
                    file[done] = array[done]
                self._fill_all(batch, *self._arrays(files))
        except BaseException:
            self._ready[:] = done  # the rows filled went to the discarded files only
            raise

    def _fill_all(self, batch: int, kernel: np.ndarray, refine: np.ndarray,
                  scale: np.ndarray | None) -> None:
        """Fill every frame not ready yet into ``kernel``, ``refine`` and ``scale``, ``batch``
        at a time."""
        for start in range(0, len(self), batch):
            self._fill(np.arange(start, min(start + batch, len(self))), kernel, refine, scale)

    def kernel_block(self, frames: np.ndarray) -> np.ndarray:
        """Kernel rows ``(F, P, M)`` float32 of ``frames`` (a view when they are consecutive
        and the rows float32; int16 rows are scaled into a new array)."""
        K = self._block(self._kernel, frames)
        if self._scale is None:
            return K
        return K.astype(np.float32) * self._block(self._scale, frames)[..., None]

    def scores_block(self, frames: np.ndarray, beta: np.ndarray) -> np.ndarray:
        """Class scores ``(F, P, k)`` float32 of ``frames``: their kernel rows times
        ``beta: (M, k)`` float32, on the bank's device."""
        if self.device.type != "cpu":
            return self._device_scores(frames, beta)
        K = self._block(self._kernel, frames)
        flat = K.reshape(-1, K.shape[2])
        if self._scale is None:
            return rows_matmul(flat, beta).reshape(*K.shape[:2], -1)
        scale = self._block(self._scale, frames).reshape(-1)
        return quantised_matmul(flat, scale, beta).reshape(*K.shape[:2], -1)

    def frame_scores(self, i: int, beta: np.ndarray) -> np.ndarray:
        """Class scores ``(P_i, k)`` float32 of frame ``i``'s proposals: its kernel rows
        times ``beta: (M, k)`` float32 (the bits of :meth:`scores_block`'s)."""
        i = self._check_index(i)
        self._fill(np.array([i]))
        n = int(self.counts[i])
        if self._scale is None:
            return rows_matmul(self._kernel[i, :n], beta)
        return quantised_matmul(self._kernel[i, :n], self._scale[i, :n], beta)

    def _device_scores(self, frames: np.ndarray, beta: np.ndarray) -> np.ndarray:
        """:meth:`scores_block` on ``device``, where the split's rows are copied once (a
        view of the host arrays on the CPU)."""
        if self._device_kernel is None:
            self.precompute()
            self._device_kernel = torch.from_numpy(
                self.kernel_block(np.arange(len(self)))).to(self.device)
        index = torch.as_tensor(frames, device=self.device)
        return (self._device_kernel[index] @ torch.from_numpy(beta).to(self.device)
                ).cpu().numpy()

    def refine_block(self, frames: np.ndarray) -> np.ndarray:
        """Refinement features ``(F, P, r)`` of ``frames`` (a view when consecutive)."""
        return self._block(self._refine, frames)

    def _block(self, array: np.ndarray, frames: np.ndarray) -> np.ndarray:
        self._fill(frames)
        if len(frames) and (np.diff(frames) == 1).all():
            return array[frames[0]:frames[-1] + 1]
        return array[frames]

    def kernel(self, i: int) -> np.ndarray:
        """Kernel rows ``(P_i, M)`` float32 of frame ``i``'s proposals (int16 rows scaled)."""
        i = self._check_index(i)
        self._fill(np.array([i]))
        n = int(self.counts[i])
        if self._scale is None:
            return self._kernel[i, :n]
        return np.multiply(self._kernel[i, :n], self._scale[i, :n, None], dtype=np.float32)

    def refine_features(self, i: int) -> np.ndarray:
        """Refinement features ``(P_i, r)`` float32 of frame ``i``'s proposals."""
        i = self._check_index(i)
        self._fill(np.array([i]))
        return self._refine[i, :int(self.counts[i])]

    def proposals(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``i``'s proposal boxes ``(P_i, 4)`` and raw features ``(P_i, D)``."""
        boxes, _, X = self.features.proposals(self._check_index(i))
        return boxes, X

    def ground_truth(self, i: int) -> FrameExamples:
        """Examples of frame ``i`` with its ground truth (a query): positives are the
        cached features of its non-difficult boxes. Made once per frame and kept (a frame
        is queried in many episodes); the kernel rows of all the split's boxes are made
        together on the first call."""
        i = self._check_index(i)
        if i not in self._ground_truth:
            if self._gt_kernel is None:  # every box of the split in one batch, once
                self._gt_kernel = self.basis.phi(self.features.gt_features, self.device)
            frame = self.frames[i]
            keep = ~frame.difficult
            positives = _checked_gt(self.features, i, frame)[keep]
            lo, hi = self.features.gt_offsets[i:i + 2]
            self._ground_truth[i] = self._examples(i, frame.boxes, frame.labels, positives,
                                                   frame.difficult,
                                                   self._gt_kernel[lo:hi][keep])
        return self._ground_truth[i]

    def pseudo(self, i: int, detections: Detections, threshold: float = 0.5) -> FrameExamples:
        """Examples of frame ``i`` labelled with its detections scoring ``>= threshold``:
        each positive is the feature of the proposal its detection came from."""
        i = self._check_index(i)
        sel = np.flatnonzero(detections.scores >= threshold)
        rois = detections.rois[sel]
        _, X = self.proposals(i)
        K = self.kernel(i)
        return self._examples(i, detections.boxes[sel], detections.labels[sel], X[rois],
                              np.zeros(len(sel), dtype=bool), positive_kernel=K[rois],
                              roi_kernel=K)

    def _examples(self, i: int, boxes: np.ndarray, labels: np.ndarray, positives: np.ndarray,
                  ignore: np.ndarray, positive_kernel: np.ndarray,
                  roi_kernel: np.ndarray | None = None) -> FrameExamples:
        """Frame ``i``'s examples; ``roi_kernel``: its :meth:`kernel` rows, when the caller
        already has them."""
        roi_boxes, X = self.proposals(i)
        ex = frame_examples(roi_boxes, X, boxes, labels, positives, ignore,
                            self.negative_iou, self.refine_min_iou)
        return replace(ex, basis=self.basis, positive_kernel=positive_kernel,
                       roi_kernel=self.kernel(i) if roi_kernel is None else roi_kernel)
