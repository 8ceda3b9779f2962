"""Property test of FALKON (issue 39): finite for every valid setting, exact once maxiter >= M."""

from __future__ import annotations

import numpy as np
import scipy.linalg
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.distance import cdist

from wsl_gym.detector import Falkon


def gauss(A: np.ndarray, B: np.ndarray, sigma: float) -> np.ndarray:
    return np.exp(-cdist(A, B, "sqeuclidean") / (2 * sigma**2))


def reference_predictions(X, Y, X_test, f: Falkon, sigma: float, penalty: float):
    """Predictions of the exact minimiser of ``Falkon``'s objective by a dense float64 solve.

    With ``eps = f.jitter_`` the objective is ``(1/n) ||K_nM a - Y||^2 + penalty a^T (K_MM +
    eps M I) a`` (penalty times ``n`` in the normal equations). All points as centres:
    kernel ridge in closed form on the eigenvectors of ``K`` (eigenvalues ``w``),
    ``a = U diag(w / (w^2 + penalty n (w + eps n))) U^T Y``, which is ``(K + penalty n
    I)^{-1} Y`` at ``eps = 0`` (the jitter moved predictions by 2% at penalty 1e-10 on a
    smooth kernel, so it is kept). Else the Nyström ``(K_nM^T K_nM + penalty n (K_MM + eps
    M I))^{-1} K_nM^T Y`` through the whitened ``K_nM T^{-1}``, so tiny penalties keep
    their digits."""
    n, C = len(X), f.centers_
    if len(C) == n:
        w, U = np.linalg.eigh(gauss(X, X, sigma))
        alpha = U @ ((w / (w**2 + penalty * n * (w + f.jitter_ * n)))[:, None] * (U.T @ Y))
        return gauss(X_test, X, sigma) @ alpha
    M = len(C)
    T = np.linalg.cholesky(gauss(C, C, sigma) + f.jitter_ * M * np.eye(M)).T
    phi = scipy.linalg.solve_triangular(T, gauss(X, C, sigma).T, trans="T").T
    beta = np.linalg.solve(phi.T @ phi + penalty * n * np.eye(M), phi.T @ Y)
    return gauss(X_test, C, sigma) @ scipy.linalg.solve_triangular(T, beta)


@st.composite
def problems(draw):
    n = draw(st.integers(2, 40))
    d = draw(st.integers(1, 4))
    k = draw(st.integers(1, 3))
    M = draw(st.integers(1, n))
    maxiter = draw(st.sampled_from([1, max(M // 2, 1), M, M + 1, 2 * M, 200, 400]))
    penalty = 10.0 ** draw(st.floats(-10, 0))
    tol = draw(st.sampled_from([0.0, 0.0, 1e-14, 1e-8, 1e-3]))
    sigma = draw(st.floats(0.3, 5.0))
    kinds = draw(st.lists(st.sampled_from(["smooth", "smooth", "constant", "zero"]),
                          min_size=k, max_size=k))
    scales = draw(st.lists(st.floats(-3, 3), min_size=k, max_size=k))
    seed = draw(st.integers(0, 2**16))
    solver = draw(st.sampled_from(["gram", "operator"]))
    return n, d, M, maxiter, penalty, tol, sigma, kinds, scales, seed, solver


@settings(max_examples=60, deadline=None)
@given(problems())
def test_finite_and_exact_once_maxiter_reaches_m(problem):
    n, d, M, maxiter, penalty, tol, sigma, kinds, scales, seed, solver = problem
    rng = np.random.default_rng(seed)
    X, X_test = rng.normal(size=(n, d)), rng.normal(size=(15, d))
    W = rng.normal(size=(d, len(kinds)))
    Y = np.tanh(X @ W) + 0.1 * rng.normal(size=(n, len(kinds)))
    for j, kind in enumerate(kinds):
        Y[:, j] = {"smooth": Y[:, j], "constant": 1.0, "zero": 0.0}[kind] * 10.0 ** scales[j]
    torch.set_num_threads(1)
    f = Falkon(sigma, penalty=penalty, n_centers=M, maxiter=maxiter, tol=tol, seed=seed,
               solver=solver).fit(X, Y)
    pred = f.predict(X_test)
    assert np.isfinite(f.alpha_).all() and np.isfinite(pred).all()
    for j, kind in enumerate(kinds):
        if kind == "zero":
            assert not pred[:, j].any()
    if maxiter >= M and tol <= 1e-14:
        ref = reference_predictions(X, Y, X_test, f, sigma, penalty)
        scale = np.maximum(np.abs(ref).max(0), 1e-300)
        assert (np.abs(pred - ref).max(0) / scale).max() <= 1e-3
