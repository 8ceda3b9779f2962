r"""Bounding-box refinement: per-class regularised least squares (RLS) on frozen RoI features.

The box regressor of the paper's on-line detector (R-CNN's ``rcnn_train_bbox_regressor``, as
used by the on-line detection code of Maiettini et al.). For each class ``c`` a linear map
from a RoI's feature ``x: (D,)`` to the R-CNN deltas ``t = (dx, dy, dw, dh)`` that move the
RoI onto its ground-truth box (:func:`wsl_gym.data.boxes.encode_deltas`), trained on the
RoIs whose IoU with their box is above ``min_iou`` (0.6), with ridge penalty
``lambda = 1000``, solved by Cholesky.

Maths, as implemented. Class ``c`` has ``n`` pairs ``(x_i, t_i)``. Targets are whitened per
dimension, ``u_i = (t_i - mu_t) / s`` with ``mu_t`` the mean and ``s`` the standard deviation
(``ddof = 0``) of each delta, floored at :data:`STD_FLOOR`. The model ``u = W^T x + b``,
``W: (D, 4)``, ``b: (4,)``, minimises

    sum_i ||u_i - W^T x_i - b||^2 + lambda ||W||_F^2        (the bias is not penalised).

Setting the gradient in ``b`` to zero gives ``b = mean(u) - W^T mu_x = -W^T mu_x`` (whitened
targets have mean 0); substituting, the problem is a ridge regression on centred features,

    (S_xx + lambda I) W = S_xt diag(1 / s),     s = max(sqrt(diag(S_tt) / n), STD_FLOOR),

with the centred scatter matrices ``S_xx = sum (x_i - mu_x)(x_i - mu_x)^T: (D, D)``,
``S_xt = sum (x_i - mu_x)(t_i - mu_t)^T: (D, 4)``, ``S_tt = sum (t_i - mu_t)(t_i - mu_t)^T``.
(This is the augmented system ``[X 1]^T [X 1] + diag(lambda, .., lambda, 0)`` with ``b``
eliminated; we centre rather than append a column.) Prediction un-whitens,
``t = (W^T x + b) * s + mu_t``, and :func:`~wsl_gym.data.boxes.decode_deltas` applies ``t``.
Since the penalty is shared by the four outputs, a diagonal whitening changes ``W`` but not
the predicted deltas (column ``j`` of ``W`` is the unwhitened one over ``s_j``); it is
kept because the reference code has it and it makes ``coef_`` unit-free. (R-CNN's
``rcnn_train_bbox_regressor`` instead decorrelates with ``cov(T)^{-1/2}``, which for the
same reason also leaves the predictions unchanged, and appends a bias column that it
penalises like the weights; here the bias is free.)

Incremental updates. ``W`` depends on the pairs only through the sufficient statistics
``(n, mu_x, mu_t, S_xx, S_xt, S_tt)``, kept per class. A new batch ``B`` (``m`` pairs, its
own means and centred scatters computed two-pass) merges into the accumulated set ``A``
(``n_a`` pairs) exactly (Chan, Golub and LeVeque's pairwise update), with
``delta_x = mu_x^B - mu_x^A``, ``delta_t = mu_t^B - mu_t^A``, ``n = n_a + m``:

    mu_x = mu_x^A + delta_x m / n                 mu_t = mu_t^A + delta_t m / n
    S_xx = S_xx^A + S_xx^B + (n_a m / n) delta_x delta_x^T
    S_xt = S_xt^A + S_xt^B + (n_a m / n) delta_x delta_t^T
    S_tt = S_tt^A + S_tt^B + (n_a m / n) delta_t delta_t^T

so the whitening (``mu_t``, ``s``), the centring (``mu_x``) and the normal equations after
:meth:`BoxRefiner.partial_fit` are those of :meth:`BoxRefiner.fit` on all the pairs at once,
to rounding (measured 1e-15 relative, over 7 batches): nothing is re-centred against stale means.
Centred scatters rather than raw sums ``sum x x^T`` avoid the cancellation of
``sum x x^T - n mu mu^T`` when the mean is large next to the spread.

Cost: ``m D^2`` flops to accumulate a batch (``X^T X``), ``D^3 / 3`` per touched class to
refactor; memory ``D^2`` floats per class (9.5 MB at D = 1,088). The ``(D, D)`` scatters are
never modified in place, so :meth:`BoxRefiner.copy` shares them and copies only the small
per-class arrays.
"""

from __future__ import annotations

import copy as _copy

import numba
import numpy as np
import torch
from numpy.typing import ArrayLike

from wsl_gym._threads import over_ranges
from wsl_gym.data.boxes import (
    as_boxes,
    box_xyxy_valid,
    clip_boxes,
    decode_row,
    encode_deltas,
    paired_box_iou,
)
from wsl_gym.detector.falkon import NotFittedError

__all__ = ["STD_FLOOR", "BoxRefiner", "NotFittedError"]

THREADED_BOXES = 4096
"""Boxes per thread at least in :meth:`BoxRefiner.apply` (fewer run in the calling thread)."""

STD_FLOOR = 1e-6
"""Smallest standard deviation a target dimension is divided by when whitening."""


def _check_features(features: ArrayLike) -> np.ndarray:
    """``features`` as a finite 2-D floating array, its dtype kept (float16 is upcast later)."""
    X = features.numpy() if hasattr(features, "numpy") else np.asarray(features)
    if X.ndim != 2:
        raise ValueError(f"features must be a 2-D array of shape (n, D) (found shape {X.shape})")
    if X.shape[1] == 0:
        raise ValueError(f"features has no columns (found shape {X.shape})")
    if X.dtype.kind != "f":
        X = X.astype(np.float64)
    if not np.isfinite(X).all():
        row = int(np.flatnonzero(~np.isfinite(X).all(axis=1))[0])
        raise ValueError(f"features contains NaN or infinity (first at row {row})")
    return X


def _check_boxes(boxes: ArrayLike, n: int, name: str) -> np.ndarray:
    b = as_boxes(boxes, name)
    if len(b) != n:
        raise ValueError(f"features and {name} must have the same number of rows "
                         f"(found {n} and {len(b)})")
    bad = ~box_xyxy_valid(b)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name} must be finite with x2 >= x1 and y2 >= y1 "
                         f"(found {b[i].tolist()} at row {i})")
    return b


def _check_labels(labels: ArrayLike, n: int, n_classes: int) -> np.ndarray:
    lab = np.asarray(labels)
    if lab.ndim != 1:
        raise ValueError(f"labels must be a 1-D array (found shape {lab.shape})")
    if len(lab) != n:
        raise ValueError(f"features and labels must have the same number of rows "
                         f"(found {n} and {len(lab)})")
    if lab.dtype.kind not in "iu":
        if lab.dtype.kind == "b" or not (lab.dtype.kind == "f" and np.isfinite(lab).all()
                                         and (lab == np.round(lab)).all()):
            raise ValueError(f"labels must be integers (found dtype {lab.dtype})")
    lab = lab.astype(np.int64)
    bad = (lab < 0) | (lab >= n_classes)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"labels must be in [0, {n_classes}) (found {lab[i]} at row {i})")
    return lab


class BoxRefiner:
    """Per-class ridge regression from RoI features to R-CNN box deltas (module docstring).

    ``fit(features: (n, D), boxes: (n, 4), gt_boxes: (n, 4), labels: (n,), n_classes)``
    learns one model per class from the pairs ``(boxes[i], gt_boxes[i])`` of class
    ``labels[i]`` whose IoU is strictly above ``min_iou``; the others are dropped, so the
    caller may pass every candidate pair. ``partial_fit`` adds pairs to the accumulated ones
    and re-solves the classes they touch, giving the model ``fit`` gives on all of them.
    ``predict(features: (n2, D), boxes: (n2, 4), labels: (n2,)) -> (n2, 4)`` float64 refined
    boxes. Boxes are float ``xyxy`` in the VOC inclusive-pixel convention; features may be
    float16, float32 or float64 (numpy or CPU torch); all arithmetic is float64.

    Parameters: ``penalty`` (lambda, > 0; 1000 as in the reference code: the scale of
    ``S_xx`` grows with the number of pairs, so its weight falls as pairs accumulate),
    ``min_iou`` (pairs with IoU <= ``min_iou`` are ignored), ``min_pairs`` (a class with
    fewer accepted pairs has no model and its boxes pass through ``predict`` unchanged).
    A class's solve uses the parameters current when its pairs last changed: after
    changing ``penalty`` or ``min_pairs``, call ``fit`` again.

    Learned state, ``C = n_classes``: ``n_classes_``, ``n_features_in_``,
    ``n_pairs_: (C,)`` accepted pairs per class, ``has_model_: (C,)`` bool
    (``n_pairs_ >= min_pairs``), ``coef_: (C, D, 4)`` and ``intercept_: (C, 4)`` (``W``
    and ``b``, whitened units; zero without a model), ``target_mean_``,
    ``target_std_: (C, 4)`` (the whitening; ``std`` floored), and the sufficient
    statistics ``feature_mean_: (C, D)``, ``feature_scatter_`` (list of ``C`` arrays
    ``(D, D)``, ``None`` for a class with no pairs), ``cross_scatter_: (C, D, 4)``,
    ``target_scatter_: (C, 4, 4)``.
    """

    def __init__(self, *, penalty: float = 1000.0, min_iou: float = 0.6,
                 min_pairs: int = 3) -> None:
        self.penalty = penalty
        self.min_iou = min_iou
        self.min_pairs = min_pairs

    def __repr__(self) -> str:
        return (f"BoxRefiner(penalty={self.penalty!r}, min_iou={self.min_iou!r}, "
                f"min_pairs={self.min_pairs!r})")

    def _check_params(self) -> None:
        if not self.penalty > 0:
            raise ValueError(f"penalty must be > 0 (found {self.penalty!r})")
        if not 0 <= self.min_iou < 1:
            raise ValueError(f"min_iou must be in [0, 1) (found {self.min_iou!r})")
        if not (isinstance(self.min_pairs, int | np.integer) and self.min_pairs >= 1):
            raise ValueError(f"min_pairs must be an integer >= 1 (found {self.min_pairs!r})")

    def _reset(self, n_classes: int, n_features: int) -> None:
        C, D = n_classes, n_features
        self.n_classes_ = C
        self.n_features_in_ = D
        self.n_pairs_ = np.zeros(C, dtype=np.int64)
        self.has_model_ = np.zeros(C, dtype=bool)
        self.feature_mean_ = np.zeros((C, D))
        self.target_mean_ = np.zeros((C, 4))
        self.feature_scatter_: list[np.ndarray | None] = [None] * C
        self.cross_scatter_ = np.zeros((C, D, 4))
        self.target_scatter_ = np.zeros((C, 4, 4))
        self.target_std_ = np.ones((C, 4))
        self.coef_ = np.zeros((C, D, 4))
        self.intercept_ = np.zeros((C, 4))
        self._coef32 = np.zeros((C, 4, D), dtype=np.float32)  # coef_ as (C, 4, D)
        self._intercept32 = np.zeros((C, 4), dtype=np.float32)

    def fit(self, features: ArrayLike, boxes: ArrayLike, gt_boxes: ArrayLike,
            labels: ArrayLike, n_classes: int) -> BoxRefiner:
        """Learn the per-class models from these pairs alone (see the class docstring)."""
        self._check_params()
        self._check_n_classes(n_classes)
        X, deltas, lab = self._pairs(features, boxes, gt_boxes, labels, int(n_classes))
        self._reset(int(n_classes), X.shape[1])
        return self._add(X, deltas, lab)

    def partial_fit(self, features: ArrayLike, boxes: ArrayLike, gt_boxes: ArrayLike,
                    labels: ArrayLike, n_classes: int | None = None) -> BoxRefiner:
        """Add pairs to those already seen and re-solve the classes they touch.

        ``n_classes`` is required on the first call (before any ``fit``) and, when given
        later, must match ``n_classes_``. Inputs are validated before anything changes.
        """
        self._check_params()
        fitted = hasattr(self, "coef_")
        if not fitted:
            if n_classes is None:
                raise ValueError("n_classes is required on the first call to partial_fit")
            self._check_n_classes(n_classes)
        elif n_classes is not None and n_classes != self.n_classes_:
            raise ValueError(f"n_classes does not match the fitted model "
                             f"(found {n_classes}, fitted with {self.n_classes_})")
        C = self.n_classes_ if fitted else int(n_classes)
        X, deltas, lab = self._pairs(features, boxes, gt_boxes, labels, C)
        if fitted:
            self._check_n_features(X)
        else:
            self._reset(C, X.shape[1])
        return self._add(X, deltas, lab)

    @staticmethod
    def _check_n_classes(n_classes: int) -> None:
        if not (isinstance(n_classes, int | np.integer) and n_classes >= 1):
            raise ValueError(f"n_classes must be an integer >= 1 (found {n_classes!r})")

    def _check_n_features(self, X: np.ndarray) -> None:
        if X.shape[1] != self.n_features_in_:
            raise ValueError(f"features has {X.shape[1]} columns, but BoxRefiner was fitted "
                             f"with {self.n_features_in_}")

    def _pairs(self, features: ArrayLike, boxes: ArrayLike, gt_boxes: ArrayLike,
               labels: ArrayLike, n_classes: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Validated inputs reduced to the accepted pairs: ``(X, deltas, labels)``."""
        X = _check_features(features)
        n = X.shape[0]
        b = _check_boxes(boxes, n, "boxes")
        g = _check_boxes(gt_boxes, n, "gt_boxes")
        lab = _check_labels(labels, n, n_classes)
        keep = paired_box_iou(b, g) > self.min_iou
        return X[keep], encode_deltas(b[keep], g[keep]), lab[keep]

    def _add(self, X: np.ndarray, deltas: np.ndarray, lab: np.ndarray) -> BoxRefiner:
        classes = np.unique(lab)
        for c in classes:
            idx = np.flatnonzero(lab == c)
            self._merge(int(c), X[idx].astype(np.float64), deltas[idx])
        self._solve(classes)
        return self

    def _merge(self, c: int, Xb: np.ndarray, Tb: np.ndarray) -> None:
        """Merge a batch of class ``c`` into its statistics (module docstring); new arrays."""
        m = len(Xb)
        mx, mt = Xb.mean(axis=0), Tb.mean(axis=0)
        Xc, Tc = Xb - mx, Tb - mt
        Sxx, Sxt, Stt = Xc.T @ Xc, Xc.T @ Tc, Tc.T @ Tc
        na = int(self.n_pairs_[c])
        if na > 0:
            n = na + m
            dx, dt = mx - self.feature_mean_[c], mt - self.target_mean_[c]
            f = na * m / n
            Sxx += self.feature_scatter_[c]
            Sxx += f * np.outer(dx, dx)
            Sxt += self.cross_scatter_[c] + f * np.outer(dx, dt)
            Stt += self.target_scatter_[c] + f * np.outer(dt, dt)
            mx = self.feature_mean_[c] + dx * (m / n)
            mt = self.target_mean_[c] + dt * (m / n)
        self.n_pairs_[c] = na + m
        self.feature_mean_[c], self.target_mean_[c] = mx, mt
        self.feature_scatter_[c] = Sxx
        self.cross_scatter_[c], self.target_scatter_[c] = Sxt, Stt

    def _solve(self, classes: np.ndarray) -> None:
        """``W = (S_xx + lambda I)^{-1} S_xt diag(1 / s)``, ``b = -W^T mu_x`` of these
        classes, their Cholesky factorisations in one batched call.

        torch (MKL) rather than scipy: next to numpy's OpenBLAS threads, scipy's own
        OpenBLAS ran this factorisation 5x to 20x slower on a shared 2-core machine.
        """
        n = self.n_pairs_[classes]
        std = np.maximum(np.sqrt(np.diagonal(self.target_scatter_[classes], axis1=1, axis2=2)
                                 / n[:, None]), STD_FLOOR)
        self.target_std_[classes] = std
        self.has_model_[classes] = n >= self.min_pairs
        idle = classes[n < self.min_pairs]
        self.coef_[idle], self.intercept_[idle] = 0.0, 0.0
        self._intercept32[idle], self._coef32[idle] = 0.0, 0.0
        solve = n >= self.min_pairs
        if not solve.any():
            return
        fit, std = classes[solve], std[solve]
        A = torch.from_numpy(np.stack([self.feature_scatter_[c] for c in fit]))
        A.diagonal(dim1=1, dim2=2).add_(float(self.penalty))
        U, info = torch.linalg.cholesky_ex(A, upper=True)  # LAPACK's layout: faster
        if bool((info != 0).any()):
            c = int(fit[int(torch.nonzero(info)[0, 0])])
            raise np.linalg.LinAlgError(f"S_xx + penalty I of class {c} is not positive "
                                        f"definite (penalty = {self.penalty:g})")
        rhs = torch.from_numpy(self.cross_scatter_[fit] / std[:, None, :])
        y = torch.linalg.solve_triangular(U.mT, rhs, upper=False)
        W = torch.linalg.solve_triangular(U, y, upper=True).numpy()
        self.coef_[fit] = W
        self.intercept_[fit] = -np.einsum("cd,cdk->ck", self.feature_mean_[fit], W)
        self._intercept32[fit] = self.intercept_[fit]
        self._coef32[fit] = W.transpose(0, 2, 1)

    def predict(self, features: ArrayLike, boxes: ArrayLike, labels: ArrayLike, *,
                width: int | None = None, height: int | None = None) -> np.ndarray:
        """Refined boxes ``(n, 4)`` float64: each box moved by its class's model.

        Boxes of a class without a model come back unchanged. With ``width`` and
        ``height`` (both or neither) every output box is clipped to the image,
        :func:`~wsl_gym.data.boxes.clip_boxes`.
        """
        if not hasattr(self, "coef_"):
            raise NotFittedError("This BoxRefiner instance is not fitted yet; call "
                                 "fit(features, boxes, gt_boxes, labels, n_classes) first")
        if (width is None) != (height is None):
            raise ValueError(f"width and height must be given together "
                             f"(found width={width!r}, height={height!r})")
        X = _check_features(features)
        self._check_n_features(X)
        b = _check_boxes(boxes, X.shape[0], "boxes")
        lab = _check_labels(labels, X.shape[0], self.n_classes_)
        out = self.apply(X, b, lab)
        return out if width is None else clip_boxes(out, width, height)

    def apply(self, X: np.ndarray, boxes: np.ndarray, labels: np.ndarray,
              rows: np.ndarray | None = None) -> np.ndarray:
        """:meth:`predict` without input checks, for callers whose arrays are already
        valid (the detector's own): box ``j`` of ``boxes: (n, 4)`` float64 and class
        ``labels[j]`` is moved by the features ``X[rows[j]]`` (``rows`` defaults to
        ``0..n-1``; many boxes may share a row). ``X: (m, D)`` float32 is multiplied in
        float32 (the deltas move by ~1e-7 relative), float64 in float64. Each box costs its
        own class's ``D x 4`` product only (one compiled loop), whatever else shares its
        batch."""
        if X.dtype == np.float32:
            W, b = self._coef32, self._intercept32
        else:
            W, b = np.ascontiguousarray(self.coef_.transpose(0, 2, 1)), self.intercept_
            X = X.astype(np.float64, copy=False)
        rows = np.asarray(np.arange(len(boxes)) if rows is None else rows, dtype=np.int64)
        labels = np.asarray(labels, dtype=np.int64)
        b = b.astype(np.float64)
        parts = over_ranges(lambda lo, hi: _refined_boxes(
            X, rows[lo:hi], labels[lo:hi], boxes[lo:hi], W, b, self.target_std_,
            self.target_mean_, self.has_model_), len(boxes), THREADED_BOXES)
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def __setstate__(self, state: dict) -> None:
        vars(self).update(state)
        if "coef_" in state and "_coef32" not in state:  # pickled by an older version
            self.__dict__.pop("_stacked32", None)
            self._coef32 = self.coef_.transpose(0, 2, 1).astype(np.float32)
            self._intercept32 = self.intercept_.astype(np.float32)

    def copy(self) -> BoxRefiner:
        """An independent copy: small arrays copied, the ``(D, D)`` scatters shared.

        Sharing is safe because no method modifies a scatter matrix in place: a later
        ``partial_fit`` on either object replaces the list entries of the classes it touches.
        """
        new = _copy.copy(self)
        for key, value in vars(self).items():
            if isinstance(value, np.ndarray):
                setattr(new, key, value.copy())
            elif isinstance(value, list):
                setattr(new, key, list(value))
        return new


@numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def _refined_boxes(X: np.ndarray, rows: np.ndarray, labels: np.ndarray, boxes: np.ndarray,
                   W: np.ndarray, b: np.ndarray, std: np.ndarray, mean: np.ndarray,
                   has_model: np.ndarray) -> np.ndarray:  # pragma: no cover
    """Box ``j`` moved by its class's deltas ``(W[c] @ X[rows[j]] + b[c]) * std[c] +
    mean[c]`` (``c = labels[j]``, ``W: (C, 4, D)``), unchanged without a model. Each
    product is summed in the same order whatever the batch."""
    out = boxes.copy()
    zero = np.zeros(1, dtype=X.dtype)[0]  # the sums run in X's precision
    for j in range(len(rows)):
        c = labels[j]
        if not has_model[c]:
            continue
        x, w = X[rows[j]], W[c]
        u0 = u1 = u2 = u3 = zero
        for q in range(len(x)):  # one pass over the row, four sums
            u0 += x[q] * w[0, q]
            u1 += x[q] * w[1, q]
            u2 += x[q] * w[2, q]
            u3 += x[q] * w[3, q]
        decode_row(boxes[j], (u0 + b[c, 0]) * std[c, 0] + mean[c, 0],
                   (u1 + b[c, 1]) * std[c, 1] + mean[c, 1],
                   (u2 + b[c, 2]) * std[c, 2] + mean[c, 2],
                   (u3 + b[c, 3]) * std[c, 3] + mean[c, 3], out[j])
    return out
