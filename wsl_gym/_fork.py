"""Make a process forked from one that already ran torch usable: one intra-op thread.

Gymnasium's ``AsyncVectorEnv`` forks its workers (the default context on Linux) after
making a dummy env in the parent, so torch has already run OpenMP parallel regions there.
GNU libgomp, torch's OpenMP, keeps its thread team across a fork but not the threads: the
child's next parallel region (the first ``load_state_dict`` of the feature extractor)
waits forever in ``gomp_team_barrier_wait_end`` for workers that do not exist. With one
thread every region runs inline, as in torch's own DataLoader workers after a fork. A
parent with no other thread at the fork (a forkserver) has no team to lose, so its
children keep torch's thread count.
"""

from __future__ import annotations

import os
import sys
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
