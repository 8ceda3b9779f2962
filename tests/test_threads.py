"""over_ranges: the ranges cover the rows in order, errors come back, nested calls run
inline, and a forked child (whose parent's threads are gone) runs its own."""

from __future__ import annotations

import os
import select
import threading

import pytest
import torch

from wsl_gym._threads import over_ranges


@pytest.fixture
def two_threads(torch_threads):
    torch_threads(2)


def test_ranges_cover_the_rows_in_order_on_two_threads(two_threads):
    seen = []
    parts = over_ranges(lambda lo, hi: (seen.append(threading.get_ident()), list(range(lo, hi)))[1],
                        10, 2)
    assert [x for part in parts for x in part] == list(range(10))
    assert len(parts) == 2 and len(set(seen)) == 2  # the second range ran on another thread
    assert over_ranges(lambda lo, hi: (lo, hi), 3, 2) == [(0, 3)]  # too few rows: one range


def test_an_error_in_a_range_is_raised_and_nested_calls_run_inline(two_threads):
    def fail(lo, hi):
        if lo > 0:
            raise KeyError("second range")
        return lo

    with pytest.raises(KeyError, match="second range"):
        over_ranges(fail, 10, 2)
    nested = over_ranges(lambda lo, hi: over_ranges(lambda a, b: (a, b), 10, 2), 10, 2)
    assert nested == [[(0, 10)], [(0, 10)]]


def test_a_forked_child_runs_ranges_on_threads_of_its_own(two_threads):
    over_ranges(lambda lo, hi: hi - lo, 10, 2)  # the parent's threads exist
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: its answer, or nothing if it hangs (the parent times out)
        try:
            torch.set_num_threads(2)
            os.write(write, repr(over_ranges(lambda lo, hi: hi - lo, 10, 2)).encode())
        finally:
            os._exit(0)
    os.close(write)
    try:
        ready, _, _ = select.select([read], [], [], 60)
        assert ready, "the forked child's over_ranges hung"
        assert os.read(read, 100) == b"[5, 5]"
    finally:
        os.close(read)
        if not ready:
            os.kill(pid, 9)
        os.waitpid(pid, 0)
