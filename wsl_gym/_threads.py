"""Threads of the package: numpy's BLAS on one thread, and compiled loops split over
torch's thread count (``torch.set_num_threads``), the one knob.

With both numpy's OpenBLAS and torch's OpenMP on 2 threads, each pool's threads spin after
its calls while the other's run: on this 2-core machine adding one queried frame and
retraining took 105 ms, against 20 ms with OpenBLAS on one thread (and its small per-frame
products run faster alone, 0.14 ms). :func:`single_threaded_numpy_blas` is called once when
``wsl_gym`` is imported; a user who wants numpy's BLAS threads back can raise them with
``threadpoolctl`` afterwards.

The compiled loops (numba, ``nogil``) of the large per-row work (class scores, box
refinement, NMS of many frames) run over contiguous ranges (:func:`over_ranges`) on
threads kept for the process: starting a thread per call cost ~6% of a warm full-action
env step, which makes several such calls. A forked child drops its parent's threads (they
do not exist there) and starts its own on its first call. Each row's result does not
depend on the range it fell in.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import numpy as np
import torch
from threadpoolctl import ThreadpoolController

__all__ = ["over_ranges", "single_threaded_numpy_blas"]

T = TypeVar("T")
_ranges = threading.local()
_pool: ThreadPoolExecutor | None = None
_pool_size = 0
_pool_lock = threading.Lock()


def _workers(n: int) -> ThreadPoolExecutor:
    """The process's threads for ranges, at least ``n`` of them (more made when asked).
    A smaller pool is dropped, not shut down: a caller in another thread may be about to
    submit to it; its threads end once no one holds it."""
    global _pool, _pool_size
    with _pool_lock:
        if _pool is None or _pool_size < n:
            _pool, _pool_size = ThreadPoolExecutor(n, thread_name_prefix="wsl-gym-ranges"), n
        return _pool


def _forget_workers() -> None:
    """In a forked child: the parent's threads are not there, so make new ones."""
    global _pool, _pool_size, _pool_lock
    _pool, _pool_size, _pool_lock = None, 0, threading.Lock()


os.register_at_fork(after_in_child=_forget_workers)


def single_threaded_numpy_blas() -> None:
    """Limit the OpenBLAS that numpy (and scipy) loaded to one thread."""
    ThreadpoolController().select(internal_api="openblas").limit(limits=1)


def over_ranges(fn: Callable[[int, int], T], n: int, min_rows: int) -> list[T]:
    """``[fn(lo, hi), ...]`` over contiguous ranges covering ``0..n`` in order: one range
    per torch thread, each at least ``min_rows`` long (one range, in the calling thread,
    when ``n < 2 * min_rows``, or when called from within a range). The first range runs
    in the calling thread; an exception in any range is raised after all have finished."""
    parts = max(1, min(torch.get_num_threads(), n // max(min_rows, 1)))
    if parts == 1 or getattr(_ranges, "inside", False):
        return [fn(0, n)]
    bounds = np.linspace(0, n, parts + 1).astype(np.int64).tolist()
    results: list = [None] * parts
    errors: list[BaseException] = []

    def run(k: int) -> None:
        _ranges.inside = True  # ranges within a range run inline: no more threads
        try:
            results[k] = fn(bounds[k], bounds[k + 1])
        except BaseException as error:  # noqa: BLE001 - raised again in the caller
            errors.append(error)
        finally:
            _ranges.inside = False

    pool = _workers(parts - 1)
    futures = [pool.submit(run, k) for k in range(1, parts)]
    run(0)
    for f in futures:
        f.result()
    if errors:
        raise errors[0]
    return results
