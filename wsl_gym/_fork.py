"""Processes started from the library, however the caller was started.

A process forked from one that already ran torch is made usable: one intra-op thread.

Gymnasium's ``AsyncVectorEnv`` forks its workers (the default context on Linux) after
making a dummy env in the parent, so torch has already run OpenMP parallel regions there.
GNU libgomp, torch's OpenMP, keeps its thread team across a fork but not the threads: the
child's next parallel region (the first ``load_state_dict`` of the feature extractor)
waits forever in ``gomp_team_barrier_wait_end`` for workers that do not exist. With one
thread every region runs inline, as in torch's own DataLoader workers after a fork. A
parent with no other thread at the fork (a forkserver) has no team to lose, so its
children keep torch's thread count.

Spawned and forkserver workers re-run the caller's ``__main__`` script before they work:
:func:`main_not_reimported` hides it while workers start, for workers whose work is
importable by module.

A forkserver (one per process, started with its first worker) forks each worker from
itself: :func:`forkserver_context` has it import the workers' modules once, so that its
workers start with them imported (torch, SB3 and the env: ~5 s a worker here), and a
second pool in the same process starts at once. It imports them and forks, never running
torch, so it has no team to lose either; its other threads (the BLAS libraries' pools)
only make its workers start on one torch thread, which the library's workers then set.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from multiprocessing.context import ForkServerContext
from pathlib import Path

_registered = False
_threaded_parent = True


def _threads() -> int:
    """Threads of this process (Linux), or 2 (assume some) where that cannot be read."""
    try:
        return len(os.listdir(Path("/proc/self/task")))
    except OSError:
        return 2


def _before_fork() -> None:
    global _threaded_parent
    _threaded_parent = _threads() > 1


def _after_fork_in_child() -> None:
    """Run torch (and its MKL) on one thread when the parent had threads and torch loaded."""
    torch = sys.modules.get("torch")
    if _threaded_parent and torch is not None and hasattr(torch, "set_num_threads"):
        torch.set_num_threads(1)


def register() -> None:
    """Install the fork handlers once per process (a second import adds none)."""
    global _registered
    if not _registered:
        os.register_at_fork(before=_before_fork, after_in_child=_after_fork_in_child)
        _registered = True


@contextmanager
def main_not_reimported() -> Iterator[None]:
    """While processes started in the block (spawn, forkserver) are prepared, the
    caller's ``__main__`` has no ``__file__`` nor ``__spec__``, so they do not re-run it:
    a script without an ``if __name__ == "__main__"`` guard would run again in each
    worker (whose own pool then refuses to start) and ``python -`` fails on its
    ``<stdin>``, which is no file. The workers' functions must be importable by module
    (or pickled by value, as SB3's workers are)."""
    main = sys.modules.get("__main__")
    if main is None:
        yield
        return
    hidden = {k: main.__dict__[k] for k in ("__file__", "__spec__") if k in main.__dict__}
    main.__dict__.pop("__file__", None)
    main.__spec__ = None  # multiprocessing reads it unguarded
    try:
        yield
    finally:
        main.__dict__.update(hidden)


def forkserver_context(*modules: str) -> ForkServerContext:
    """The forkserver context, its server importing ``modules`` before it forks a worker
    (module docstring); a server this process started before keeps what it imported."""
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(modules))
    return context
