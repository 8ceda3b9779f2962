"""The regenerable caches under a scenario folder, listed, bounded and cleared together.

A scenario's ``features/`` folder holds its prepared features (kept: never evicted), and
caches that any run can make again: per detector seed, ``seed-detector-<key>.pkl`` and the
seed's kernel rows ``seed-detector-<key>.<split>.*.npy``; and everything CIV writes under
``features/civ/``, whatever its files are (stitched images, ``rows-<fingerprint>/``
folders, a memory-mapped store). :func:`scan` lists them as :class:`CacheEntry` units,
each evicted whole: a seed; a top-level CIV folder; the CIV files sharing a name up to
their first dot.

:func:`enforce` keeps a scenario's caches within ``$WSL_GYM_CACHE_GB`` GB (10) together,
least recently used first out. Last use is a file's mtime, which a user sets when it
opens a cache (``os.utime``), or its atime when later (readers that do not touch: with
``relatime`` the atime moves at most once a day, so it is only a coarse hint). A cache a
process uses holds :class:`~wsl_gym._io.InUse` on its ``.inuse`` file, and one being made
holds its ``.lock`` files: the evictor takes those without waiting (:func:`unused`) and
skips what it cannot take. Temp files (writes in progress) and lock files are never
touched. The older ``$WSL_GYM_SEED_CACHE_GB`` stays, a narrower bound on a scenario's
seeds other than the one in use (``wsl_gym.envs.assets.prune_seed_caches``).
"""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Iterable
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

from wsl_gym._io import InUse, file_lock, unused

__all__ = ["CACHE_BUDGET", "CacheEntry", "cache_budget", "clear", "enforce", "evict",
           "format_size", "gigabytes", "scan", "scan_features", "seed_bytes"]

CACHE_BUDGET = "WSL_GYM_CACHE_GB"
CIV_DIR = "civ"
WANTED_DIR = "wanted"
"""In ``civ/``: the stitched images processes ask others to extract
(:mod:`wsl_gym.scoring.civ_wanted`); not a cache."""
EVICT_LOCK = ".cache-evict.lock"
"""Held in ``features/`` while evicting, so that two evictors do not count twice."""
_SEED_FILE = re.compile(r"seed-detector-([0-9a-f]{16})\.(.+)$")
_LOCKS = (".lock", ".inuse", ".claim")


@dataclass
class CacheEntry:
    """One cache of a scenario, deleted as a unit: ``kind`` is ``"seed"``, ``"civ-images"``
    (stitched images' files), ``"civ-rows"`` (a ``rows-<fingerprint>/`` folder), ``"civ"``
    (another CIV store) or ``"features"`` (kept); ``paths`` are deleted in their order,
    after every one of ``locks`` is taken; ``last_used`` is in seconds since the epoch."""

    scenario: Path
    kind: str
    key: str
    paths: list[Path]
    locks: list[Path]
    size: int
    last_used: float

    @property
    def regenerable(self) -> bool:
        """Whether a run can make it again (everything but the prepared features)."""
        return self.kind != "features"

    def describe(self) -> str:
        """What it is, for ``wsl-gym cache list``."""
        if self.kind == "seed":
            splits = sorted({m.group(2).split(".")[0] for p in self.paths
                             if (m := _SEED_FILE.match(p.name)) and p.suffix == ".npy"})
            has_detector = any(p.suffix == ".pkl" for p in self.paths)
            parts = (["detector"] if has_detector else []) + (
                [f"kernel rows ({', '.join(splits)})"] if splits else [])
            return f"seed {self.key}: {' + '.join(parts)}"
        if self.kind == "civ-rows":
            return f"CIV rows {self.key.removeprefix('rows-')}"
        if self.kind == "civ-images":
            return "CIV stitched images"
        if self.kind == "civ":
            return f"CIV {self.key}"
        return "features (kept)"


def cache_budget() -> int:
    """Bytes of regenerable caches a scenario keeps: ``$WSL_GYM_CACHE_GB`` GB (10)."""
    return gigabytes(CACHE_BUDGET, "10")


def gigabytes(variable: str, default: str) -> int:
    """The bytes of the environment variable ``variable``, a number of GB (``default``)."""
    text = os.environ.get(variable, default)
    try:
        gb = float(text)
    except ValueError:
        gb = -1.0
    if not 0 <= gb < float("inf"):
        raise ValueError(f"{variable} must be a number of GB >= 0 (found {text!r})")
    return int(gb * 1e9)


def seed_bytes(features: Path, in_use: bool = False) -> int:
    """Bytes of the seed caches (detectors and their kernel rows) in the scenario folder
    ``features/`` (0 when there is none); unlike :func:`scan_features`, CIV's files are
    not looked at. ``in_use``: only those a running process (this one included) holds or
    writes; the others are the least recently used an eviction frees first."""
    entries = _seed_entries(features) if features.is_dir() else []
    return sum(entry.size for entry in entries if not in_use or _held(entry))


def _held(entry: CacheEntry) -> bool:
    """Whether a process, this one included, holds or writes ``entry`` (one of its locks)."""
    if any(InUse.holds(lock) for lock in entry.locks):
        return True
    with ExitStack() as stack:
        return not all(stack.enter_context(unused(lock)) for lock in entry.locks)


def format_size(size: float) -> str:
    """``size`` bytes in decimal units: ``3.2 GB``."""
    if size < 1000:
        return f"{size:.0f} B"
    for unit in ("kB", "MB"):
        size /= 1000
        if size < 1000:
            return f"{size:.1f} {unit}"
    return f"{size / 1000:.1f} GB"


def _is_lock(name: str) -> bool:
    """A lock, claim or in-use marker: taken, never deleted (that could let a second holder in)."""
    return name == "lock" or name.endswith(_LOCKS)


def _is_data(name: str) -> bool:
    """A cache's data file: not a lock, nor a temp file being written."""
    return not (_is_lock(name) or (name.startswith(".") and name.endswith(".tmp")))


def _stats(paths: Iterable[Path]) -> tuple[int, float]:
    """Total bytes and last use (latest mtime or atime) of the files ``paths`` (folders
    walked); files deleted meanwhile count nothing."""
    size, used = 0, 0.0
    for path in paths:
        for file in path.rglob("*") if path.is_dir() else [path]:
            try:
                st = file.stat()
            except FileNotFoundError:
                continue
            if file.is_file() and _is_data(file.name):
                size += st.st_size
                used = max(used, st.st_mtime, st.st_atime)
    return size, used


def scan(scenario: Path) -> list[CacheEntry]:
    """The caches of the scenario folder ``scenario``: its seeds, its CIV units, and its
    prepared features (one entry, kept); none when it has no ``features/``."""
    return scan_features(Path(scenario) / "features")


def scan_features(features: Path) -> list[CacheEntry]:
    """:func:`scan` of the scenario whose ``features/`` folder is ``features``."""
    if not features.is_dir():
        return []
    scenario = features.parent
    kept = [path for path in features.iterdir() if not _SEED_FILE.match(path.name)
            and path.name != CIV_DIR and (path.is_dir() or _is_data(path.name))]
    entries = _seed_entries(features) + _civ_entries(scenario, features / CIV_DIR)
    if kept:
        entries.append(CacheEntry(scenario, "features", "features", kept, [], *_stats(kept)))
    return entries


def _seed_entries(features: Path) -> list[CacheEntry]:
    """The seed caches of the scenario folder ``features/``, one entry per seed."""
    seeds: dict[str, list[Path]] = {}
    for path in features.iterdir():
        if match := _SEED_FILE.match(path.name):
            seeds.setdefault(match.group(1), []).append(path)
    entries = []
    for key, paths in seeds.items():
        data = [p for p in paths if _is_data(p.name)]
        if data:
            # the detector first: a seed whose pickle is gone is absent, and is fitted
            # again, the same; then each split's kernel rows, whose file marks them there
            data.sort(key=lambda p: (p.suffix != ".pkl", ".kernel" not in p.name))
            locks = sorted({p for p in paths if p.suffix == ".lock"}
                           | {features / f"seed-detector-{key}.inuse"})
            entries.append(CacheEntry(features.parent, "seed", key, data, locks,
                                      *_stats(data)))
    return entries


def _civ_entries(scenario: Path, civ: Path) -> list[CacheEntry]:
    """Everything CIV writes under ``civ``: each top-level folder a unit, and the files
    sharing a name up to its first dot another."""
    if not civ.is_dir():
        return []
    groups: dict[str, list[Path]] = {}
    entries = []
    for path in civ.iterdir():
        if path.name == WANTED_DIR:
            continue
        if path.is_dir():  # a store: its writers' locks taken before it goes
            kind = "civ-rows" if path.name.startswith("rows-") else "civ"
            locks = sorted(p for p in path.iterdir() if _is_lock(p.name))
            entries.append(CacheEntry(scenario, kind, path.name, [path], locks,
                                      *_stats([path])))
        elif _is_data(path.name):
            groups.setdefault(path.name.split(".")[0], []).append(path)
    entries += [CacheEntry(scenario, "civ-images", key, paths, [], *_stats(paths))
                for key, paths in groups.items()]
    return entries


def _delete(entry: CacheEntry) -> bool:
    """Delete ``entry`` unless another process uses or makes it (one of its locks held);
    returns whether it went. Files a process has open or mapped stay readable there."""
    with ExitStack() as stack:
        if not all(stack.enter_context(unused(lock)) for lock in entry.locks):
            return False
        for path in entry.paths:
            if path.is_dir():
                _delete_folder(path)
            else:
                path.unlink(missing_ok=True)
    return True


def _delete_folder(folder: Path) -> None:
    """Delete the data files of ``folder``, then the folders left empty: locks stay, and a
    file being written there (a temp file) is left, with its folder, for its rename."""
    for root, _, files in os.walk(folder, topdown=False):
        for name in files:
            if _is_data(name):
                Path(root, name).unlink(missing_ok=True)
        try:
            os.rmdir(root)
        except OSError:
            pass  # not empty: a write in progress, or a claim file


def evict(entries: list[CacheEntry], budget: int, keep: Iterable[CacheEntry] = ()
          ) -> list[CacheEntry]:
    """Delete the least recently used of ``entries`` (other than ``keep``, which count)
    until they hold at most ``budget`` bytes; returns those deleted. Call it holding the
    scenario's ``EVICT_LOCK`` (:func:`enforce` does)."""
    keep = {id(e) for e in keep}
    held = sum(e.size for e in entries)
    evicted = []
    for entry in sorted(entries, key=lambda e: e.last_used):
        if held <= budget:
            break
        if entry.regenerable and id(entry) not in keep and _delete(entry):
            held -= entry.size
            evicted.append(entry)
    return evicted


def enforce(features: Path, keep: str | None = None, seed_budget: int | None = None
            ) -> list[CacheEntry]:
    """Bring the caches of the scenario whose ``features/`` folder is ``features`` within
    :func:`cache_budget`, and its seeds other than ``keep`` (the caller's) within
    ``seed_budget`` bytes; returns what was deleted. Never fails a run: an error is a
    warning, and the caches are left as they are."""
    budget = cache_budget()
    try:
        with file_lock(features / EVICT_LOCK):
            entries = [e for e in scan_features(features) if e.regenerable]
            kept = [e for e in entries if e.kind == "seed" and e.key == keep]
            evicted = [] if seed_budget is None else evict(
                [e for e in entries if e.kind == "seed" and e.key != keep], seed_budget)
            rest = [e for e in entries if e not in evicted]
            return evicted + evict(rest, budget, keep=kept)
    except OSError as error:
        warnings.warn(f"could not bring the caches in {features} within {CACHE_BUDGET}: "
                      f"{error}", RuntimeWarning, stacklevel=2)
        return []


def clear(scenario: Path, seeds: Iterable[str] = (), civ: bool = False, everything: bool = False
          ) -> tuple[list[CacheEntry], list[CacheEntry]]:
    """Delete the named caches of ``scenario``: the seeds whose keys start with one of
    ``seeds``, with ``civ`` everything CIV wrote, with ``everything`` every regenerable
    cache; returns (deleted, kept because in use by a running process)."""
    seeds, features = tuple(seeds), Path(scenario) / "features"
    deleted, busy = [], []
    if not features.is_dir():
        return deleted, busy
    with file_lock(features / EVICT_LOCK):
        for entry in scan_features(features):
            named = entry.regenerable and (
                everything or (civ and entry.kind.startswith("civ"))
                or (entry.kind == "seed" and entry.key.startswith(seeds)))
            if named:
                (deleted if _delete(entry) else busy).append(entry)
    return deleted, busy
