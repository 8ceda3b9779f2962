"""rows_matmul: the product behind every class score, the same bits however it is batched."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wsl_gym.detector.rows import THREADED_ROWS, quantise_rows, quantised_matmul, rows_matmul


@pytest.fixture(scope="module")
def rows():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(2 * THREADED_ROWS + 201, 1000)).astype(np.float32)
    B = rng.normal(size=(1000, 12)).astype(np.float32)
    return A, B


def test_rows_matmul_is_the_product(rows):
    A, B = rows
    exact = A.astype(np.float64) @ B.astype(np.float64)
    np.testing.assert_allclose(rows_matmul(A, B), exact, rtol=0, atol=2e-4)
    A64 = A[:50].astype(np.float64)
    np.testing.assert_allclose(rows_matmul(A64, B), exact[:50], rtol=1e-12, atol=1e-10)
    assert rows_matmul(A64, B).dtype == np.float64 and rows_matmul(A, B).dtype == np.float32


def test_rows_matmul_rows_do_not_depend_on_batching_or_threads(rows):
    """Each row has the same bits alone, in any batch (odd and even starts and lengths, one
    thread's range or several) and on 1 or 2 torch threads: what makes a frame predicted
    alone equal to the same frame predicted with others, in a 1-thread worker or a 2-thread
    process."""
    A, B = rows
    reference = rows_matmul(A, B)
    before = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            for lo, hi in ((0, 1), (5, 300), (0, 377), (100, 1500), (3, THREADED_ROWS + 3),
                           (0, len(A)), (150, len(A))):
                np.testing.assert_array_equal(rows_matmul(A[lo:hi], B), reference[lo:hi])
    finally:
        torch.set_num_threads(before)
    assert rows_matmul(A[:0], B).shape == (0, 12)


def test_rows_matmul_columns_do_not_depend_on_their_neighbours(rows):
    """Column blocks of one product with several models' coefficients side by side (a
    vector env's members) equal each model's own product, also for widths that are not a
    multiple of the compiled loop's three columns."""
    A, B = rows
    rng = np.random.default_rng(1)
    other = rng.normal(size=(1000, 5)).astype(np.float32)
    both = rows_matmul(A[:999], np.concatenate([B, other, B[:, :3]], axis=1))
    np.testing.assert_array_equal(both[:, :12], rows_matmul(A[:999], B))
    np.testing.assert_array_equal(both[:, 12:17], rows_matmul(A[:999], other))
    np.testing.assert_array_equal(both[:, 17:], rows_matmul(A[:999], B[:, :3]))


def test_rows_matmul_refuses_what_it_cannot_multiply(rows):
    A, B = rows
    with pytest.raises(ValueError, match=r"A: \(n, d\) and B: \(d, k\).*\(10, 1000\).*\(999, 12\)"):
        rows_matmul(A[:10], B[:999])
    with pytest.raises(TypeError, match="float32 or float64 rows.*int64"):
        rows_matmul(np.ones((3, 1000), dtype=np.int64), B)


def test_quantised_rows_are_within_half_a_step_and_their_product_is_theirs(rows):
    """int16 rows with one scale per row: each entry within half its row's step of the
    float32 row; their product is the dense product of the dequantised rows, each row the
    same bits alone or in any batch, on 1 or 2 threads."""
    A, B = rows
    Q, scale = quantise_rows(A)
    assert Q.dtype == np.int16 and scale.dtype == np.float32 and scale.shape == (len(A),)
    dequantised = Q.astype(np.float64) * scale[:, None]
    # half a step, and float32's rounding of the division
    assert (np.abs(dequantised - A) <= scale[:, None] * 0.502).all()
    reference = quantised_matmul(Q, scale, B)
    np.testing.assert_allclose(reference, dequantised @ B.astype(np.float64), rtol=0,
                               atol=2e-4)
    before = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            for lo, hi in ((0, 1), (5, 300), (3, THREADED_ROWS + 3), (150, len(A))):
                np.testing.assert_array_equal(quantised_matmul(Q[lo:hi], scale[lo:hi], B),
                                              reference[lo:hi])
    finally:
        torch.set_num_threads(before)
    zero, zero_scale = quantise_rows(np.zeros((2, 7), np.float32))
    assert (zero == 0).all() and (zero_scale == 1).all()
    with pytest.raises(TypeError, match="int16"):
        quantised_matmul(A[:3], scale[:3], B)
