r"""FALKON: Nyström kernel ridge regression solved by preconditioned conjugate gradient.

The learner of the paper's on-line detector (Rudi, Carratino, Rosasco, "FALKON: An Optimal
Large Scale Kernel Method", NeurIPS 2017, Alg. 1; the conventions of the `falkon` library's
``FalkonPreconditioner`` and ``FalkonConjugateGradient``), written with torch on the CPU in
float64. Public inputs and outputs are numpy arrays.

Maths, as implemented. ``X: (n, d)``, targets ``Y: (n, k)``, Gaussian kernel
``k(x, x') = exp(-||x - x'||^2 / (2 sigma^2))``, ``M`` Nyström centres ``C: (M, d)`` drawn
uniformly without replacement from the rows of ``X``, ``K_nM = k(X, C)``,
``K_MM = k(C, C)``, penalty ``lambda``. The model is ``f(x) = k(x, C) alpha`` with
``alpha: (M, k)`` minimising

    (1/n) ||K_nM alpha - Y||^2 + lambda alpha^T (K_MM + eps M I) alpha,

that is, solving ``H alpha = K_nM^T Y / n`` with ``H = K_nM^T K_nM / n + lambda (K_MM + eps M I)``
(the usual ``(K_nM^T K_nM + lambda n K_MM) alpha = K_nM^T Y`` plus the library's Cholesky
jitter ``eps M`` in the penalty: with ``eps = 1e-13`` and ``M = 2000`` it is a ridge of
``2e-10 lambda`` on ``||alpha||^2``). Preconditioner, both factors upper triangular:

    T = chol(K_MM + eps M I)          T^T T = K_MM + eps M I
    A = chol(T T^T / M + lambda I)    A^T A = T T^T / M + lambda I
    B = T^{-1} A^{-1}

``B B^T`` approximates ``H^{-1}`` (it is exact when ``K_nM^T K_nM / n = K_MM^2 / M``).
Conjugate gradient runs on ``W beta = c`` with

    W = B^T H B = A^{-T} (T^{-T} (K_nM^T K_nM / n) T^{-1} + lambda I) A^{-1}
    c = B^T K_nM^T Y / n = A^{-T} T^{-T} K_nM^T Y / n

(``T^{-T} (K_MM + eps M I) T^{-1} = I`` is why the penalty term is ``lambda I``; the paper
writes ``B`` with a factor ``1/sqrt(n)`` and the unscaled ``H``, which is the same system),
and returns ``alpha = B beta``.

Order of operations (numerics: the design notes, "Pitfalls"). ``W`` and ``c`` are evaluated
through the whitened features ``Phi = K_nM T^{-1}: (n, M)``, each row block made by one
triangular solve right after its kernel block:

    W beta = A^{-T} (Phi^T Phi (A^{-1} beta) / n + lambda A^{-1} beta)
    c      = A^{-T} Phi^T Y / n

``Phi`` has rows of norm <= 1 (``Phi Phi^T`` is the Nyström approximation of the kernel),
so the rounding in ``Phi^T Phi`` is ~1e-16 of its norm, far below ``lambda``. Forming
``K_nM^T K_nM`` first and whitening it afterwards is the same maths but multiplies that
rounding by up to ``||T^{-1}||^2 = 1 / (eps M)``: measured on 10 smooth-kernel cases
(d = 2..50, M = 100..500, ``lambda = 1e-8`` and ``1e-10``), its objective after 50 or 100
iterations was 10x to 70x the optimum in 8 of them, like the naive normal equations,
where this order reached the optimum in 50 iterations in all 10. So the Gram matrix that
:func:`accumulate_gram` sums and :func:`solve_from_gram` takes is the whitened
``Phi^T Phi = T^{-T} K_nM^T K_nM T^{-1}`` (with ``Phi^T Y``); it needs ``T`` (the centres)
fixed before the first row arrives, which is the incremental-update setting. (The falkon
library's order, ``K_nM^T (K_nM (T^{-1} v))`` then ``T^{-T}``, reached the optimum in the
same cases with the reorthogonalised CG of :func:`conjugate_gradient`.)
:func:`falkon_solve` takes the product ``v -> Phi^T Phi v`` as a function, so it can be a
stored Gram matrix (``M x M`` work per iteration) or a pass over row blocks of ``Phi``.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator
from typing import Literal

import numpy as np
import torch

__all__ = [
    "Falkon",
    "GaussianKernel",
    "NotFittedError",
    "accumulate_gram",
    "conjugate_gradient",
    "falkon_solve",
    "precondition",
    "solve_from_gram",
    "whiten",
]

DEFAULT_JITTER = 1e-13
"""``eps`` of ``T = chol(K_MM + eps M I)``: the falkon library's float64 default (pc_epsilon)."""

_MAX_JITTER = 1e-6
_DTYPES = {"float64": torch.float64, "float32": torch.float32}
ArrayLike = np.ndarray | torch.Tensor


class NotFittedError(RuntimeError):
    """Raised when ``predict`` is called before ``fit``."""


def _tensor(x: ArrayLike, dtype: torch.dtype | None = torch.float64) -> torch.Tensor:
    """A torch view of ``x`` (no copy when it already has ``dtype``); ``None`` keeps the dtype."""
    t = x if isinstance(x, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(x))
    return t if dtype is None else t.to(dtype)


class GaussianKernel:
    """Gaussian kernel ``exp(-||a - b||^2 / (2 sigma^2))``, computed in row blocks.

    ``__call__(A, B)`` with ``A: (na, d)``, ``B: (nb, d)`` returns ``(na, nb)`` float64 numpy.
    Each block of ``block_size`` rows of ``A`` is cast to ``dtype`` when it is used, so
    float32 features are never upcast whole; squared distances come from
    ``||a||^2 + ||b||^2 - 2 a.b``, clamped at 0. ``dtype="float32"`` is faster, with errors of
    about ``1e-7 (||a||^2 + ||b||^2) / (2 sigma^2)``: never for ``K_MM``, whose Cholesky
    needs float64 (``Falkon`` always uses float64).
    """

    def __init__(self, sigma: float, *, block_size: int = 2048, dtype: str = "float64") -> None:
        self.sigma = sigma
        self.block_size = block_size
        self.dtype = dtype

    def __repr__(self) -> str:
        return f"GaussianKernel(sigma={self.sigma!r}, block_size={self.block_size!r})"

    def _check(self) -> torch.dtype:
        if not self.sigma > 0:
            raise ValueError(f"sigma must be > 0 (found {self.sigma!r})")
        if not 1e-150 <= self.sigma <= 1e150:
            raise ValueError(f"sigma must be in [1e-150, 1e150], where 1 / (2 sigma^2) is a "
                             f"float64 (found {self.sigma!r})")
        if not (isinstance(self.block_size, int | np.integer) and self.block_size >= 1):
            raise ValueError(f"block_size must be an integer >= 1 (found {self.block_size!r})")
        if self.dtype not in _DTYPES:
            raise ValueError(f"dtype must be one of {sorted(_DTYPES)} (found {self.dtype!r})")
        return _DTYPES[self.dtype]

    def blocks(self, A: ArrayLike, B: ArrayLike, device: torch.device | str | None = None
               ) -> Iterator[tuple[int, torch.Tensor]]:
        """Yield ``(start, K[start:start + block_size])`` as float64 torch tensors (on
        ``device`` when given: each block of ``A`` is moved there as it is used)."""
        dtype = self._check()
        A_t, B_t = _tensor(A, None), _tensor(B, dtype).to(device)
        b_sq = (B_t * B_t).sum(1)
        scale = -1.0 / (2.0 * float(self.sigma) ** 2)
        for start in range(0, A_t.shape[0], self.block_size):
            a = A_t[start : start + self.block_size].to(B_t.device, dtype)
            sq = torch.addmm(b_sq + (a * a).sum(1, keepdim=True), a, B_t.T, alpha=-2.0)
            yield start, sq.clamp_(min=0.0).mul_(scale).exp_().to(torch.float64)

    def tensor(self, A: ArrayLike, B: ArrayLike) -> torch.Tensor:
        """The whole ``(na, nb)`` kernel matrix as a float64 torch tensor."""
        out = torch.empty(_tensor(A, None).shape[0], _tensor(B, None).shape[0],
                          dtype=torch.float64)
        for start, block in self.blocks(A, B):
            out[start : start + block.shape[0]] = block
        return out

    def __call__(self, A: ArrayLike, B: ArrayLike) -> np.ndarray:
        return self.tensor(A, B).numpy()


def precondition(
    K_MM: ArrayLike, penalty: float, jitter: float = DEFAULT_JITTER
) -> tuple[np.ndarray, np.ndarray]:
    """FALKON's preconditioner ``(T, A)``, both ``(M, M)`` upper triangular float64.

    ``T = chol(K_MM + jitter M I)`` and ``A = chol(T T^T / M + penalty I)``. When the first
    Cholesky fails (duplicate centres at float64 resolution) the jitter is multiplied by 10,
    with a warning, up to 1e-6.
    """
    T, A, _ = _precondition(K_MM, penalty, jitter)
    return T.numpy(), A.numpy()


def _precondition(
    K_MM: ArrayLike, penalty: float, jitter: float
) -> tuple[torch.Tensor, torch.Tensor, float]:
    """:func:`precondition` as torch tensors, plus the jitter it ended with."""
    K = _tensor(K_MM)
    M = K.shape[0]
    eye = torch.eye(M, dtype=torch.float64)
    eps = jitter
    while True:
        T, info = torch.linalg.cholesky_ex(K + (eps * M) * eye, upper=True)
        if int(info) == 0:
            break
        if eps * 10 > _MAX_JITTER:
            raise np.linalg.LinAlgError(
                f"K_MM + eps*M*I is not positive definite for eps up to {eps:g} (M = {M})"
            )
        eps *= 10
        warnings.warn(f"Cholesky of K_MM failed; retrying with jitter {eps:g}", stacklevel=2)
    A, info = torch.linalg.cholesky_ex(T @ T.T / M + penalty * eye, upper=True)
    if int(info) != 0:
        raise np.linalg.LinAlgError(f"T T^T / M + penalty I is not positive definite "
                                    f"(penalty = {penalty:g})")
    return T, A, eps


def conjugate_gradient(
    apply: Callable[[torch.Tensor], torch.Tensor],
    rhs: torch.Tensor,
    maxiter: int,
    tol: float = 0.0,
    x0: torch.Tensor | None = None,
    *,
    reorthogonalize: bool = True,
) -> tuple[torch.Tensor, int]:
    """Solve ``apply(X) = rhs`` for a symmetric positive definite ``apply``; ``(X, n_iter)``.

    ``rhs: (m, k)``: the ``k`` columns are solved together (one ``apply`` per iteration),
    each with its own step sizes. A column stops moving once its residual norm is at most
    ``max(tol, machine epsilon)`` times its right-hand side's norm, or when its curvature
    ``p^T A p`` is not positive (a breakdown); the loop stops when all have, or after
    ``maxiter`` iterations (and at most ``m`` with ``reorthogonalize``: the residuals then
    span the whole space, so the next one is only rounding). NaN or infinity in the
    residual or in ``apply``'s output raises ``FloatingPointError``.

    ``reorthogonalize`` keeps each new residual orthogonal to the earlier ones of its
    column (classical Gram-Schmidt, twice; ``min(maxiter, m) * m * k`` floats of memory,
    and ``O(n_iter m k)`` flops per iteration, small next to ``apply``). Plain CG loses that
    orthogonality in floating point, and its iterates before convergence then depend on the
    last bits of ``apply``: a Gram matrix summed in another order moved the 20th iterate
    by 1e-5 (relative) where the reorthogonalised one moved by 1e-14, so an incremental
    update and a refit on the same data give the same model. It also converges faster at
    small penalties: at ``lambda = 1e-10`` (module docstring) plain CG was still 1.1x to 2.8x
    above the optimal objective after 50 iterations, the reorthogonalised one at it.
    Exact-arithmetic iterates are the same either way.

    The floor and the cap guard against NaN past M: a converged column kept iterating, its recursive
    residual shrank ~100x per iteration, the reorthogonalisation at iteration ``m`` left
    only rounding, and within a few more it was subnormal (``|r|^2 ~ 1e-322``), where the
    ratios ``|r_new|^2 / |r|^2`` came out as 18, 4000, ... instead of < 1: the search
    direction grew to infinity and ``X += P * 0`` turned the column into NaN.
    """
    if reorthogonalize:
        maxiter = min(maxiter, rhs.shape[0])
    # each column solved for rhs / max|rhs|, so that squared norms neither under- nor overflow
    scale = rhs.abs().amax(0)
    scale = torch.where(scale > 0, scale, 1.0)
    rhs = rhs / scale
    X = torch.zeros_like(rhs) if x0 is None else x0 / scale
    R = rhs.clone() if x0 is None else rhs - apply(X)
    if not bool(torch.isfinite(R).all()):
        raise FloatingPointError("conjugate_gradient: the initial residual holds NaN or "
                                 "infinity (rhs, x0 or apply(x0))")
    P = R.clone()
    rs = (R * R).sum(0)
    floor = max(float(tol), torch.finfo(rhs.dtype).eps) ** 2
    threshold = floor * (rhs * rhs).sum(0)
    active = rs > threshold
    basis = torch.empty((maxiter, *R.shape), dtype=R.dtype) if reorthogonalize else None
    n_iter = 0
    while n_iter < maxiter and bool(active.any()):
        # an active column has rs > threshold >= eps^2: no division below is by zero
        safe_rs = torch.where(active, rs, 1.0)
        if basis is not None:
            basis[n_iter] = torch.where(active, R / safe_rs.sqrt(), 0.0)
        AP = apply(P)
        pAp = (P * AP).sum(0)
        if not bool(torch.isfinite(pAp).all()):
            raise FloatingPointError(f"conjugate_gradient: apply gave NaN or infinity at "
                                     f"iteration {n_iter + 1}")
        active &= pAp > 0
        step = torch.where(active, rs / torch.where(active, pAp, 1.0), 0.0)
        X += P * step
        R -= AP * step
        if basis is not None:
            Q = basis[: n_iter + 1]
            for _ in range(2):
                R -= torch.einsum("imk,ik->mk", Q, torch.einsum("imk,mk->ik", Q, R))
        rs_new = (R * R).sum(0)
        P = R + P * torch.where(active, rs_new / safe_rs, 0.0)
        rs = rs_new
        active &= rs > threshold
        n_iter += 1
    return X * scale, n_iter


def _solve_tri(M: torch.Tensor, v: torch.Tensor, *, transpose: bool = False) -> torch.Tensor:
    """``M^{-1} v`` (or ``M^{-T} v``) for upper triangular ``M``."""
    if transpose:
        return torch.linalg.solve_triangular(M.mT, v, upper=False)
    return torch.linalg.solve_triangular(M, v, upper=True)


def falkon_solve(
    apply_gram: Callable[[torch.Tensor], torch.Tensor],
    rhs: ArrayLike,
    n: int,
    penalty: float,
    T: ArrayLike,
    A: ArrayLike,
    maxiter: int,
    tol: float = 0.0,
    alpha0: ArrayLike | None = None,
) -> tuple[np.ndarray, int]:
    """FALKON's preconditioned CG for ``alpha: (M, k)``; returns ``(alpha, n_iter)``.

    ``apply_gram(v)`` returns ``Phi^T Phi v`` for ``v: (M, k)`` float64 torch and ``rhs`` is
    ``Phi^T Y: (M, k)``, with the whitened features ``Phi = K_nM T^{-1}`` of the ``n`` rows;
    ``(T, A)`` come from :func:`precondition`. ``alpha0`` warm-starts CG at
    ``beta0 = A T alpha0``. See the module docstring for the system.
    """
    T_t, A_t = _tensor(T), _tensor(A)
    lam = float(penalty)

    def apply_w(beta: torch.Tensor) -> torch.Tensor:
        v = _solve_tri(A_t, beta)
        return _solve_tri(A_t, apply_gram(v) / n + lam * v, transpose=True)

    c = _solve_tri(A_t, _tensor(rhs) / n, transpose=True)
    beta0 = None if alpha0 is None else A_t @ (T_t @ _tensor(alpha0).reshape(c.shape))
    beta, n_iter = conjugate_gradient(apply_w, c, maxiter, tol, beta0)
    return _solve_tri(T_t, _solve_tri(A_t, beta)).numpy(), n_iter


def solve_from_gram(
    gram: ArrayLike,
    rhs: ArrayLike,
    n: int,
    penalty: float,
    T: ArrayLike,
    A: ArrayLike,
    maxiter: int,
    tol: float = 0.0,
    alpha0: ArrayLike | None = None,
) -> np.ndarray:
    """``alpha: (M, k)`` from the whitened ``gram = Phi^T Phi: (M, M)``, ``rhs = Phi^T Y``.

    ``gram`` and ``rhs`` are sums of :func:`accumulate_gram` over batches of rows, made with
    the same ``T``; ``n`` is the total number of rows behind them. Only ``M x M`` work: the
    same model as :meth:`Falkon.fit` on all the rows with the same centres. ``rhs`` may be
    ``(M,)``; ``alpha`` then is too.
    """
    G = _tensor(gram)
    R = _tensor(rhs)
    alpha, _ = falkon_solve(G.__matmul__, R.reshape(R.shape[0], -1), n, penalty, T, A,
                            maxiter, tol, alpha0)
    return alpha.reshape(R.shape)


def whiten(K_nM: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """``Phi = K_nM T^{-1}: (n, M)`` for upper triangular ``T``: one triangular solve."""
    return torch.linalg.solve_triangular(T, K_nM, upper=True, left=False)


def accumulate_gram(
    kernel: GaussianKernel, X: ArrayLike, Y: ArrayLike, centers: ArrayLike, T: ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """``(Phi^T Phi: (M, M), Phi^T Y: (M, k))`` for rows ``X: (n, d)``, ``Y: (n,) or (n, k)``.

    ``Phi = k(X, centers) T^{-1}`` (``T`` from :func:`precondition` of the centres), made
    and dropped one row block at a time. Both results add up over any split of the rows;
    ``Phi^T Y`` is ``(M,)`` when ``Y`` is 1-D.
    """
    Y_t = _tensor(Y)
    gram, rhs = _gram(kernel, X, Y_t.reshape(len(Y_t), -1), centers, _tensor(T))
    return gram.numpy(), rhs.reshape(-1).numpy() if Y_t.ndim == 1 else rhs.numpy()


def _gram(
    kernel: GaussianKernel, X: ArrayLike, Y: torch.Tensor, centers: ArrayLike, T: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    M = len(centers)
    gram = torch.zeros(M, M, dtype=torch.float64)
    rhs = torch.zeros(M, Y.shape[1], dtype=torch.float64)
    for start, block in kernel.blocks(X, centers):
        phi = whiten(block, T)
        _add_upper_gram(gram, phi)
        rhs.addmm_(phi.T, Y[start : start + phi.shape[0]])
    return gram.triu() + gram.triu(1).T, rhs


def _add_upper_gram(gram: torch.Tensor, phi: torch.Tensor, n_splits: int = 4) -> None:
    """Add ``phi^T phi`` to the block upper triangle of ``gram`` (5/8 of the full product)."""
    M = gram.shape[0]
    edges = [M * i // n_splits for i in range(n_splits + 1)]
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        gram[lo:hi, lo:].addmm_(phi[:, lo:hi].T, phi[:, lo:])


def _check_X(X: ArrayLike, name: str = "X", allow_empty: bool = False) -> np.ndarray:
    """``X`` as a finite 2-D float32/float64 array, with messages that say what was found."""
    X = X.numpy() if isinstance(X, torch.Tensor) else np.asarray(X)
    if X.ndim != 2:
        raise ValueError(
            f"{name} must be a 2-D array of shape (n_samples, n_features) (found a "
            f"{X.ndim}-D array of shape {X.shape}); reshape a single sample with "
            f"{name}.reshape(1, -1) or a single feature with {name}.reshape(-1, 1)"
        )
    if (X.shape[0] == 0 and not allow_empty) or X.shape[1] == 0:
        raise ValueError(f"{name} is empty (found shape {X.shape}); it needs at least one "
                         f"sample and one feature")
    if X.dtype not in (np.float32, np.float64):
        X = X.astype(np.float64)
    if not np.isfinite(X).all():
        raise ValueError(f"{name} contains NaN or infinity")
    return X


def _check_Y(Y: ArrayLike, n: int) -> np.ndarray:
    Y = Y.numpy() if isinstance(Y, torch.Tensor) else np.asarray(Y)
    if Y.ndim not in (1, 2):
        raise ValueError(f"Y must be a 1-D or 2-D array (found a {Y.ndim}-D array of shape "
                         f"{Y.shape})")
    if Y.shape[0] != n:
        raise ValueError(f"X and Y must have the same number of samples "
                         f"(found {n} and {Y.shape[0]})")
    if Y.ndim == 2 and Y.shape[1] == 0:
        raise ValueError(f"Y has no outputs (found shape {Y.shape})")
    Y = Y.astype(np.float64)
    if not np.isfinite(Y).all():
        raise ValueError("Y contains NaN or infinity")
    return Y


class Falkon:
    """Nyström kernel ridge regression with FALKON's preconditioned conjugate gradient.

    ``fit(X: (n, d), Y: (n,) or (n, k))`` samples ``M = min(n_centers, n)`` centres from the
    rows of ``X`` with ``numpy.random.default_rng(seed)`` and solves for ``alpha_``; then
    ``predict(X2: (n2, d)) -> (n2,) or (n2, k)`` float64, like ``Y``. Maths in the module
    docstring.

    Parameters: ``sigma`` (Gaussian kernel width), ``penalty`` (lambda in
    ``(1/n) sum ||f(x_i) - y_i||^2 + lambda ||f||_H^2``; scikit-learn's KernelRidge with all
    points as centres has ``alpha = penalty * n``), ``n_centers`` (M), ``maxiter`` (CG
    iterations; at most ``M`` run, :func:`conjugate_gradient`), ``tol`` (early stop at
    this relative residual of ``W beta = c``; 0 stops at rounding level),
    ``seed`` (int or ``numpy.random.Generator``: the only source of randomness),
    ``solver``, ``block_size`` (rows of ``K_nM`` made at once), ``jitter`` (``eps`` of
    :func:`precondition`), ``cache_mb`` (largest ``Phi`` the operator solver keeps, MiB).

    ``solver``: "gram" sums the whitened Gram matrix ``Phi^T Phi`` (module docstring) over
    row blocks (``2 n M d + n M^2 + 1.25 n M^2`` flops, ``M^2`` memory) and runs CG on
    ``M x M`` products: the route of :func:`solve_from_gram` and incremental updates.
    "operator" keeps ``Phi: (n, M)`` whole when it fits in ``cache_mb`` and applies
    ``Phi^T (Phi v)`` (``2 n M d + n M^2 + 4 maxiter n M k`` flops), or remakes its row
    blocks every iteration when it does not (``maxiter`` times the kernel cost). "auto"
    picks "gram" when ``M <= 10 maxiter k`` or ``Phi`` does not fit in ``cache_mb``, else
    "operator": on 2 CPU cores the thin products ``Phi v`` run ~5x slower per flop than
    the Gram product, and the two tie at M = 2,000, ``maxiter = 20``, k = 12
    (benchmarks/falkon_speed.py). The solvers agree to rounding (~1e-11).

    Learned state: ``centers_: (M, d)``, ``center_indices_: (M,)`` (rows of ``X``),
    ``alpha_: (M, k)``, ``T_``, ``A_: (M, M)``, ``kernel_`` (the fitted
    :class:`GaussianKernel`), ``jitter_`` (the ``eps`` used), ``solver_``, ``n_iter_``,
    ``n_features_in_``, ``n_outputs_``.
    """

    def __init__(
        self,
        sigma: float = 1.0,
        *,
        penalty: float = 1e-4,
        n_centers: int = 2000,
        maxiter: int = 20,
        tol: float = 0.0,
        seed: int | np.random.Generator | None = 0,
        solver: Literal["auto", "gram", "operator"] = "auto",
        block_size: int = 2048,
        jitter: float = DEFAULT_JITTER,
        cache_mb: float = 1024.0,
    ) -> None:
        self.sigma = sigma
        self.penalty = penalty
        self.n_centers = n_centers
        self.maxiter = maxiter
        self.tol = tol
        self.seed = seed
        self.solver = solver
        self.block_size = block_size
        self.jitter = jitter
        self.cache_mb = cache_mb

    def __repr__(self) -> str:
        return (f"Falkon(sigma={self.sigma!r}, penalty={self.penalty!r}, "
                f"n_centers={self.n_centers!r}, maxiter={self.maxiter!r})")

    def _check_params(self) -> None:
        if not self.penalty > 0:
            raise ValueError(f"penalty must be > 0 (found {self.penalty!r})")
        for name in ("n_centers", "maxiter"):
            value = getattr(self, name)
            if not (isinstance(value, int | np.integer) and value >= 1):
                raise ValueError(f"{name} must be an integer >= 1 (found {value!r})")
        if not self.tol >= 0:
            raise ValueError(f"tol must be >= 0 (found {self.tol!r})")
        if self.solver not in ("auto", "gram", "operator"):
            raise ValueError(f"solver must be 'auto', 'gram' or 'operator' "
                             f"(found {self.solver!r})")
        if not self.jitter > 0:
            raise ValueError(f"jitter must be > 0 (found {self.jitter!r})")
        self._kernel()._check()

    def _choose_solver(self, n: int, M: int, k: int) -> str:
        """The solver that ``fit`` uses for ``n`` rows, ``M`` centres and ``k`` outputs."""
        if self.solver != "auto":
            return self.solver
        fits = n * M * 8 <= self.cache_mb * 2**20
        return "gram" if M <= 10 * self.maxiter * k or not fits else "operator"

    def _kernel(self) -> GaussianKernel:
        return GaussianKernel(self.sigma, block_size=self.block_size)

    def fit(
        self,
        X: ArrayLike,
        Y: ArrayLike,
        *,
        centers: ArrayLike | None = None,
        warm_start: ArrayLike | None = None,
    ) -> Falkon:
        """Learn ``alpha_`` from ``X: (n, d)``, ``Y: (n,) or (n, k)``; returns ``self``.

        ``centers: (M, d)`` replaces the sampled centres (``center_indices_`` is then
        ``None``); ``warm_start: (M, k)`` starts CG from those coefficients (meaningful with
        the same centres, e.g. ``centers=f.centers_, warm_start=f.alpha_``).
        """
        self._check_params()
        X = _check_X(X)
        Y = _check_Y(Y, X.shape[0])
        n, d = X.shape
        Y2 = torch.from_numpy(Y.reshape(n, -1))
        k = Y2.shape[1]
        if centers is None:
            rng = np.random.default_rng(self.seed)
            idx = np.sort(rng.choice(n, size=min(int(self.n_centers), n), replace=False))
            C = X[idx].astype(np.float64)
        else:
            idx = None
            C = _check_X(centers, "centers").astype(np.float64)
            if C.shape[1] != d:
                raise ValueError(f"centers have {C.shape[1]} features, but X has {d}")
        M = len(C)
        kernel = self._kernel()
        T, A, eps = _precondition(kernel.tensor(C, C), self.penalty, self.jitter)

        fits = n * M * 8 <= self.cache_mb * 2**20
        solver = self._choose_solver(n, M, k)
        if solver == "gram":
            gram, rhs = _gram(kernel, X, Y2, C, T)
            apply = gram.__matmul__
        elif fits:
            phi = whiten(kernel.tensor(X, C), T)
            rhs = phi.T @ Y2

            def apply(v: torch.Tensor) -> torch.Tensor:
                return phi.T @ (phi @ v)
        else:
            rhs = torch.zeros(M, k, dtype=torch.float64)
            for start, block in kernel.blocks(X, C):
                rhs.addmm_(whiten(block, T).T, Y2[start : start + block.shape[0]])

            def apply(v: torch.Tensor) -> torch.Tensor:
                out = torch.zeros_like(v)
                for _, block in kernel.blocks(X, C):
                    phi_b = whiten(block, T)
                    out.addmm_(phi_b.T, phi_b @ v)
                return out

        alpha0 = None
        if warm_start is not None:
            alpha0 = np.asarray(warm_start, dtype=np.float64)
            if alpha0.size != M * k:
                raise ValueError(f"warm_start must have shape ({M}, {k}) (found "
                                 f"{alpha0.shape})")
        alpha, n_iter = falkon_solve(apply, rhs, n, self.penalty, T, A, self.maxiter,
                                     self.tol, alpha0)

        self.centers_ = C
        self.center_indices_ = idx
        self.alpha_ = alpha
        self.T_, self.A_ = T.numpy(), A.numpy()
        self.kernel_ = kernel
        self.jitter_ = eps
        self.solver_ = solver if solver == "gram" or fits else "operator (uncached)"
        self.n_iter_ = n_iter
        self.n_features_in_ = d
        self.n_outputs_ = k
        self._y_1d = Y.ndim == 1
        return self

    def predict(self, X: ArrayLike) -> np.ndarray:
        """Scores ``(n2,)`` or ``(n2, k)`` float64 (like ``Y``) for ``X: (n2, d)``."""
        if not hasattr(self, "alpha_"):
            raise NotFittedError("This Falkon instance is not fitted yet; call fit(X, Y) first")
        X = _check_X(X, allow_empty=True)
        if X.shape[1] != self.n_features_in_:
            raise ValueError(f"X has {X.shape[1]} features, but Falkon was fitted with "
                             f"{self.n_features_in_} features")
        alpha = torch.from_numpy(self.alpha_)
        out = torch.empty(X.shape[0], self.n_outputs_, dtype=torch.float64)
        for start, block in self.kernel_.blocks(X, self.centers_):
            out[start : start + block.shape[0]] = block @ alpha
        out = out.numpy()
        return out[:, 0] if self._y_1d else out

