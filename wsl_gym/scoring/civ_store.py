"""One memory-mapped store of CIV's stitched images' scoring rows per (scenario, basis).

A store is one file, ``<cache_dir>/rows-<basis fingerprint>-<kind>/slots``: a 4 KiB header
(JSON: the layout) and fixed-size slots, one stitched image each. A slot holds a 64-byte
header (a sequence number, the time it was last used, the RoI count, a checksum of the
payload, the image's 32-character key) and its payload: RoI boxes ``(P, 4)`` float32,
its kernel rows ``(P, M)``, one scale per row (float32) and refinement features ``(P, r)``.
The slot headers are the index: a process reads them all when it opens the store (one
strided read). The file header also counts the slots in use and keeps a journal of the
last :data:`JOURNAL` slots written, so that a process learns what the others wrote by
reading those slots' headers, not all of them (a whole read of a 23,000-slot store's
headers took ~10 ms a write; a store with no count yet is read whole once and counted).

``kind`` is :data:`ROWS_KINDS`: ``"float32"`` keeps the raw kernel rows ``K`` and float32
refinement features (CIV's exact path: the same bits as rows computed in memory, scored
``K alpha``); ``"int16"`` keeps the whitened rows ``Phi = K T^-1`` quantised per row
(``Phi_i ~= scale_i * q_i``, ``q_i`` int16, ``scale_i = max |Phi_i| / 32767``) and float16
refinement features, scored ``scale_i * (q_i . beta_c)`` by a compiled loop reading the
mapped file directly (whitened rows have norm <= 1, so the rounding moves a top score
by up to 5.6e-4 on large-shift: ``benchmarks/civ_scoring.py`` counts the verdicts it
changes). Its slot is 0.76 MB at P = 300, M = 1,000, r = 256 (float32: 1.52 MB).

**Several processes** share a store: writers take ``slots.lock`` (an ``flock``) for the
whole write; a slot is written under a sequence lock (its number odd while it is written,
even after), so a reader copying or scoring a slot that is being overwritten sees the
number change and drops what it read. A reader never takes the lock; every process with
the store open holds ``slots.inuse`` (:class:`~wsl_gym._io.InUse`), so that the scenario's
cache evictor (:mod:`wsl_gym.cache`) leaves it alone. **Bounded**: a store holds
at most ``capacity`` bytes of slots; past it, a new image takes the least recently used
slot. The file grows by :data:`GROW_SLOTS` slots at a time, its disk space reserved first
(``posix_fallocate``): a full disk is an ``OSError`` naming the store and its bound, never
a half-written slot. **Damage** is detected, never scored: a file whose header is not a
store's, or whose size is not a whole number of slots, is an error naming it; a slot whose
checksum does not match (checked the first time a process reads that version of it) is
named in a warning and treated as missing (made again).
"""

from __future__ import annotations

import json
import mmap
import os
import time
import warnings
from pathlib import Path

import numba
import numpy as np

from wsl_gym._io import InUse, file_lock
from wsl_gym.cache import cache_budget, gigabytes, seed_bytes
from wsl_gym.detector.rows import quantise_rows

__all__ = ["ROWS_KINDS", "RowsStore", "header_layout", "quantise_rows", "quantised_scores"]

ROWS_KINDS = ("float32", "int16")
CIV_CACHE_BUDGET = "WSL_GYM_CIV_CACHE_GB"
MAGIC = b"wsl-gym CIV rows store v2\n"
OLD_MAGICS = (b"wsl-gym CIV rows store v1\n",)  # other checksums
FILE_HEADER = 4096
SLOT_HEADER = 64
GROW_SLOTS = 32
MIN_SLOTS = 64
"""Slots a store may always hold, whatever its bound (a bound below it is raised to it)."""
KEY_BYTES = 32
_SEQ, _STAMP, _COUNT, _SUM, _KEY = 0, 8, 16, 24, 32  # offsets in a slot header
_TALLY = 1024
"""Where the file header's counts start (the JSON layout ends before): a mark, the slots
in use (always a prefix: a write takes the first free slot), the writes so far and the
journal, the slots of the last :data:`JOURNAL` writes (write ``w`` at ``w % JOURNAL``)."""
_TALLY_MARK = 0x43495620746C6C79
JOURNAL = (FILE_HEADER - _TALLY - 24) // 8
EVICT_BATCH = 64
"""Least recently used slots found per read of every slot's time stamp (a write that
evicts takes the next of them still unused since)."""


@numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def _qdot(Q: np.ndarray, scale: np.ndarray, b: np.ndarray, out: np.ndarray
          ) -> None:  # pragma: no cover
    for i in range(Q.shape[0]):
        s = np.float32(0.0)
        for j in range(Q.shape[1]):
            s += np.float32(Q[i, j]) * b[j]
        out[i] = s * scale[i]


def quantised_scores(q: np.ndarray, scale: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """``scale[i] * (q[i] . beta)``: ``(n,)`` float32 scores of int16 rows ``q: (n, M)``
    against one column ``beta: (M,)`` (the same bits however the rows are batched)."""
    out = np.empty(len(q), dtype=np.float32)
    _qdot(q, scale, np.ascontiguousarray(beta, dtype=np.float32), out)
    return out


@numba.njit(cache=True, nogil=True)
def _checksum(words: np.ndarray) -> np.uint64:  # pragma: no cover
    """A Fletcher-style sum of 64-bit words in four interleaved lanes (each lane's running
    sum and the sum of its running sums, so that a changed or moved word changes it),
    the lanes mixed with distinct odd weights: it runs at the speed of reading the words
    (a slot's 1.5 MB in ~0.04 ms; one serial position-weighted chain took ~0.24 ms)."""
    n = words.shape[0] // 4 * 4
    a0 = a1 = a2 = a3 = b0 = b1 = b2 = b3 = np.uint64(0)
    for i in range(0, n, 4):
        a0 += words[i]
        a1 += words[i + 1]
        a2 += words[i + 2]
        a3 += words[i + 3]
        b0 += a0
        b1 += a1
        b2 += a2
        b3 += a3
    for i in range(n, words.shape[0]):
        a0 += words[i]
        b0 += a0
    a = a0 + a1 * np.uint64(3) + a2 * np.uint64(5) + a3 * np.uint64(7)
    b = b0 * np.uint64(11) + b1 * np.uint64(13) + b2 * np.uint64(17) + b3 * np.uint64(19)
    return _mix(a) ^ _mix(b + np.uint64(0x9E3779B97F4A7C15))


@numba.njit(cache=True, nogil=True)
def _mix(z: np.uint64) -> np.uint64:  # pragma: no cover
    """SplitMix64's finaliser: a bijection whose every output bit depends on every input
    bit (a sum that changed only in its top bit changes the checksum everywhere)."""
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def civ_bound(cache_dir: Path | None) -> int:
    """The disk bound of the scenario's CIV cache in ``cache_dir``
    (``SCENARIO/features/civ``): ``WSL_GYM_CIV_CACHE_GB`` (8) at most, and no more than
    what the scenario's seed caches in use (by this process or another) leave of the bound
    on all its regenerable caches, ``WSL_GYM_CACHE_GB`` (10; :mod:`wsl_gym.cache`), as
    they are when CIV opens it. Idle seeds (a benchmark's earlier trials) do not count:
    the next eviction frees them first, being the least recently used."""
    own = _bound_bytes()
    if cache_dir is None:
        return own
    return max(0, min(own, cache_budget() - seed_bytes(Path(cache_dir).parent, in_use=True)))


def _bound_bytes() -> int:
    """CIV's own disk bound: ``WSL_GYM_CIV_CACHE_GB`` (default 8), more than 0."""
    bound = gigabytes(CIV_CACHE_BUDGET, "8")
    if bound == 0:
        raise ValueError(f"{CIV_CACHE_BUDGET} must be > 0 (found "
                         f"{os.environ[CIV_CACHE_BUDGET]!r})")
    return bound


def header_layout(head: bytes) -> dict | None:
    """The layout (``kind``, ``P``, ``M``, ``r``, ``slot_bytes``) a store file's header
    ``head`` (its first :data:`FILE_HEADER` bytes) records; None when it records none."""
    try:
        return json.loads(head[len(MAGIC):_TALLY].rstrip(b"\0"))
    except ValueError:
        return None


class RowsStore:
    """The store of ``kind`` rows in directory ``path`` for ``P`` RoIs at most, ``M``
    centres and ``r`` refinement dims, holding at most ``capacity`` bytes of slots.
    ``get(key)`` gives a slot's arrays (views of the mapped file) and a token for
    ``valid(token)``, which says whether the slot still holds them; ``put(key, ...)``
    writes an image."""

    def __init__(self, path: str | Path, kind: str, P: int, M: int, r: int,
                 capacity: int) -> None:
        if kind not in ROWS_KINDS:
            raise ValueError(f"rows kind must be one of {ROWS_KINDS} (found {kind!r})")
        self.path, self.kind = Path(path), kind
        self.file, self._lock = self.path / "slots", self.path / "slots.lock"
        rows_dtype = np.dtype(np.float32 if kind == "float32" else np.int16)
        refine_dtype = np.dtype(np.float32 if kind == "float32" else np.float16)
        self.layout = {"kind": kind, "P": int(P), "M": int(M), "r": int(r)}
        parts = [("boxes", np.float32, (P, 4)), ("rows", rows_dtype, (P, M)),
                 ("scale", np.float32, (P,)), ("refine", refine_dtype, (P, r))]
        self._parts, offset = [], SLOT_HEADER
        for name, dtype, shape in parts:
            nbytes = int(np.dtype(dtype).itemsize * np.prod(shape))
            self._parts.append((name, np.dtype(dtype), shape, offset))
            offset += -(-nbytes // 8) * 8
        self.slot_bytes = -(-offset // 4096) * 4096
        self.layout["slot_bytes"] = self.slot_bytes
        self.capacity = capacity
        self.max_slots = max(MIN_SLOTS, capacity // self.slot_bytes)
        self._mm: mmap.mmap | None = None
        self._slots = 0
        self._index: dict[bytes, int] = {}
        self._verified: dict[int, int] = {}
        self._seen_writes = 0  # the journal's writes this process has indexed
        self._evictable: list[tuple[int, float]] = []  # (slot, its stamp then), oldest last
        self.path.mkdir(parents=True, exist_ok=True)
        # held while open: the cache evictor (wsl_gym.cache) leaves a store in use alone
        self._in_use = InUse.hold(self.path / "slots.inuse")
        with file_lock(self._lock):
            if not self.file.exists() or self.file.stat().st_size == 0:
                header = json.dumps(self.layout).encode()
                tally = np.array([_TALLY_MARK, 0, 0], np.uint64).tobytes()
                with open(self.file, "wb") as f:
                    f.write((MAGIC + header).ljust(_TALLY, b"\0")
                            + tally.ljust(FILE_HEADER - _TALLY, b"\0"))
        self._check_header()
        self._refresh(full=True)

    # --- reading ---------------------------------------------------------------------

    def _check_header(self) -> None:
        with open(self.file, "rb") as f:
            head = f.read(FILE_HEADER)
        if head.startswith(OLD_MAGICS):
            raise ValueError(f"CIV rows store {self.file} was written by an older wsl-gym "
                             "(another checksum); free it with `wsl-gym cache clear --civ` "
                             "(or delete its folder) and it is made again")
        if len(head) < FILE_HEADER or not head.startswith(MAGIC):
            raise ValueError(f"CIV rows store {self.file} is damaged (no store header); "
                             "delete its folder and it is made again")
        found = header_layout(head)
        if found != self.layout:
            raise ValueError(f"CIV rows store {self.file} has layout {found}, not "
                             f"{self.layout}; delete its folder and it is made again")

    def _tally(self) -> np.ndarray:
        """The file header's counts (:data:`_TALLY`): mark, slots in use, writes, journal."""
        return np.ndarray((3 + JOURNAL,), dtype=np.uint64, buffer=self._mm, offset=_TALLY)

    def _read_journal(self) -> None:
        """Index the slots the journal names since this process last read it (every slot,
        when more were written since than it holds)."""
        if self._mm is None:
            return
        tally = self._tally()
        seen, writes = self._seen_writes, int(tally[2])
        if writes <= seen:
            return
        slots = tally[3 + np.arange(seen, writes) % JOURNAL]  # a copy
        if writes - seen > JOURNAL or int(tally[2]) - seen > JOURNAL:  # overwritten since
            self._refresh(full=True)
        else:
            for slot in dict.fromkeys(slots.tolist()):
                key = self._key_at(slot) if slot < self._slots else b""
                if key and int(self._field(slot, _SEQ)[0]) % 2 == 0:
                    self._index[key] = slot
        self._seen_writes = writes

    def _key_at(self, slot: int) -> bytes:
        """The key in slot ``slot``'s header (``b""``: never written)."""
        base = self._base(slot) + _KEY
        return bytes(self._mm[base:base + KEY_BYTES]).rstrip(b"\0")

    def _refresh(self, full: bool = False) -> None:
        """Map the file again if it grew; index the new slots (all of them if ``full``)."""
        size = self.file.stat().st_size
        extra = size - FILE_HEADER
        if extra < 0 or extra % self.slot_bytes:
            raise ValueError(f"CIV rows store {self.file} is truncated or damaged ({size} "
                             f"bytes: not a header and whole {self.slot_bytes}-byte slots); "
                             "delete its folder and it is made again")
        slots = extra // self.slot_bytes
        if slots != self._slots or self._mm is None:
            if self._mm is not None and slots < self._slots:
                raise ValueError(f"CIV rows store {self.file} shrank while open")
            if slots:
                with open(self.file, "r+b") as f:
                    self._mm = mmap.mmap(f.fileno(), size)
            start = 0 if full else self._slots
            self._slots = slots
        else:
            start = 0 if full else slots
        if self._mm is None or start >= slots:
            return
        keys = np.ndarray((slots - start,), dtype=f"S{KEY_BYTES}", buffer=self._mm,
                          offset=FILE_HEADER + start * self.slot_bytes + _KEY,
                          strides=(self.slot_bytes,))
        seqs = self._header_view(np.uint64, _SEQ)[start:]
        if full:
            self._seen_writes = int(self._tally()[2])  # read before the headers
        whole = np.flatnonzero((seqs % 2 == 0) & (keys != b""))  # written, not being written
        self._index.update(zip(keys[whole].tolist(), (whole + start).tolist(), strict=True))

    def _header_view(self, dtype, offset: int) -> np.ndarray:
        return np.ndarray((self._slots,), dtype=dtype, buffer=self._mm,
                          offset=FILE_HEADER + offset, strides=(self.slot_bytes,))

    def _base(self, slot: int) -> int:
        return FILE_HEADER + slot * self.slot_bytes

    def _field(self, slot: int, offset: int, dtype=np.uint64) -> np.ndarray:
        return np.ndarray((1,), dtype=dtype, buffer=self._mm, offset=self._base(slot) + offset)

    def _arrays(self, slot: int, n: int) -> dict[str, np.ndarray]:
        base = self._base(slot)
        return {name: np.ndarray(shape, dtype=dtype, buffer=self._mm, offset=base + off)[:n]
                for name, dtype, shape, off in self._parts}

    def _payload_words(self, slot: int) -> np.ndarray:
        return np.ndarray(((self.slot_bytes - SLOT_HEADER) // 8,), dtype=np.uint64,
                          buffer=self._mm, offset=self._base(slot) + SLOT_HEADER)

    def __contains__(self, key: str) -> bool:
        return key.encode() in self._index

    def __len__(self) -> int:
        return len(self._index)

    def refresh(self) -> None:
        """Index what other processes wrote since (the slots the journal names)."""
        self._refresh()
        self._read_journal()

    def get(self, key: str) -> tuple[dict[str, np.ndarray], tuple[int, int]] | None:
        """The arrays of ``key`` (``boxes``, ``rows``, ``scale``, ``refine``: views of the
        file, valid while ``valid(token)``) and the token; None when it is not here."""
        k = key.encode()
        slot = self._index.get(k)
        if slot is None:
            return None
        seq = int(self._field(slot, _SEQ)[0])
        if seq % 2 or self._key_at(slot) != k:
            self._index.pop(k, None)  # overwritten since we looked
            return None
        n = int(self._field(slot, _COUNT)[0])
        if self._verified.get(slot) != seq:
            if int(_checksum(self._payload_words(slot))) != int(self._field(slot, _SUM)[0]):
                if int(self._field(slot, _SEQ)[0]) != seq:
                    return None  # being overwritten: the sum is of a slot in the making
                warnings.warn(f"CIV rows store {self.file}: slot {slot} ({key}) is damaged "
                              "(checksum mismatch); it is not used and will be made again",
                              RuntimeWarning, stacklevel=2)
                self._index.pop(k, None)
                return None
            self._verified[slot] = seq
        self._field(slot, _STAMP, np.float64)[0] = time.time()
        return self._arrays(slot, n), (slot, seq)

    def _intact(self, slot: int) -> bool:
        seq = int(self._field(slot, _SEQ)[0])
        if self._verified.get(slot) == seq:
            return True
        ok = int(_checksum(self._payload_words(slot))) == int(self._field(slot, _SUM)[0])
        if ok:
            self._verified[slot] = seq
        return ok

    def valid(self, token: tuple[int, int]) -> bool:
        """Whether the slot of ``token`` (from :meth:`get`) was not overwritten since."""
        slot, seq = token
        return int(self._field(slot, _SEQ)[0]) == seq

    # --- writing ---------------------------------------------------------------------

    def put(self, key: str, boxes: np.ndarray, rows: np.ndarray, scale: np.ndarray,
            refine: np.ndarray) -> None:
        """Write an image's arrays (``n <= P`` RoIs) into a free slot, or the least
        recently used one when the store is full; nothing when ``key`` is here already."""
        k = key.encode()
        if len(k) != KEY_BYTES:
            raise ValueError(f"a store key is {KEY_BYTES} characters (found {key!r})")
        n = len(boxes)
        if n > self.layout["P"]:
            raise ValueError(f"{n} RoIs do not fit a slot of {self.layout['P']}")
        with file_lock(self._lock):
            self.refresh()
            used = self._used_slots()
            slot = self._index.get(k)
            if slot is not None and self._intact(slot):
                return
            if slot is not None:  # here but damaged: made again in its slot
                pass
            elif used < self._slots:
                slot = used
            elif self._slots < self.max_slots:
                slot = self._slots
                self._grow(min(GROW_SLOTS, self.max_slots - self._slots))
            else:
                slot = self._least_recently_used()
            self._write(slot, k, n, boxes, rows, scale, refine)
            tally = self._tally()
            writes = int(tally[2])
            tally[3 + writes % JOURNAL] = slot
            tally[1] = max(used, slot + 1)
            tally[2] = writes + 1

    def _used_slots(self) -> int:
        """Slots in use (a prefix): the file header's count; a store written before it
        counted them is read whole once and counted (under the lock)."""
        if self._mm is None:
            return 0
        tally = self._tally()
        if int(tally[0]) != _TALLY_MARK:  # its writes and journal: zeros, or this code's
            self._refresh(full=True)
            tally[1] = 1 + max(self._index.values(), default=-1)
            tally[0] = _TALLY_MARK
        return int(tally[1])

    def _least_recently_used(self) -> int:
        """The slot least recently used, for a write into a full store: the next of the
        :data:`EVICT_BATCH` oldest found by the last read of every stamp whose stamp has
        not moved since (a slot used since is no longer among the oldest), else a new
        read (under the lock)."""
        while self._evictable:
            slot, stamp = self._evictable.pop()
            if self._field(slot, _STAMP, np.float64)[0] == stamp:
                return slot
        stamps = self._header_view(np.float64, _STAMP).copy()
        n = min(EVICT_BATCH, len(stamps))
        oldest = np.argpartition(stamps, n - 1)[:n]
        oldest = oldest[np.lexsort((oldest, stamps[oldest]))]  # by stamp, then slot
        self._evictable = [(int(s), float(stamps[s])) for s in oldest[:0:-1]]
        return int(oldest[0])

    def _grow(self, slots: int) -> None:
        size = FILE_HEADER + (self._slots + slots) * self.slot_bytes
        fd = os.open(self.file, os.O_RDWR)
        try:
            os.posix_fallocate(fd, 0, size)
        except OSError as error:
            raise OSError(error.errno, f"CIV rows store {self.file} cannot grow to {size} "
                          f"bytes ({error.strerror}); its bound is {self.capacity} bytes "
                          f"(WSL_GYM_CIV_CACHE_GB): free disk space or lower the bound"
                          ) from None
        finally:
            os.close(fd)
        self._refresh()

    def _write(self, slot: int, k: bytes, n: int, boxes, rows, scale, refine) -> None:
        old = int(self._field(slot, _SEQ)[0])
        self._index.pop(self._key_at(slot), None)
        seq = old + 1 + (old % 2)  # odd: being written
        self._field(slot, _SEQ)[0] = seq
        arrays = self._arrays(slot, self.layout["P"])
        for name, value in (("boxes", boxes), ("rows", rows), ("scale", scale),
                            ("refine", refine)):
            arrays[name][:n] = value
            arrays[name][n:] = 0
        self._field(slot, _COUNT)[0] = n
        self._field(slot, _SUM)[0] = _checksum(self._payload_words(slot))
        self._field(slot, _STAMP, np.float64)[0] = time.time()
        self._mm[self._base(slot) + _KEY:self._base(slot) + _KEY + KEY_BYTES] = k
        self._field(slot, _SEQ)[0] = seq + 1
        self._index[k] = slot
        self._verified[slot] = seq + 1

    def nbytes(self) -> int:
        """Bytes of the store's file."""
        return self.file.stat().st_size
