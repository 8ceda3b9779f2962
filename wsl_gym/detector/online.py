r"""The paper's on-line detector over cached RoI features: fit a seed, add frames, retrain.

Classifiers. One-vs-all FALKON for the ``k`` classes, solved together: all classes share
the Nyström centres, the preconditioner and the whitened Gram matrix
``G = Phi^T Phi`` (``Phi = k(X, C) T^{-1}``, :mod:`wsl_gym.detector.falkon`), and differ
only in their targets: a positive of class ``c`` has target +1 for ``c`` and -1 for every
other class (so a class's positives are negatives of the others), a background RoI -1 for
all. The system is solved exactly: FALKON's whitening ``T`` (so the
accumulated ``G`` is well conditioned, :mod:`wsl_gym.detector.falkon`), then one Cholesky
of ``G / n + lambda I`` shared by the ``k`` classes and ``alpha = T^{-1} beta``, the
solution FALKON's conjugate gradient converges to. At M = 1,000 that factorisation
(~0.3 GFLOP) is cheaper than CG, and exact: 20 CG iterations (the paper's) left the
small-shift oracle at 0.38 test mAP, below its own seed, where 50 reached 0.64.

Seed fit (:meth:`OnlineDetector.fit`). Features are normalised ``x <- (x - mu) * 20 /
mean ||x - mu||`` with ``mu`` and the norm of the seed's positives and the negatives
Minibootstrap looks at. ``M`` centres are drawn uniformly: at most ``M / 2`` from the
positives, the rest from those negatives. Minibootstrap (the paper's constants) runs on the
shared system: a negative is easy when its score is below -0.9 for *every* class and hard
when it is above -0.7 for *some* class (the one-vs-all rule of the paper applied to all
classes at once, since they share their training rows). With the centres fixed, dropping
and adding negatives updates ``G`` and ``Phi^T Y`` by those rows only.

Incremental rule (:meth:`OnlineDetector.add`, :meth:`OnlineDetector.retrain`). Positives of
an added frame are always added. Its background candidates (``mode="all"``) go through one
Minibootstrap step against the model of the last retrain: those scoring above ``hard``
(-0.7) for some class are added, the others are dropped; negatives already in the training
set are never revisited. ``retrain`` adds the rows queued since the last one to ``G`` and
``Phi^T Y`` in one product and solves the accumulated system.
Guarantee (tested): after any sequence of ``add`` and ``retrain``, the classifier is the
exact Nyström solution on :meth:`training_set` with the same centres (a dense solve from
scratch, and FALKON run to convergence), to the float32 precision of the kernel rows, and
it does not depend on the order in which frames were added between two retrains.

Box refinement. :class:`~wsl_gym.detector.refine.BoxRefiner` per class (RoIs with IoU >
0.6, R-CNN deltas, whitened targets, lambda = 1000, Cholesky), on the normalised features
projected on their top ``refine_dims`` principal directions of the seed data (the full
1,088 dims make each class's factorisation ~0.4 GFLOP, too slow to redo at every
retrain); its incremental updates are exact.

Prediction. Class scores of every proposal, the ``candidates`` best (proposal, class)
pairs refined by their class's regressor and clipped, per-class NMS 0.3, at most 100
detections, no score threshold.
"""

from __future__ import annotations

import copy as _copy
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from wsl_gym._threads import over_ranges
from wsl_gym.data.boxes import clip_boxes, nms_per_image
from wsl_gym.detector.bank import Detections, FeatureBasis, FrameBank, FrameExamples
from wsl_gym.detector.falkon import (
    DEFAULT_JITTER,
    GaussianKernel,
    NotFittedError,
    _precondition,
)
from wsl_gym.detector.minibootstrap import MinibootstrapConfig
from wsl_gym.detector.refine import BoxRefiner
from wsl_gym.detector.rows import rows_matmul
from wsl_gym.metrics.voc import DetectionMetrics, StackedBoxes, evaluate_stacked

__all__ = ["DETECTION_THRESHOLD", "MODEL_VERSION", "DetectorConfig", "OnlineDetector",
           "predict_stacked_together"]

MODEL_VERSION = 3
"""Bumped whenever a change to this module changes the fitted model, so caches of pickled
seed detectors (:mod:`wsl_gym.envs.assets`) are rebuilt."""


@dataclass(frozen=True)
class DetectorConfig:
    """Hyper-parameters of :class:`OnlineDetector` (module docstring for their roles).

    ``sigma``, ``penalty``, ``n_centers``: FALKON (Gaussian width on the normalised
    features, lambda, M); ``positive_center_share``: most centres
    drawn from positives; ``minibootstrap``: its batch size, iterations and thresholds;
    ``negative_iou``: a RoI below this IoU with every box is background; ``refine_*``: the
    box refiner (``refine_dims=None`` regresses from all feature dims); ``candidates``,
    ``nms_iou``, ``max_detections``: prediction; ``seed``: centres and Minibootstrap order.
    """

    sigma: float = 30.0
    penalty: float = 1e-5
    n_centers: int = 1000
    positive_center_share: float = 0.5
    minibootstrap: MinibootstrapConfig = field(default_factory=MinibootstrapConfig)
    negative_iou: float = 0.3
    refine_min_iou: float = 0.6
    refine_penalty: float = 1000.0
    refine_dims: int | None = 256
    candidates: int = 300
    nms_iou: float = 0.3
    max_detections: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.sigma > 0 and self.penalty > 0):
            raise ValueError(f"sigma and penalty must be > 0 (found {self.sigma}, "
                             f"{self.penalty})")
        for name in ("n_centers", "candidates", "max_detections"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1 (found {getattr(self, name)})")
        if not 0 <= self.positive_center_share <= 1:
            raise ValueError(f"positive_center_share must be in [0, 1] "
                             f"(found {self.positive_center_share})")


DETECTION_THRESHOLD = 0.0
"""Score at which a detection counts as confident (pseudo-labels, CIV, AL candidates).

The paper uses 0.5, which assumes the classifiers fit their +-1 targets closely. Here the
seed's own training positives score around 0.5-0.7 and new views of an object far lower
(the features are EfficientNet-Lite0's, not Mask R-CNN's), so at 0.5 the seed has a
detection on 1% of the large-shift stream frames and cross-image validation passes on
almost none of them. 0 is the +-1 least-squares classifier's own decision boundary; there
the seed's large-shift detections are still all correct (270 of 270 on every third stream
frame) while it misses 84% of the objects, and 12% of the stream frames pass CIV: the
paper's regime. Measured per threshold in the README (``wsl-gym seed``)."""

PCA_ROWS = 10_000
"""Seed rows (sampled) whose principal directions the refiner's projection keeps."""


def _sample_negatives(examples: Sequence[FrameExamples], n: int,
                      rng: np.random.Generator) -> np.ndarray:
    """``n`` background candidates drawn without replacement over all frames, in the drawn
    order (Minibootstrap's batches), as float32; only those rows are read."""
    counts = np.array([len(e.negative_rois) for e in examples])
    offsets = np.concatenate([[0], np.cumsum(counts)])
    order = rng.permutation(int(offsets[-1]))[:n]
    frame = np.searchsorted(offsets, order, side="right") - 1
    out = np.empty((len(order), examples[0].roi_features.shape[1]), dtype=np.float32)
    for f in np.unique(frame):
        pick = np.flatnonzero(frame == f)
        e = examples[f]
        out[pick] = e.roi_features[e.negative_rois[order[pick] - offsets[f]]]
    return out


def _targets(labels: np.ndarray, n_negatives: int, n_classes: int) -> np.ndarray:
    """One-vs-all targets: +1 at the label, -1 elsewhere; background rows all -1."""
    Y = -np.ones((len(labels) + n_negatives, n_classes))
    Y[np.arange(len(labels)), labels] = 1.0
    return Y


class OnlineDetector:
    """FALKON one-vs-all classifiers + RLS box refinement, updated frame by frame.

    ``fit(examples)`` learns the seed model from annotated frames (a sequence of
    :class:`~wsl_gym.detector.bank.FrameExamples`) and fixes its
    :class:`~wsl_gym.detector.bank.FeatureBasis`; ``bank(features, frames)`` wraps a split's
    cached features for it; ``add(examples, mode)`` + ``retrain()`` update it;
    ``predict(bank, i)`` detects; ``evaluate(bank)`` is the VOC07 mAP; ``copy()`` is a cheap
    independent snapshot. Learned state: ``basis_``, ``alpha_: (M, k)``, ``refiner_``,
    ``n_rows_`` (training rows), ``n_negatives_``, ``n_positives_``.
    """

    def __init__(self, n_classes: int, config: DetectorConfig | None = None) -> None:
        if not (isinstance(n_classes, int | np.integer) and n_classes >= 1):
            raise ValueError(f"n_classes must be an integer >= 1 (found {n_classes!r})")
        self.n_classes = int(n_classes)
        self.config = config or DetectorConfig()

    # --- seed -------------------------------------------------------------------------

    def fit(self, examples: Sequence[FrameExamples]) -> OnlineDetector:
        """Learn the seed model from these frames (positives + Minibootstrap negatives)."""
        cfg = self.config
        if not examples:
            raise ValueError("fit needs at least one frame of examples")
        P = np.concatenate([e.positives for e in examples]).astype(np.float32)
        labels = np.concatenate([e.positive_labels for e in examples]).astype(np.int64)
        if len(P) == 0:
            raise ValueError("the seed frames hold no positive (non-difficult) box")
        if labels.min() < 0 or labels.max() >= self.n_classes:
            raise ValueError(f"labels must be in [0, {self.n_classes}) (found "
                             f"{labels.min()}..{labels.max()})")
        rng = np.random.default_rng(cfg.seed)
        mb = cfg.minibootstrap
        N = _sample_negatives(examples, mb.batch_size * mb.iterations, rng)
        batches = [np.arange(s, min(s + mb.batch_size, len(N)))
                   for s in range(0, max(len(N), 1), mb.batch_size)]

        both = np.concatenate([P, N])
        mean = both.mean(0)
        centred = both - mean
        scale = 20.0 / np.sqrt(np.einsum("ij,ij->i", centred, centred)).mean()
        Pn, Nn = centred[: len(P)] * np.float32(scale), centred[len(P):] * np.float32(scale)
        n_pos = min(len(Pn), int(cfg.n_centers * cfg.positive_center_share))
        n_neg = min(len(Nn), cfg.n_centers - n_pos)
        centers = np.concatenate([Pn[np.sort(rng.choice(len(Pn), n_pos, replace=False))],
                                  Nn[np.sort(rng.choice(len(Nn), n_neg, replace=False))]])
        K_MM = GaussianKernel(cfg.sigma).tensor(centers, centers)
        T, _, _ = _precondition(K_MM, cfg.penalty, DEFAULT_JITTER)
        projection = None
        if cfg.refine_dims is not None and cfg.refine_dims < P.shape[1]:
            Z = centred[rng.choice(len(centred), min(len(centred), PCA_ROWS), replace=False)]
            Z = torch.from_numpy(Z.astype(np.float64))
            Z -= Z.mean(0)
            _, vecs = torch.linalg.eigh(Z.T @ Z)
            projection = vecs[:, -cfg.refine_dims:].flip(1).numpy()
        self.basis_ = FeatureBasis(mean, scale, centers, cfg.sigma, T, projection)

        M = len(centers)
        self._gram = torch.zeros(M, M, dtype=torch.float64)
        self._rhs = torch.zeros(M, self.n_classes, dtype=torch.float64)
        self.n_rows_ = 0
        K_pos = self.basis_.phi_normalised(Pn)
        self._accumulate(K_pos, _targets(labels, 0, self.n_classes))
        K_neg = self.basis_.phi_normalised(Nn)
        kept = batches[0]
        self._accumulate(K_neg[kept], _targets(labels[:0], len(kept), self.n_classes))
        self._solve()
        for batch in batches[1:]:
            is_easy = self._max_score(K_neg[kept]) < mb.easy
            easy, kept = kept[is_easy], kept[~is_easy]
            hard = batch[self._max_score(K_neg[batch]) > mb.hard]
            self._accumulate(K_neg[easy], _targets(labels[:0], len(easy), self.n_classes),
                             sign=-1.0)
            self._accumulate(K_neg[hard], _targets(labels[:0], len(hard), self.n_classes))
            kept = np.concatenate([kept, hard])
            self._solve()
        self._train_X = [Pn, Nn[kept]]
        self._train_labels = [labels, np.full(len(kept), -1)]
        self.n_positives_, self.n_negatives_ = len(Pn), len(kept)

        self.refiner_ = BoxRefiner(penalty=cfg.refine_penalty, min_iou=cfg.refine_min_iou)
        self._pending_pairs: list[tuple] = []
        self._pending_rows: list[tuple[np.ndarray, np.ndarray]] = []
        for e in examples:
            self._queue_pairs(e)
        if not self._pending_pairs:
            D = P.shape[1]
            self._pending_pairs.append((np.zeros((0, D), np.float32), np.zeros((0, 4)),
                                        np.zeros((0, 4)), np.zeros(0, dtype=np.int64)))
        self._flush_pairs()
        return self

    def _accumulate(self, Phi: np.ndarray, Y: np.ndarray, sign: float = 1.0) -> None:
        """Add (``sign=-1``: remove) rows with whitened kernel rows ``Phi``
        (:meth:`~wsl_gym.detector.bank.FeatureBasis.phi`) and targets ``Y``."""
        if len(Phi) == 0:
            return
        phi = torch.from_numpy(Phi).to(torch.float64)
        # new tensors, never in place: copies of this detector share the old ones
        self._gram = torch.addmm(self._gram, phi.T, phi, alpha=sign)
        self._rhs = torch.addmm(self._rhs, phi.T, torch.from_numpy(Y), alpha=sign)
        self.n_rows_ += int(sign) * len(Phi)

    def _solve(self) -> None:
        """The exact solution of FALKON's Nyström problem on the accumulated system: one
        Cholesky of the whitened ``G / n + lambda I`` shared by all classes, then
        ``alpha = T^{-1} beta`` (module docstring)."""
        n, lam = self.n_rows_, self.config.penalty
        H = self._gram / n  # the factorisation reads only one triangle
        H.diagonal().add_(lam)
        # the upper factor of a row-major matrix, and solves with it and its transpose
        # view: LAPACK's own layout, 2x (factor) and 10x (solves) faster than the lower one
        U, info = torch.linalg.cholesky_ex(H, upper=True)
        if int(info) != 0:
            raise np.linalg.LinAlgError(f"G / n + penalty I is not positive definite "
                                        f"(penalty = {lam:g}, {n} rows)")
        beta = torch.linalg.solve_triangular(U, torch.linalg.solve_triangular(
            U.mT, self._rhs / n, upper=False), upper=True)
        alpha = torch.linalg.solve_triangular(self.basis_.T, beta, upper=True)
        self.alpha_ = alpha.numpy()
        # scores are Phi beta (FeatureBasis.phi); C order: numpy's matmul takes its slow,
        # non-BLAS loop on a transposed operand
        self._beta32 = np.ascontiguousarray(beta.numpy(), dtype=np.float32)
        self._set_alpha32()

    def _set_alpha32(self) -> None:
        """``alpha_``'s columns in float32 (``(k, M)``, C order) and, per class, a bound on
        ``|K alpha32 - K alpha|`` in float32 arithmetic for kernel rows ``K`` in [0, 1]:
        the rounding of ``alpha`` plus ``gamma_M`` times its 1-norm (every summation order
        of an M-term float32 dot product, FMA or not, is within that), with float64's own
        ``gamma_M`` on top (:meth:`kernel_top`)."""
        alpha = self.alpha_.T
        self._alpha32 = np.ascontiguousarray(alpha, dtype=np.float32)
        m = alpha.shape[1]
        gamma32 = m * 2.0**-24 / (1 - m * 2.0**-24)
        gamma64 = m * 2.0**-53 / (1 - m * 2.0**-53)
        self._alpha32_bound = (np.abs(alpha - self._alpha32).sum(1)
                               + (gamma32 + gamma64) * np.abs(alpha).sum(1) * 1.01)

    def __setstate__(self, state: dict) -> None:
        vars(self).update(state)
        if "alpha_" in state and "_beta32" not in state:  # pickled before scores were Phi beta
            beta = self.basis_.T @ torch.from_numpy(self.alpha_)
            self._beta32 = np.ascontiguousarray(beta.numpy(), dtype=np.float32)
        if "alpha_" in state and "_alpha32" not in state:  # pickled before kernel_top
            self._set_alpha32()

    def _max_score(self, K: np.ndarray) -> np.ndarray:
        return (rows_matmul(K, self._beta32).max(1, initial=-np.inf) if len(K)
                else np.zeros(0))

    # --- updates ----------------------------------------------------------------------

    def _check_fitted(self) -> None:
        if not hasattr(self, "alpha_"):
            raise NotFittedError("This OnlineDetector is not fitted yet; call fit(examples)")

    def add(self, examples: FrameExamples,
            mode: Literal["all", "positives"] = "all") -> OnlineDetector:
        """Add one frame's examples (module docstring: the incremental rule); call
        :meth:`retrain` to update the model. ``mode="positives"`` ignores its negatives.
        ``last_added_negatives_``: the frame's RoIs (indices) that entered as negatives."""
        self._check_fitted()
        if mode not in ("all", "positives"):
            raise ValueError(f"mode must be 'all' or 'positives' (found {mode!r})")
        labels = np.asarray(examples.positive_labels, dtype=np.int64)
        if len(labels) and (labels.min() < 0 or labels.max() >= self.n_classes):
            raise ValueError(f"positive labels must be in [0, {self.n_classes})")
        b = self.basis_
        K_pos = examples.positive_rows(b) if len(labels) else np.zeros((0, b.n_centers))
        rows_K, rows_X = [K_pos], [b.normalise(examples.positives)]
        n_neg = 0
        self.last_added_negatives_ = np.zeros(0, dtype=np.int64)
        if mode == "all" and len(examples.negative_rois):
            K_neg = examples.negative_rows(b)
            hard = np.flatnonzero(self._max_score(K_neg) > self.config.minibootstrap.hard)
            rows_K.append(K_neg[hard])
            rows_X.append(b.normalise(examples.roi_features[examples.negative_rois[hard]]))
            n_neg = len(hard)
            self.last_added_negatives_ = examples.negative_rois[hard]
        if len(labels) + n_neg:
            self._pending_rows.append((np.concatenate(rows_K),
                                       _targets(labels, n_neg, self.n_classes)))
            self._train_X = [*self._train_X, np.concatenate(rows_X)]
            self._train_labels = [*self._train_labels, labels, np.full(n_neg, -1)]
            self.n_positives_ += len(labels)
            self.n_negatives_ += n_neg
        self._queue_pairs(examples)
        return self

    def _queue_pairs(self, e: FrameExamples) -> None:
        if len(e.refine_labels):
            self._pending_pairs.append((e.roi_features[e.refine_rois],
                                        e.roi_boxes[e.refine_rois], e.refine_targets,
                                        e.refine_labels))

    def _flush_pairs(self) -> None:
        if self._pending_pairs:
            X, B, G, L = (np.concatenate(parts) for parts in zip(*self._pending_pairs,
                                                                strict=True))
            self.refiner_.partial_fit(self.basis_.refine_features(X), B, G, L,
                                      self.n_classes)
            self._pending_pairs = []

    def retrain(self) -> OnlineDetector:
        """Solve the classifiers and refiners for everything added so far."""
        self._check_fitted()
        if self._pending_rows:
            K, Y = (np.concatenate(parts) for parts in zip(*self._pending_rows, strict=True))
            self._accumulate(K, Y)
            self._pending_rows = []
            self._solve()
        self._flush_pairs()
        return self

    def training_set(self) -> tuple[np.ndarray, np.ndarray]:
        """``(X: (n, D) normalised features, Y: (n, k) targets)`` the classifier solves."""
        self._check_fitted()
        X = np.concatenate(self._train_X)
        labels = np.concatenate(self._train_labels)
        Y = -np.ones((len(labels), self.n_classes))
        pos = labels >= 0
        Y[np.flatnonzero(pos), labels[pos]] = 1.0
        return X, Y

    def copy(self) -> OnlineDetector:
        """An independent snapshot (the basis and the stored rows are shared, read-only)."""
        self._check_fitted()
        new = _copy.copy(self)
        new._train_X, new._train_labels = list(self._train_X), list(self._train_labels)
        new._pending_pairs = list(self._pending_pairs)
        new._pending_rows = list(self._pending_rows)
        new.refiner_ = self.refiner_.copy()
        return new

    # --- prediction -------------------------------------------------------------------

    def bank(self, features, frames, cache: str | Path | None = None,
             device: str = "cpu", rows: str = "float32") -> FrameBank:
        """A :class:`FrameBank` of a split's cached features for this detector's basis
        (``cache``: where its kernel rows are kept on disk; ``device``: where they are
        computed and multiplied; ``rows``: float32 or int16; see :class:`FrameBank`)."""
        self._check_fitted()
        return FrameBank(features, frames, self.basis_, self.config.negative_iou,
                         self.config.refine_min_iou, cache, device, rows)

    def scores(self, bank: FrameBank, i: int) -> np.ndarray:
        """Class scores ``(P_i, k)`` float32 of frame ``i``'s proposals."""
        self._check_bank(bank)
        return bank.frame_scores(i, self._beta32)

    def score_rows(self, phi: np.ndarray) -> np.ndarray:
        """Class scores ``(n, k)`` float32 from whitened kernel rows ``phi: (n, M)``
        (:meth:`~wsl_gym.detector.bank.FeatureBasis.phi`) against ``basis_``."""
        self._check_fitted()
        return rows_matmul(np.asarray(phi, dtype=np.float32), self._beta32)

    def kernel_scores(self, K: np.ndarray, label: int) -> np.ndarray:
        """Scores ``(n,)`` float64 of class ``label`` from raw kernel rows ``K: (n, M)``
        (:meth:`~wsl_gym.detector.bank.FeatureBasis.kernel_normalised`): ``K alpha``, the
        whitened rows' ``Phi beta`` without their triangular solve (CIV's stitched images
        are each scored once, for one class)."""
        self._check_fitted()
        return np.asarray(K, dtype=np.float64) @ self.alpha_[:, label]

    def kernel_top(self, K: np.ndarray, label: int) -> tuple[int, float]:
        """The row of raw kernel rows ``K: (n >= 1, M)`` float32 that scores highest for
        class ``label`` and its score: ``argmax`` and ``max`` of :meth:`kernel_scores`
        (float64; the first row of a tie), at the cost of a float32 product. The float32
        scores are within a proven bound of the float64 ones (``K`` in [0, 1], a Gaussian
        kernel's values), so only the rows within twice that bound of the float32 top can
        be the float64 top; those few are scored again in float64."""
        self._check_fitted()
        s = np.asarray(K) @ self._alpha32[label]
        near = np.flatnonzero(s >= s.max() - 2 * self._alpha32_bound[label])
        exact = np.asarray(K[near], dtype=np.float64) @ self.alpha_[:, label]
        k = int(np.argmax(exact))
        return int(near[k]), float(exact[k])

    def refine(self, refine_features: np.ndarray, boxes: np.ndarray, label, width,
               height) -> np.ndarray:
        """Boxes ``(n, 4)`` moved by class ``label``'s regressor and clipped to the image
        ``width`` x ``height``; ``refine_features`` are ``basis_.refine_features(X)`` of
        their raw features. ``label``, ``width`` and ``height`` are one value for every box
        or ``(n,)`` arrays, one per box (each box is moved as it would be alone)."""
        self._check_fitted()
        refined = self.refiner_.predict(refine_features, boxes,
                                        np.broadcast_to(np.asarray(label), (len(boxes),)))
        return clip_boxes(refined, width, height)

    def _check_bank(self, bank: FrameBank) -> None:
        self._check_fitted()
        if bank.basis is not self.basis_:
            raise ValueError("this FrameBank was made for another seed model; make it with "
                             "detector.bank(features, frames)")

    def predict(self, bank: FrameBank, i: int, max_detections: int | None = None
                ) -> Detections:
        """Detections of frame ``i`` (module docstring: refinement, NMS, at most
        ``max_detections``, by default the config's 100)."""
        i = bank._check_index(i)
        return self.predict_many(bank, np.array([i]), max_detections)[0]

    def predict_many(self, bank: FrameBank, frames: Sequence[int] | np.ndarray,
                     max_detections: int | None = None) -> list[Detections]:
        """:meth:`predict` of several frames of ``bank``: their proposals scored in one
        product, their candidates refined and NMS-ed in one call each."""
        flat, offsets = self._predict_flat(bank, frames, max_detections)
        return [Detections(flat.boxes[lo:hi], flat.scores[lo:hi], flat.labels[lo:hi],
                           flat.rois[lo:hi]) for lo, hi in zip(offsets[:-1], offsets[1:],
                                                               strict=True)]

    def predict_all(self, bank: FrameBank) -> list[Detections]:
        """:meth:`predict` of every frame of ``bank``, scored in one product over the
        whole split."""
        return self.predict_many(bank, np.arange(len(bank)))

    def predict_stacked(self, bank: FrameBank) -> StackedBoxes:
        """:meth:`predict_all` as the metrics take it: every frame's detections
        concatenated in frame order (:class:`~wsl_gym.metrics.voc.StackedBoxes`)."""
        return predict_stacked_together([self], bank)[0]

    def _predict_flat(self, bank: FrameBank, frames: Sequence[int] | np.ndarray,
                      max_detections: int | None = None) -> tuple[Detections, np.ndarray]:
        """The detections of ``frames`` concatenated, and where each frame's start
        (``offsets: (F + 1,)``)."""
        frames = np.asarray(frames, dtype=np.int64).reshape(-1)
        return _detect_together([self], bank, frames, max_detections)[0]

    def _detect_frames(self, bank: FrameBank, frames: np.ndarray, S: np.ndarray,
                       max_detections: int | None = None) -> tuple[Detections, np.ndarray]:
        """Detections of ``frames`` from their proposals' class scores ``S: (F, P, k)``
        (rows past a frame's proposal count are ignored): the ``candidates`` best
        (proposal, class) pairs of each frame, refined by their class's regressor,
        clipped, per-class NMS, at most ``max_detections``; concatenated, with each
        frame's first row in ``offsets: (F + 1,)``."""
        cfg = self.config
        limit = cfg.max_detections if max_detections is None else max_detections
        F, P, k = S.shape
        counts = bank.counts[frames] * k
        flat = S.reshape(F, P * k)
        if (counts < P * k).any():
            flat = flat.copy()
            flat[np.arange(P * k)[None, :] >= counts[:, None]] = -np.inf
        n = min(cfg.candidates, P * k)
        top = (np.argpartition(-flat, n - 1, axis=1)[:, :n] if n < P * k
               else np.broadcast_to(np.arange(P * k), (F, n)))
        scores = np.take_along_axis(flat, top, axis=1).astype(np.float64)
        rois, labels = np.divmod(top, k)
        R = bank.refine_block(frames)
        B = bank.features.boxes[frames[:, None], rois].reshape(F * n, 4).astype(np.float64)
        refined = self.refiner_.apply(R.reshape(F * P, -1), B, labels.reshape(-1),
                                      (rois + P * np.arange(F)[:, None]).reshape(-1))
        refined = refined.reshape(F, n, 4)
        upper = bank.sizes[frames] - 1
        refined = np.clip(refined, 0.0, np.concatenate([upper, upper], 1)[:, None, :])
        valid = np.minimum(counts, n)
        keep, n_kept = nms_per_image(refined, scores, labels, valid, cfg.nms_iou, limit)
        frame, position = np.nonzero(np.arange(keep.shape[1])[None, :] < n_kept[:, None])
        kept = keep[frame, position]
        return (Detections(refined[frame, kept], scores[frame, kept], labels[frame, kept],
                           rois[frame, kept]),
                np.concatenate([[0], np.cumsum(n_kept)]))

    def evaluate(self, bank: FrameBank, use_07_metric: bool = True) -> DetectionMetrics:
        """VOC mAP at IoU 0.5 of this detector on every frame of ``bank``."""
        return evaluate_stacked(self.predict_stacked(bank), bank.annotations,
                                use_07_metric=use_07_metric)


def predict_stacked_together(detectors: Sequence[OnlineDetector], bank: FrameBank
                             ) -> list[StackedBoxes]:
    """:meth:`OnlineDetector.predict_stacked` of several detectors of one seed on one bank,
    their kernel-row products done as one (the rows are read once for all; each column
    block has the same bits as its own product), the rest detector by detector."""
    found = _detect_together(detectors, bank, np.arange(len(bank)))
    return [StackedBoxes.from_arrays(flat.boxes, flat.labels, flat.scores, np.diff(offsets))
            for flat, offsets in found]


THREADED_FRAMES = 16
"""Frames per thread at least when detecting many (fewer run in the calling thread)."""


def _detect_together(detectors: Sequence[OnlineDetector], bank: FrameBank,
                     frames: np.ndarray, max_detections: int | None = None
                     ) -> list[tuple[Detections, np.ndarray]]:
    """Per detector (all of one seed), the detections of ``frames`` concatenated and where
    each frame's start (``offsets: (F + 1,)``). The frames are split in contiguous ranges
    over torch's threads (:func:`~wsl_gym._threads.over_ranges`); in each, the kernel rows
    are multiplied once by all detectors' coefficients side by side, then each detector's
    candidates are refined and NMS-ed (every frame's result the same bits whatever range
    it fell in)."""
    for d in detectors:
        d._check_bank(bank)
    if not detectors:
        return []
    k = detectors[0].n_classes
    beta = np.concatenate([d._beta32 for d in detectors], axis=1)

    def detect_range(lo: int, hi: int) -> list[tuple[Detections, np.ndarray]]:
        S = bank.scores_block(frames[lo:hi], beta)
        return [d._detect_frames(bank, frames[lo:hi], S[:, :, j * k:(j + 1) * k],
                                 max_detections) for j, d in enumerate(detectors)]

    parts = over_ranges(detect_range, len(frames), THREADED_FRAMES)
    if len(parts) == 1:
        return parts[0]
    out = []
    for j in range(len(detectors)):
        found = [part[j] for part in parts]
        flat = Detections(*(np.concatenate([getattr(f, name) for f, _ in found])
                            for name in ("boxes", "scores", "labels", "rois")))
        counts = np.concatenate([np.diff(offsets) for _, offsets in found])
        out.append((flat, np.concatenate([[0], np.cumsum(counts)])))
    return out
