"""FALKON against exact solvers: kernel ridge, the dense Nyström solve, an ill-conditioned case."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import scipy.linalg
import torch
from scipy.spatial.distance import cdist
from sklearn.kernel_ridge import KernelRidge
from threadpoolctl import threadpool_limits

from wsl_gym.detector import Falkon, GaussianKernel
from wsl_gym.detector.falkon import (
    NotFittedError,
    accumulate_gram,
    conjugate_gradient,
    precondition,
    solve_from_gram,
)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny problems: one torch and BLAS thread is faster, above all on a shared machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    with threadpool_limits(limits=1):
        yield
    torch.set_num_threads(before)


def make_data(n: int = 200, d: int = 10, k: int | None = None, seed: int = 0):
    """Smooth targets plus noise: X (n, d), Y (n,) or (n, k), X_test (50, d)."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n + 50, d))
    W = rng.normal(size=(d, k or 1))
    Y = np.sin(X @ W) + 0.1 * rng.normal(size=(n + 50, k or 1))
    Y = Y[:, 0] if k is None else Y
    return X[:n], Y[:n], X[n:]


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


def test_gaussian_kernel_matches_cdist_blockwise():
    rng = np.random.default_rng(0)
    A, B = rng.normal(size=(23, 6)), rng.normal(size=(9, 6))
    expected = np.exp(-cdist(A, B, "sqeuclidean") / (2 * 1.7**2))
    K = GaussianKernel(1.7, block_size=5)(A, B)
    assert K.shape == (23, 9) and K.dtype == np.float64
    np.testing.assert_allclose(K, expected, rtol=1e-12, atol=1e-14)
    # float32 features are upcast per block; a float32 kernel is close but not exact
    np.testing.assert_allclose(GaussianKernel(1.7)(A.astype(np.float32), B),
                               np.exp(-cdist(A.astype(np.float32).astype(float), B,
                                             "sqeuclidean") / (2 * 1.7**2)), rtol=1e-12)
    np.testing.assert_allclose(GaussianKernel(1.7, dtype="float32")(A, B), expected, atol=1e-5)
    assert (GaussianKernel(1.7)(A, A).diagonal() <= 1.0).all()


@pytest.mark.parametrize("k", [None, 3], ids=["single-output", "multi-output"])
def test_all_points_as_centres_is_kernel_ridge(k):
    X, Y, X_test = make_data(k=k)
    sigma, penalty, n = 3.0, 1e-3, len(X)
    f = Falkon(sigma, penalty=penalty, n_centers=1000, maxiter=200, tol=1e-12).fit(X, Y)
    ref = KernelRidge(alpha=penalty * n, kernel="rbf", gamma=1 / (2 * sigma**2)).fit(X, Y)
    assert f.centers_.shape == (n, 10) and f.alpha_.shape == (n, k or 1)
    pred = f.predict(X_test)
    assert pred.shape == ref.predict(X_test).shape
    assert rel_err(pred, ref.predict(X_test)) < 1e-6
    assert rel_err(f.predict(X), ref.predict(X)) < 1e-6


def dense_nystrom(X, Y, C, sigma, penalty):
    """alpha of (K_nM^T K_nM + penalty n K_MM) alpha = K_nM^T Y by a dense solve."""
    kernel = GaussianKernel(sigma)
    K_nM, K_MM = kernel(X, C), kernel(C, C)
    return scipy.linalg.solve(K_nM.T @ K_nM + penalty * len(X) * K_MM, K_nM.T @ Y,
                              assume_a="pos")


@pytest.mark.parametrize("solver,cache_mb,k", [("gram", 1024, 2), ("operator", 1024, 2),
                                               ("operator", 0, None)])
def test_nystrom_matches_dense_solve(solver, cache_mb, k):
    X, Y, X_test = make_data(n=300, k=k, seed=1)
    sigma, penalty = 3.0, 1e-3
    f = Falkon(sigma, penalty=penalty, n_centers=40, maxiter=100, tol=1e-12, solver=solver,
               cache_mb=cache_mb, block_size=64, seed=3).fit(X, Y)
    assert f.centers_.shape == (40, 10)
    assert f.solver_ == (solver if cache_mb else "operator (uncached)")
    np.testing.assert_array_equal(f.centers_, X[f.center_indices_])
    alpha = dense_nystrom(X, Y, f.centers_, sigma, penalty)
    assert rel_err(f.alpha_.reshape(alpha.shape), alpha) < 1e-8
    expected = GaussianKernel(sigma)(X_test, f.centers_) @ alpha
    assert rel_err(f.predict(X_test), expected) < 1e-8


def objective(K_nM, K_MM, alpha, Y, penalty):
    """(1/n) ||K_nM alpha - Y||^2 + penalty alpha^T K_MM alpha, the quadratic term via eigh."""
    w, U = np.linalg.eigh(K_MM)
    fit = ((K_nM @ alpha - Y) ** 2).sum() / len(Y)
    return fit + penalty * ((np.sqrt(np.clip(w, 0, None))[:, None] * (U.T @ alpha)) ** 2).sum()


def stable_nystrom(K_nM, K_MM, Y, penalty, rcond=1e-14):
    """The Nyström minimiser on the numerical range of K_MM: ridge on K_nM U S^{-1/2}, by SVD."""
    w, U = np.linalg.eigh(K_MM)
    keep = w > rcond * w.max()
    root = U[:, keep] / np.sqrt(w[keep])
    u, s, vt = np.linalg.svd(K_nM @ root, full_matrices=False)
    return root @ (vt.T @ ((s / (s**2 + penalty * len(Y)))[:, None] * (u.T @ Y)))


def test_small_penalty_smooth_kernel_stays_stable():
    """The design notes' pitfall: at lambda = 1e-8 the naive normal equations hold no
    reliable digit (here np.linalg.solve's objective was 1.8x to 50x the optimum, depending
    on the BLAS thread count); FALKON reaches the optimum."""
    X, Y, X_test = make_data(n=500, d=5, k=1, seed=1)
    sigma, penalty = 5.0, 1e-8
    f20 = Falkon(sigma, penalty=penalty, n_centers=200, maxiter=20).fit(X, Y)
    f50 = Falkon(sigma, penalty=penalty, n_centers=200, maxiter=50).fit(X, Y)
    np.testing.assert_array_equal(f20.centers_, f50.centers_)
    kernel = GaussianKernel(sigma)
    K_nM, K_MM = kernel(X, f20.centers_), kernel(f20.centers_, f20.centers_)
    assert np.linalg.cond(K_MM) > 1e10
    assert np.linalg.cond(K_nM.T @ K_nM + penalty * len(X) * K_MM) > 1 / np.finfo(float).eps
    best = objective(K_nM, K_MM, stable_nystrom(K_nM, K_MM, Y, penalty), Y, penalty)
    assert objective(K_nM, K_MM, f20.alpha_, Y, penalty) < 1.05 * best  # 1.01 measured
    assert objective(K_nM, K_MM, f50.alpha_, Y, penalty) < 1.001 * best  # 1.000001
    assert np.isfinite(f20.predict(X_test)).all() and np.isfinite(f50.predict(X_test)).all()


@pytest.mark.parametrize("k", [None, 4], ids=["single-output", "multi-output"])
def test_accumulated_gram_equals_refit(k):
    X, Y, _ = make_data(n=400, k=k, seed=2)
    f = Falkon(4.0, penalty=1e-4, n_centers=60, maxiter=20, solver="gram").fit(X, Y)
    kernel = GaussianKernel(4.0)
    g1, r1 = accumulate_gram(kernel, X[:150], Y[:150], f.centers_, f.T_)
    g2, r2 = accumulate_gram(kernel, X[150:], Y[150:], f.centers_, f.T_)
    assert g1.shape == (60, 60) and r1.shape == ((60,) if k is None else (60, k))
    np.testing.assert_allclose(g1, g1.T, rtol=0, atol=0)
    K1 = kernel(X[:150], f.centers_)  # the whitened Gram T^{-T} K^T K T^{-1}, T^{-T} K^T Y
    np.testing.assert_allclose(f.T_.T @ g1 @ f.T_, K1.T @ K1, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(f.T_.T @ r1, K1.T @ Y[:150], rtol=1e-9, atol=1e-9)
    alpha = solve_from_gram(g1 + g2, r1 + r2, len(X), 1e-4, f.T_, f.A_, maxiter=20)
    assert rel_err(alpha.reshape(f.alpha_.shape), f.alpha_) < 1e-8
    # warm starts: from the converged solution, one more iteration stays there
    exact = Falkon(4.0, penalty=1e-4, n_centers=60, maxiter=200, tol=1e-13).fit(X, Y)
    np.testing.assert_array_equal(exact.centers_, f.centers_)
    again = solve_from_gram(g1 + g2, r1 + r2, len(X), 1e-4, f.T_, f.A_, maxiter=1,
                            alpha0=exact.alpha_)
    assert rel_err(again.reshape(f.alpha_.shape), exact.alpha_) < 1e-8
    refit = Falkon(4.0, penalty=1e-4, maxiter=1, solver="operator").fit(
        X, Y, centers=f.centers_, warm_start=exact.alpha_)
    assert refit.center_indices_ is None and refit.n_iter_ == 1
    assert rel_err(refit.alpha_, exact.alpha_) < 1e-8
    # and 20 more iterations from the 20-iteration model get closer than 20 from zero
    more = solve_from_gram(g1 + g2, r1 + r2, len(X), 1e-4, f.T_, f.A_, maxiter=20,
                           alpha0=f.alpha_)
    assert rel_err(more.reshape(f.alpha_.shape), exact.alpha_) < 0.1 * rel_err(
        f.alpha_, exact.alpha_)


def test_same_seed_same_model_other_seed_other_centres():
    X, Y, X_test = make_data(n=300, k=2)
    a = Falkon(3.0, n_centers=50, seed=7).fit(X, Y)
    b = Falkon(3.0, n_centers=50, seed=7).fit(X, Y)
    c = Falkon(3.0, n_centers=50, seed=8).fit(X, Y)
    np.testing.assert_array_equal(a.alpha_, b.alpha_)
    np.testing.assert_array_equal(a.predict(X_test), b.predict(X_test))
    assert not np.array_equal(a.center_indices_, c.center_indices_)
    g = Falkon(3.0, n_centers=50, seed=np.random.default_rng(7)).fit(X, Y)
    np.testing.assert_array_equal(g.alpha_, a.alpha_)
    restored = pickle.loads(pickle.dumps(a))
    np.testing.assert_array_equal(restored.predict(X_test), a.predict(X_test))
    np.testing.assert_allclose(a.predict(X_test[::-1]), a.predict(X_test)[::-1], rtol=1e-12)


def test_conjugate_gradient_solves_spd_systems_column_by_column():
    rng = np.random.default_rng(0)
    Q = rng.normal(size=(30, 30))
    S = Q @ Q.T + 30 * np.eye(30)
    B = rng.normal(size=(30, 3))
    B[:, 2] = 0.0  # a zero right-hand side stays zero
    S_t = torch.from_numpy(S)
    X, n_iter = conjugate_gradient(S_t.__matmul__, torch.from_numpy(B), 100, tol=1e-12)
    assert n_iter < 100
    np.testing.assert_allclose(X.numpy(), np.linalg.solve(S, B), atol=1e-10)
    X1, n1 = conjugate_gradient(S_t.__matmul__, torch.from_numpy(B), 3)
    assert n1 == 3 and not np.allclose(X1.numpy(), X.numpy(), atol=1e-10)


def test_preconditioner_factors():
    rng = np.random.default_rng(0)
    C = rng.normal(size=(30, 4))
    K = GaussianKernel(2.0)(C, C)
    T, A = precondition(K, 1e-3, jitter=1e-10)
    assert np.allclose(np.tril(T, -1), 0) and np.allclose(np.tril(A, -1), 0)
    np.testing.assert_allclose(T.T @ T, K + 1e-10 * 30 * np.eye(30), atol=1e-12)
    np.testing.assert_allclose(A.T @ A, T @ T.T / 30 + 1e-3 * np.eye(30), atol=1e-12)
    duplicated = np.vstack([C, C[:5]])
    with pytest.warns(UserWarning, match="retrying with jitter"):
        precondition(GaussianKernel(2.0)(duplicated, duplicated), 1e-3, jitter=1e-30)


def test_one_dimensional_targets_and_empty_predict():
    X, Y, X_test = make_data(n=100)
    f = Falkon(3.0, n_centers=20).fit(X, Y)
    assert f.predict(X_test).shape == (50,) and f.alpha_.shape == (20, 1)
    g = Falkon(3.0, n_centers=20).fit(X, Y[:, None])
    assert g.predict(X_test).shape == (50, 1)
    np.testing.assert_allclose(g.predict(X_test)[:, 0], f.predict(X_test), rtol=1e-12)
    assert f.predict(np.zeros((0, 10))).shape == (0,)
    assert f.predict(X_test.astype(np.float32)).dtype == np.float64


def test_fit_does_not_change_parameters():
    f = Falkon(3.0, penalty=1e-3, n_centers=5000)
    X, Y, _ = make_data(n=50)
    f.fit(X, Y)
    assert (f.sigma, f.penalty, f.n_centers) == (3.0, 1e-3, 5000) and len(f.centers_) == 50


X0, Y0, _ = make_data(n=300)
with_nan = X0.copy()
with_nan[3, 4] = np.nan
with_inf = Y0.copy()
with_inf[7] = np.inf


@pytest.mark.parametrize(
    "params,X,Y,match",
    [
        ({}, X0, Y0[:299], r"X and Y must have the same number of samples \(found 300 and 299\)"),
        ({}, with_nan, Y0, "X contains NaN or infinity"),
        ({}, X0, with_inf, "Y contains NaN or infinity"),
        ({}, np.zeros((0, 10)), np.zeros(0), r"X is empty \(found shape \(0, 10\)\)"),
        ({}, X0[:, 0], Y0, r"X must be a 2-D array .* \(found a 1-D array of shape \(300,\)\)"),
        ({}, X0, Y0[:, None, None], "Y must be a 1-D or 2-D array"),
        ({"sigma": 0.0}, X0, Y0, r"sigma must be > 0 \(found 0.0\)"),
        ({"sigma": 1e-200}, X0, Y0, r"sigma must be in \[1e-150, 1e150\]"),
        ({"penalty": -1.0}, X0, Y0, r"penalty must be > 0 \(found -1.0\)"),
        ({"n_centers": 0}, X0, Y0, r"n_centers must be an integer >= 1 \(found 0\)"),
        ({"solver": "dense"}, X0, Y0, "solver must be 'auto', 'gram' or 'operator'"),
    ],
    ids=["n-mismatch", "nan-X", "inf-Y", "empty-X", "1d-X", "3d-Y", "sigma", "tiny-sigma",
         "penalty", "n_centers", "solver"],
)
def test_fit_errors(params, X, Y, match):
    with pytest.raises(ValueError, match=match):
        Falkon(**{"sigma": 3.0, **params}).fit(X, Y)


def test_predict_errors():
    with pytest.raises(NotFittedError, match="not fitted yet"):
        Falkon(3.0).predict(X0)
    f = Falkon(3.0, n_centers=10).fit(X0, Y0)
    with pytest.raises(ValueError, match="X has 9 features, but Falkon was fitted with 10"):
        f.predict(X0[:, :9])
    with pytest.raises(ValueError, match="X contains NaN or infinity"):
        f.predict(with_nan)
    with pytest.raises(ValueError, match=r"warm_start must have shape \(10, 1\)"):
        Falkon(3.0).fit(X0, Y0, centers=f.centers_, warm_start=np.zeros(3))


def test_maxiter_past_m_stays_finite_and_exact():
    """Issue 39: with tol = 0 and maxiter = 200 > M = 60, column 1 came out NaN (its
    residual went subnormal after CG had used all M directions)."""
    rng = np.random.default_rng(7)
    X = rng.standard_normal((400, 16))
    W = rng.standard_normal((16, 3))
    Y = np.tanh(X @ W) + 0.1 * rng.standard_normal((400, 3))
    X2 = rng.standard_normal((100, 16))
    sigma, penalty = 3.0, 1e-3
    for solver in ("gram", "operator"):
        f = Falkon(sigma, penalty=penalty, n_centers=60, maxiter=200, seed=0,
                   solver=solver).fit(X, Y)
        assert np.isfinite(f.alpha_).all() and f.n_iter_ <= 60
        expected = GaussianKernel(sigma)(X2, f.centers_) @ dense_nystrom(
            X, Y, f.centers_, sigma, penalty)
        assert rel_err(f.predict(X2), expected) < 1e-8


@pytest.mark.parametrize("penalty", [1e-3, 1e-10])
def test_columns_converging_at_different_iterations(penalty):
    """A zero column, a constant one and smooth ones at scales 1e-6..1e6, maxiter >> M."""
    X, Y, X_test = make_data(n=150, d=3, k=4, seed=4)
    Y = Y * np.array([1.0, 1e-6, 1e6, 1.0])
    Y[:, 3] = 0.0
    Y = np.hstack([Y, np.full((150, 1), 2.0)])
    f = Falkon(2.0, penalty=penalty, n_centers=150, maxiter=500, tol=0.0).fit(X, Y)
    pred = f.predict(X_test)
    assert np.isfinite(pred).all() and not pred[:, 3].any() and f.n_iter_ <= 150
    kernel = GaussianKernel(2.0)
    w, U = np.linalg.eigh(kernel(X, X))  # kernel ridge with the code's jitter eps M
    alpha = U @ ((w / (w**2 + penalty * 150 * (w + f.jitter_ * 150)))[:, None] * (U.T @ Y))
    expected = kernel(X_test, X) @ alpha
    for j in (0, 1, 2, 4):
        assert rel_err(pred[:, j], expected[:, j]) < 1e-3


def test_conjugate_gradient_past_the_dimension():
    """maxiter > m: stops at m (reorthogonalised) or at rounding level, stays exact;
    NaN in the operator is an error, not a silent zero."""
    rng = np.random.default_rng(1)
    Q = rng.normal(size=(30, 30))
    S = Q @ Q.T + np.eye(30)
    w, U = np.linalg.eigh(S)
    B = np.column_stack([rng.normal(size=30), U[:, 0], 1e-200 * rng.normal(size=30)])
    S_t = torch.from_numpy(S)
    for reorthogonalize in (True, False):
        X, n_iter = conjugate_gradient(S_t.__matmul__, torch.from_numpy(B), 1000,
                                       reorthogonalize=reorthogonalize)
        assert np.isfinite(X.numpy()).all() and n_iter < 1000
        exact = np.linalg.solve(S, B)
        assert rel_err(X.numpy()[:, 1], exact[:, 1]) < 1e-10  # one iteration: an eigenvector
        assert rel_err(X.numpy()[:, 2], exact[:, 2]) < 1e-6
        assert rel_err(X.numpy()[:, 0], exact[:, 0]) < 1e-6
    bad = S_t.clone()
    bad[3, 4] = np.nan
    with pytest.raises(FloatingPointError, match="apply gave NaN or infinity at iteration 1"):
        conjugate_gradient(bad.__matmul__, torch.from_numpy(B), 10)
