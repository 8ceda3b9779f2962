"""``A @ B`` for many kernel rows ``A: (n, M)`` and a few columns ``B: (M, k)``, row by row.

Every class score of the detector is such a product (``k`` = the classes, or the classes of
several models side by side). Two needs shape it:

- **The same bits however rows are batched.** A frame predicted alone, in a batch ahead
  of the next retrain, in a vector env's product with other models' coefficients, in a
  one-thread worker or a two-thread process, must score the same. Here each output
  ``(i, c)`` is one dot product of row ``i`` and column ``c`` summed in an order fixed by the
  compiled loop, whatever the other rows and columns, so this holds by construction
  (tested). MKL's ``sgemm`` does not promise it: it sums very short products and products
  split over threads in other orders (the earlier path padded and pinned threads around it).
- **Speed at the memory limit.** With ``k`` = 12, MKL reached 32 GFLOP/s on a 2-core AVX2
  AMD EPYC (60,000 x 1,000 rows: 45-59 ms), far from what reading the rows allows; the
  compiled loop below, four rows by three columns per pass, takes 16-21 ms on two threads
  (``benchmarks/detector_speed.py`` times it against torch's product in the same run).

Large products are split into contiguous row ranges, one per torch thread
(:func:`wsl_gym._threads.over_ranges`).
"""

from __future__ import annotations

import numba
import numpy as np

from wsl_gym._threads import over_ranges

__all__ = ["quantise_rows", "quantised_matmul", "rows_matmul"]

COLUMNS = 3
"""Columns per pass of the compiled loop (``B`` is padded with zero columns to a multiple)."""

THREADED_ROWS = 2048
"""Rows per thread at least: shorter products run in the calling thread (a thread's start
costs more than it saves)."""


def rows_matmul(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A @ B: (n, k)`` for ``A: (n, d)`` and a small ``B: (d, k)``, in ``A``'s dtype
    (``float32`` or ``float64``); each row has the same bits however ``A`` is batched and
    whatever the thread count."""
    A = np.ascontiguousarray(A)
    if A.dtype not in (np.float32, np.float64):
        raise TypeError(f"rows_matmul takes float32 or float64 rows (found {A.dtype})")
    return _by_rows(A, np.ones(len(A), dtype=A.dtype), B, A.dtype)


def quantise_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(q: (n, M) int16, scale: (n,) float32)`` with ``rows[i] ~= scale[i] * q[i]`` (one
    scale per row: ``max |rows[i]| / 32767``, so each entry is within ``scale[i] / 2``)."""
    rows = np.asarray(rows, dtype=np.float32)
    peak = np.abs(rows).max(-1) if rows.size else np.zeros(rows.shape[:-1], np.float32)
    scale = np.where(peak > 0, peak / np.float32(32767), np.float32(1)).astype(np.float32)
    q = np.rint(rows / scale[..., None])
    return np.clip(q, -32767, 32767).astype(np.int16), scale


def quantised_matmul(Q: np.ndarray, scale: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``(scale[:, None] * Q) @ B: (n, k)`` float32 for int16 rows ``Q: (n, d)`` (from
    :func:`quantise_rows`) and a small float32 ``B: (d, k)``, reading ``Q`` as it is (half
    the bytes of float32 rows); the same bits however ``Q`` is batched, as
    :func:`rows_matmul`."""
    Q = np.ascontiguousarray(Q)
    if Q.dtype != np.int16 or scale.shape != Q.shape[:1]:
        raise TypeError(f"quantised_matmul takes int16 rows (n, d) and one scale per row "
                        f"(found {Q.dtype} {Q.shape} and scale {scale.shape})")
    return _by_rows(Q, np.ascontiguousarray(scale, dtype=np.float32),
                    np.asarray(B, dtype=np.float32), np.float32)


def _by_rows(A: np.ndarray, scale: np.ndarray, B: np.ndarray, dtype) -> np.ndarray:
    """``(scale[:, None] * A) @ B`` in ``dtype`` by :func:`_rows_product` over contiguous
    row ranges, one per torch thread; ``B`` transposed and padded with zero columns to a
    multiple of :data:`COLUMNS`."""
    if A.ndim != 2 or B.ndim != 2 or A.shape[1] != B.shape[0]:
        raise ValueError(f"a rows product needs A: (n, d) and B: (d, k) (found {A.shape} "
                         f"and {B.shape})")
    n, k = len(A), B.shape[1]
    padded = -(-k // COLUMNS) * COLUMNS
    B_t = np.zeros((padded, B.shape[0]), dtype=dtype)
    B_t[:k] = B.T
    out = np.empty((n, padded), dtype=dtype)
    over_ranges(lambda lo, hi: _rows_product(A, scale, B_t, out, lo, hi), n, THREADED_ROWS)
    return out if padded == k else np.ascontiguousarray(out[:, :k])


@numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def _rows_product(A: np.ndarray, scale: np.ndarray, B_t: np.ndarray, out: np.ndarray,
                  lo: int, hi: int) -> None:  # pragma: no cover
    """``out[lo:hi] = (scale[:, None] * A)[lo:hi] @ B_t.T``, summed in ``out``'s dtype
    (int16 rows are read as float32; a scale of 1 leaves float rows' sums as they are),
    four rows (the last ones repeated to fill the four) by three columns per pass over the
    rows; each row's sums run the same instructions whichever rows it is grouped with."""
    d = A.shape[1]
    zero = np.zeros(1, dtype=out.dtype)[0]
    for i in range(lo, hi, 4):
        i1, i2, i3 = min(i + 1, hi - 1), min(i + 2, hi - 1), min(i + 3, hi - 1)
        for c in range(0, B_t.shape[0], 3):
            s00 = s01 = s02 = s10 = s11 = s12 = s20 = s21 = s22 = s30 = s31 = s32 = zero
            for j in range(d):
                b0, b1, b2 = B_t[c, j], B_t[c + 1, j], B_t[c + 2, j]
                a = A[i, j]
                s00 += a * b0
                s01 += a * b1
                s02 += a * b2
                a = A[i1, j]
                s10 += a * b0
                s11 += a * b1
                s12 += a * b2
                a = A[i2, j]
                s20 += a * b0
                s21 += a * b1
                s22 += a * b2
                a = A[i3, j]
                s30 += a * b0
                s31 += a * b1
                s32 += a * b2
            a0, a1, a2, a3 = scale[i], scale[i1], scale[i2], scale[i3]
            out[i, c], out[i, c + 1], out[i, c + 2] = s00 * a0, s01 * a0, s02 * a0
            out[i1, c], out[i1, c + 1], out[i1, c + 2] = s10 * a1, s11 * a1, s12 * a1
            out[i2, c], out[i2, c + 1], out[i2, c + 2] = s20 * a2, s21 * a2, s22 * a2
            out[i3, c], out[i3, c + 1], out[i3, c + 2] = s30 * a3, s31 * a3, s32 * a3

