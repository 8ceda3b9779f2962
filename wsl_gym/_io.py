"""Atomic file writes (a temp file beside the target, then a rename over it) and an
inter-process lock, so that processes making the same cache at once wait for each other
instead of deleting each other's work."""

from __future__ import annotations

import fcntl
import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` so that readers see the old file or the new one, never half."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600 files; use the usual mode
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_json(path: str | Path, obj: object) -> Path:
    """Write ``obj`` as indented, key-sorted JSON atomically."""
    return atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def atomic_write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Encode an RGB uint8 image as PNG and write it atomically."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError(f"cannot encode PNG for {path}")
    return atomic_write_bytes(path, buf.tobytes())


@contextmanager
def atomic_npy(path: str | Path, shape: tuple[int, ...], dtype=np.float32) -> Iterator[np.ndarray]:
    """A writable memory-mapped ``.npy`` of ``shape`` that appears at ``path`` only when
    the ``with`` block ends without an error (written beside it, then renamed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        array = np.lib.format.open_memmap(tmp, mode="w+", dtype=dtype, shape=shape)
        yield array
        array.flush()
        del array
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


_lock_fds: set[int] = set()
"""This process's open lock-file descriptors (held or waited on)."""


def _close_inherited_locks() -> None:
    """In a forked child: close the lock descriptors inherited from the parent. A flock
    belongs to the open file, which the copy shares, so a long-lived child (a vector env's
    worker) would otherwise keep the parent's lock taken after the parent let go."""
    for fd in _lock_fds:
        os.close(fd)
    _lock_fds.clear()


os.register_at_fork(after_in_child=_close_inherited_locks)


def _open_lock(path: Path) -> int:
    """A descriptor of the lock file ``path`` (created if missing), tracked for forks."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
    except OSError as error:
        raise OSError(error.errno, f"cannot open lock file {path} ({error.strerror})") from None
    _lock_fds.add(fd)
    return fd


def _close_lock(fd: int, owner: int) -> None:
    if os.getpid() == owner:  # in a child forked inside the block, fd is closed already
        _lock_fds.discard(fd)
        os.close(fd)  # the last descriptor of the file closed: the lock is released


@contextmanager
def file_lock(path: str | Path) -> Iterator[Path]:
    """Hold an exclusive ``flock`` on ``path`` (created if missing) for the ``with`` block.

    Blocks until every other holder, in this or another process, has left. The kernel drops
    the lock when its holder exits or crashes, so a killed process never leaves it taken.
    The file itself is left in place: deleting a lock file can let a second holder in.
    """
    path, owner = Path(path), os.getpid()
    fd = _open_lock(path)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield path
    finally:
        _close_lock(fd, owner)


class Claim:
    """A claim on a piece of work that several processes may want at once (the file a
    result will be written to): ``Claim.take(path)`` holds an exclusive ``flock`` on
    ``path`` without waiting, or gives None when another process (or another descriptor
    of this one) holds it. Whoever takes a claim must look for the result first (it may
    have been written since) and, once the result is written, ``release(done=True)``
    deletes the claim file: a process that waited on the deleted file finds the result
    there. A holder that crashes leaves the file, unlocked, for the next one to take."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path, self._owner = path, os.getpid()
        self._fd: int | None = fd

    @classmethod
    def take(cls, path: str | Path, wait: bool = False) -> Claim | None:
        """The claim on ``path``; None when it is held elsewhere, unless ``wait``: then
        it blocks until the holder has let go."""
        path = Path(path)
        fd = _open_lock(path)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BaseException as error:
            _close_lock(fd, os.getpid())
            if isinstance(error, BlockingIOError):
                return None
            raise
        return cls(path, fd)

    def release(self, done: bool) -> None:
        """Let go (once); ``done``: the result is written, so the claim file goes too."""
        if self._fd is None:
            return
        if done and os.getpid() == self._owner:
            self.path.unlink(missing_ok=True)
        _close_lock(self._fd, self._owner)
        self._fd = None
