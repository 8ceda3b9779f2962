"""Time `Falkon` at the detector's size: n = 20,000 RoIs x d = 1,328 float32 features, k = 12.

M = 2,000 centres, 20 CG iterations, 2 torch and BLAS threads. Prints the fit time of both
solvers (and at k = 1, which decides ``solver="auto"``), the predict time for 300 rows, the
time of ``solve_from_gram`` alone at M = 2,000 and 1,000 (the per-retrain cost of an
incremental update with fixed centres), of ``accumulate_gram`` for 300 new rows (what
adding one image's RoIs to that update costs) and of K(X_new, centres) for 300 new rows.

Reference, run once in the same process on the same data and centres: the plain dense
Nyström solve in numpy (whole X upcast to float64, K_nM by the same distance expansion,
then ``np.linalg.solve(K_nM^T K_nM + lambda n K_MM, K_nM^T Y)``: the naive normal equations
of the design notes' "Pitfalls"). The printed ratio is reference time / FALKON time, and the
relative difference of the two models' predictions on 300 new rows says how far 20 CG
iterations are from the exact solve (the reference is stable here: lambda = 1e-4).

    python benchmarks/falkon_speed.py [--threads 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from wsl_gym.detector import Falkon, GaussianKernel
from wsl_gym.detector.falkon import accumulate_gram, precondition, solve_from_gram

N, D, K, M, MAXITER, N_NEW = 20_000, 1_328, 12, 2_000, 20, 300
SIGMA, PENALTY = 15.0, 1e-4


def make_data(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Float32 (N, D) clustered features normalised as the detector does, ±1 targets (N, K)."""
    rng = np.random.default_rng(seed)
    means = rng.normal(size=(K, D)).astype(np.float32)
    labels = rng.integers(0, K, size=N + N_NEW)
    X = means[labels] + 1.5 * rng.standard_normal((N + N_NEW, D), dtype=np.float32)
    X -= X[:N].mean(0)
    X *= 20.0 / np.linalg.norm(X[:N], axis=1).mean()
    Y = np.where(labels[:N, None] == np.arange(K), 1.0, -1.0)
    return X[:N], Y, X[N:]


def timed(fn, repeat: int = 1) -> tuple[float, object]:
    """Best wall time of ``repeat`` calls of ``fn`` and its last result."""
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def reference_fit(X: np.ndarray, Y: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Dense Nyström normal equations in numpy float64; alpha (M, K)."""
    X64 = X.astype(np.float64)

    def gauss(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        sq = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
        return np.exp(-np.maximum(sq, 0.0) / (2 * SIGMA**2))

    K_nM, K_MM = gauss(X64, C), gauss(C, C)
    return np.linalg.solve(K_nM.T @ K_nM + PENALTY * len(X) * K_MM, K_nM.T @ Y)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch and BLAS threads")
    threads = parser.parse_args().threads
    torch.set_num_threads(threads)
    with threadpool_limits(limits=threads):
        run(threads)


def run(threads: int) -> None:
    X, Y, X_new = make_data()
    print(f"n={N} d={D} k={K} M={M} maxiter={MAXITER} sigma={SIGMA} penalty={PENALTY} "
          f"threads={threads} (torch {torch.__version__})")

    fits = {}
    for solver in ("gram", "operator"):
        model = Falkon(SIGMA, penalty=PENALTY, n_centers=M, maxiter=MAXITER, seed=0,
                       solver=solver)
        t, _ = timed(lambda model=model: model.fit(X, Y))
        fits[solver] = (t, model)
        print(f"fit  solver={model.solver_:<9} k={K:<2}  {t:7.2f} s")
    for solver in ("gram", "operator"):
        model = Falkon(SIGMA, penalty=PENALTY, n_centers=M, maxiter=MAXITER, seed=0,
                       solver=solver)
        t, _ = timed(lambda model=model: model.fit(X, Y[:, 0]))
        print(f"fit  solver={model.solver_:<9} k=1   {t:7.2f} s")
    auto = Falkon(SIGMA, penalty=PENALTY, n_centers=M, maxiter=MAXITER)
    print(f"solver='auto' picks {auto._choose_solver(N, M, K)!r} at k={K} and "
          f"{auto._choose_solver(N, M, 1)!r} at k=1")

    t_fit, model = fits["gram"]
    gap = np.abs(fits["operator"][1].alpha_ - model.alpha_).max() / np.abs(model.alpha_).max()
    print(f"gram vs operator alpha: max relative difference {gap:.1e}")
    t_pred, pred = timed(lambda: model.predict(X_new), repeat=5)
    print(f"predict {N_NEW} rows             {t_pred * 1e3:7.1f} ms")
    kernel = GaussianKernel(SIGMA)
    t_k, _ = timed(lambda: kernel(X_new, model.centers_), repeat=5)
    print(f"K(X_new, centres) {N_NEW}x{M}     {t_k * 1e3:7.1f} ms")

    t_ref, alpha_ref = timed(lambda: reference_fit(X, Y, model.centers_))
    pred_ref = kernel(X_new, model.centers_) @ alpha_ref
    diff = np.abs(pred - pred_ref).max() / np.abs(pred_ref).max()
    print(f"reference dense Nyström solve      {t_ref:7.2f} s   ratio ref/falkon "
          f"{t_ref / t_fit:5.2f}   max rel. prediction difference {diff:.1e}")

    rng = np.random.default_rng(1)
    for m in (2000, 1000):
        C = X[rng.choice(N, size=m, replace=False)].astype(np.float64)
        T, A = precondition(kernel(C, C), PENALTY)
        gram, rhs = accumulate_gram(kernel, X[:4000], Y[:4000], C, T)
        t, _ = timed(lambda gram=gram, rhs=rhs, T=T, A=A: solve_from_gram(
            gram, rhs, N, PENALTY, T, A, MAXITER), repeat=3)
        print(f"solve_from_gram M={m:<5} k={K}      {t * 1e3:7.1f} ms")
        t, _ = timed(lambda C=C, T=T: accumulate_gram(kernel, X_new, Y[:N_NEW], C, T), repeat=3)
        print(f"accumulate_gram {N_NEW} rows M={m:<5} {t * 1e3:7.1f} ms")


if __name__ == "__main__":
    main()
