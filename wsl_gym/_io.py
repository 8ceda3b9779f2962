"""Atomic file writes (a temp file beside the target, then a rename over it) and an
inter-process lock, so that processes making the same cache at once wait for each other
instead of deleting each other's work. A write that finds the disk full raises
:class:`CacheFullError` and leaves the target as it was."""

from __future__ import annotations

import errno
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


FULL_DISK = (errno.ENOSPC, errno.EDQUOT)
"""The errnos of a write that found no room: the disk or the user's quota is full."""


class CacheFullError(OSError):
    """A file could not be written for lack of space (``ENOSPC``, ``EDQUOT``); the message
    names the file, the bytes it needed and how to make room. The target is left as it
    was before the write, and no temp file remains."""

    def __init__(self, path: Path, needed: int, error: OSError) -> None:
        super().__init__(error.errno, (
            f"no space left to write {path} ({needed:,} bytes needed: {error.strerror}); "
            f"free space with `wsl-gym cache clear --all` (or --seeds / --civ), or set "
            f"WSL_GYM_CACHE_GB lower so that fewer caches are kept"), str(path))


def is_full_disk(error: BaseException) -> bool:
    """Whether ``error`` says that the disk (or the quota) is full."""
    return isinstance(error, OSError) and error.errno in FULL_DISK


def _temp_beside(path: Path) -> tuple[int, str]:
    """A new temp file in ``path``'s folder (made if missing): its descriptor and name."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        return tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except FileNotFoundError:  # a cache eviction removed the folder since: make it again
        path.parent.mkdir(parents=True, exist_ok=True)
        return tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")


@contextmanager
def _written_beside(path: Path, needed: int) -> Iterator[tuple[int, str]]:
    """A new temp file beside ``path`` (its descriptor and name) for the ``with`` block to
    fill: renamed to ``path``, with the usual mode, when the block ends without an error,
    else deleted; a full disk raises :class:`CacheFullError` (``needed`` bytes)."""
    tmp = None
    try:
        fd, tmp = _temp_beside(path)
        try:
            yield fd, tmp
        finally:
            os.close(fd)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600 files; use the usual mode
        os.replace(tmp, path)
    except BaseException as error:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        if is_full_disk(error) and not isinstance(error, CacheFullError):
            raise CacheFullError(path, needed, error) from error
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` so that readers see the old file or the new one, never
    half; a full disk raises :class:`CacheFullError`."""
    path = Path(path)
    with _written_beside(path, len(data)) as (fd, _):
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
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
    the ``with`` block ends without an error (written beside it, then renamed). Its blocks
    are allocated before it is yielded: a full disk raises :class:`CacheFullError` here,
    not a ``SIGBUS`` at a write into the map."""
    path = Path(path)
    with _written_beside(path, int(np.prod(shape)) * np.dtype(dtype).itemsize) as (_, tmp):
        array = np.lib.format.open_memmap(tmp, mode="w+", dtype=dtype, shape=shape)
        _allocate(tmp)
        yield array
        array.flush()
        del array


def _allocate(path: str) -> None:
    """Reserve the disk blocks of the (sparse) file ``path``; where the file system cannot,
    its blocks are allocated as the map is written."""
    fd = os.open(path, os.O_RDWR | os.O_CLOEXEC)
    try:
        os.posix_fallocate(fd, 0, os.fstat(fd).st_size)
    except OSError as error:
        if error.errno not in (errno.EOPNOTSUPP, errno.EINVAL):
            raise
    finally:
        os.close(fd)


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


class InUse:
    """A shared ``flock`` on ``path`` (created if missing), held while this process uses
    the cache it names, so that an evictor, which takes it exclusively without waiting
    (:func:`unused`), leaves that cache alone. Any number of users hold it at once; the
    kernel drops it when its holder exits or crashes.

    One per path and process, counting its users: :meth:`hold` adds one, :meth:`release`
    takes one away, and the last lets go. It survives ``fork``: a forked child opens the
    file again and takes its own shared lock, so the cache stays in use while the parent
    or the child lives and either lets go without the other; ``exec`` closes it."""

    _held: dict[Path, InUse] = {}
    """This process's holds, by path."""

    def __init__(self, path: Path) -> None:
        self.path, self._fd, self._users = path, self._take(path), 0

    @classmethod
    def hold(cls, path: str | Path) -> InUse:
        """This process's hold on ``path``, one user more (taken if it had none: waits only
        while an evictor deletes what ``path`` names, which then is gone, to be rebuilt)."""
        path = Path(path)
        if (held := cls._held.get(path)) is None:
            held = cls._held[path] = cls(path)
        held._users += 1
        return held

    @staticmethod
    def _take(path: Path) -> int:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_SH)
        except BaseException:
            os.close(fd)
            raise
        return fd

    def release(self) -> None:
        """One user fewer; after the last, the cache may be evicted once no other process
        holds it."""
        self._users -= 1
        if self._users == 0 and InUse._held.get(self.path) is self:
            del InUse._held[self.path]
            os.close(self._fd)

    @classmethod
    def holds(cls, path: str | Path) -> bool:
        """Whether this process holds ``path`` (the same file however the path is spelt)."""
        target = Path(path).resolve()
        return any(held.resolve() == target for held in cls._held)

    @classmethod
    def _renew_in_child(cls) -> None:
        """After ``fork``: replace each inherited descriptor (whose lock the parent shares)
        by one of this process's own."""
        for hold in cls._held.values():
            os.close(hold._fd)
            hold._fd = cls._take(hold.path)


os.register_at_fork(after_in_child=InUse._renew_in_child)


@contextmanager
def unused(path: str | Path) -> Iterator[bool]:
    """Whether no other process holds :class:`InUse` (or :func:`file_lock`, or a
    :class:`Claim`) on ``path``, and if so keep it so for the ``with`` block: an evictor
    deletes the cache ``path`` names only inside it. This process's own hold does not
    count: its maps of a deleted cache stay valid, and it chose to evict."""
    path = Path(path)
    held = InUse._held.get(path)
    if held is None:
        claim = Claim.take(path)
        try:
            yield claim is not None
        finally:
            if claim is not None:
                claim.release(done=False)
        return
    try:  # turn this process's shared lock exclusive, then back
        fcntl.flock(held._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fcntl.flock(held._fd, fcntl.LOCK_SH)  # a failed conversion drops the lock on Linux
        yield False
        return
    try:
        yield True
    finally:
        fcntl.flock(held._fd, fcntl.LOCK_SH)
