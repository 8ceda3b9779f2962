"""A scenario's regenerable caches: listed with their kinds and sizes, bounded together by
``WSL_GYM_CACHE_GB`` (least recently used out, never one a running process uses), cleared
by ``wsl-gym cache clear``; a full disk is an error naming the file, never a broken cache."""

from __future__ import annotations

import errno
import multiprocessing
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from wsl_gym import cache
from wsl_gym._io import CacheFullError, InUse, atomic_npy, atomic_write_bytes
from wsl_gym.cli import build_parser, main

SEED_A, SEED_B = "a" * 16, "b" * 16


def _file(path: Path, size: int, used: float = 1000.0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x" * size)
    os.utime(path, (used, used))
    return path


def _scenario(root: Path) -> Path:
    """A scenario folder with caches of known sizes: features 1,100 B (kept), seed A
    1,500 B (used at t=1000), seed B 600 B (t=2000), CIV images 2,000 + 3,000 B (t=3000,
    t=4000) and rows 4,000 B (t=5000); plus lock, claim and temp files, which count nothing."""
    (root / "scenario.json").parent.mkdir(parents=True)
    (root / "scenario.json").write_text("{}")
    features = root / "features"
    _file(features / "manifest.json", 100)
    _file(features / "stream.boxes.npy", 1000)
    _file(features / f"seed-detector-{SEED_A}.pkl", 300)
    _file(features / f"seed-detector-{SEED_A}.stream.kernel.npy", 700)
    _file(features / f"seed-detector-{SEED_A}.stream.refine.npy", 400)
    _file(features / f"seed-detector-{SEED_A}.test.kernel.npy", 100)
    (features / f"seed-detector-{SEED_A}.lock").touch()
    _file(features / f"seed-detector-{SEED_B}.pkl", 600, used=2000.0)
    _file(features / "civ" / "k1.npys", 2000, used=3000.0)
    _file(features / "civ" / "k2.npys", 3000, used=4000.0)
    _file(features / "civ" / "rows-f00d" / "k1.npys", 4000, used=5000.0)
    _file(features / "civ" / ".k3.npys.x1y2.tmp", 50, used=1.0)  # being written
    (features / "civ" / "k3.claim").touch()
    return root


def _by_key(entries: list[cache.CacheEntry]) -> dict[str, cache.CacheEntry]:
    return {e.key: e for e in entries}


def test_scan_finds_each_cache_with_its_kind_size_and_last_use(tmp_path):
    root = _scenario(tmp_path / "s")
    found = _by_key(cache.scan(root))
    assert {k: (e.kind, e.size, e.last_used) for k, e in found.items()} == {
        SEED_A: ("seed", 1500, 1000.0), SEED_B: ("seed", 600, 2000.0),
        "k1": ("civ-images", 2000, 3000.0), "k2": ("civ-images", 3000, 4000.0),
        "rows-f00d": ("civ-rows", 4000, 5000.0), "features": ("features", 1100, 1000.0)}
    assert found[SEED_A].describe() == f"seed {SEED_A}: detector + kernel rows (stream, test)"
    assert found["rows-f00d"].describe() == "CIV rows f00d"
    assert not found["features"].regenerable
    # the detector goes first (a half-deleted seed is absent), each split's kernel rows
    # before the rest of its rows
    assert [p.name.split(".", 1)[1] for p in found[SEED_A].paths] == [
        "pkl", "stream.kernel.npy", "test.kernel.npy", "stream.refine.npy"]


def test_cache_list_prints_kinds_sizes_and_totals(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("WSL_GYM_HOME", str(tmp_path / "home"))
    _scenario(tmp_path / "home" / "scenarios" / "tiny")
    other = _scenario(tmp_path / "mine")
    assert main(["cache", "list", "--scenario", f"tiny,{other}"]) == 0
    out = capsys.readouterr().out
    assert f"1.5 kB  seed {SEED_A}: detector + kernel rows (stream, test)" in out
    assert "5.0 kB  CIV stitched images (2 files)" in out
    assert "4.0 kB  CIV rows f00d" in out
    assert "1.1 kB  features (kept)" in out
    assert out.count("total 12.2 kB, of which 11.1 kB regenerable") == 2
    assert "overall 24.4 kB, of which 22.2 kB regenerable, in 2 scenarios" in out
    assert main(["cache", "list"]) == 0  # every scenario of the home: the one preset
    assert "in 1 scenario\n" in capsys.readouterr().out


def test_the_bound_evicts_the_least_recently_used_first(tmp_path, monkeypatch):
    root = _scenario(tmp_path / "s")
    monkeypatch.setenv(cache.CACHE_BUDGET, str(8000 / 1e9))  # of 11,100 regenerable bytes
    evicted = cache.enforce(root / "features")
    assert [e.key for e in evicted] == [SEED_A, SEED_B, "k1"]  # 4,100 B: 7,000 left
    assert set(_by_key(cache.scan(root))) == {"k2", "rows-f00d", "features"}
    assert not list((root / "features").glob(f"seed-detector-{SEED_A}.*.npy"))
    assert (root / "features" / "civ" / ".k3.npys.x1y2.tmp").exists()  # a write in progress
    assert cache.enforce(root / "features") == []


def test_the_bound_counts_the_callers_seed_but_never_evicts_it(tmp_path, monkeypatch):
    root = _scenario(tmp_path / "s")
    monkeypatch.setenv(cache.CACHE_BUDGET, "0")
    evicted = cache.enforce(root / "features", keep=SEED_A)
    assert {e.key for e in evicted} == {SEED_B, "k1", "k2", "rows-f00d"}
    assert set(_by_key(cache.scan(root))) == {SEED_A, "features"}


def test_the_old_seed_bound_still_narrows_the_other_seeds(tmp_path, monkeypatch):
    root = _scenario(tmp_path / "s")
    monkeypatch.delenv(cache.CACHE_BUDGET, raising=False)  # 10 GB: nothing else goes
    evicted = cache.enforce(root / "features", keep=SEED_B, seed_budget=0)
    assert [e.key for e in evicted] == [SEED_A]


def _hold_in_child(path: Path) -> subprocess.Popen:
    """A process holding ``path`` in use (a shared flock, as :class:`InUse` takes it)
    until its stdin closes."""
    child = subprocess.Popen(
        [sys.executable, "-c", "import fcntl, os, sys; "
         f"fcntl.flock(os.open({str(path)!r}, os.O_RDWR | os.O_CREAT), fcntl.LOCK_SH); "
         "print('held', flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline() == "held\n"
    return child


def test_a_cache_another_process_uses_is_never_evicted(tmp_path, monkeypatch):
    root = _scenario(tmp_path / "s")
    monkeypatch.setenv(cache.CACHE_BUDGET, "0")
    child = _hold_in_child(root / "features" / f"seed-detector-{SEED_A}.inuse")
    try:
        cache.enforce(root / "features")
        assert set(_by_key(cache.scan(root))) == {SEED_A, "features"}
        assert main(["cache", "clear", "--seeds", "aaaa", "--scenario", str(root)]) == 0
        assert SEED_A in _by_key(cache.scan(root))
    finally:
        child.stdin.close()
        child.wait()
    assert [e.key for e in cache.enforce(root / "features")] == [SEED_A]


def _sleep_until(ready, done) -> None:
    ready.set()
    done.wait(30)


def test_a_hold_survives_fork_and_its_release_by_either_side(tmp_path, monkeypatch):
    root = _scenario(tmp_path / "s")
    monkeypatch.setenv(cache.CACHE_BUDGET, "0")
    hold = InUse.hold(root / "features" / f"seed-detector-{SEED_A}.inuse")
    context = multiprocessing.get_context("fork")
    ready, done = context.Event(), context.Event()
    child = context.Process(target=_sleep_until, args=(ready, done))
    child.start()
    try:
        assert ready.wait(30)
        hold.release()  # the child, a user too, still holds it
        cache.enforce(root / "features")
        assert SEED_A in _by_key(cache.scan(root))
    finally:
        done.set()
        child.join()
    assert [e.key for e in cache.enforce(root / "features")] == [SEED_A]


def test_this_process_evicts_its_own_held_seed_it_does_not_keep(tmp_path, monkeypatch):
    """Its maps of the deleted rows stay valid: only other processes' use protects."""
    root = _scenario(tmp_path / "s")
    monkeypatch.setenv(cache.CACHE_BUDGET, "0")
    hold = InUse.hold(root / "features" / f"seed-detector-{SEED_A}.inuse")
    try:
        assert SEED_A in {e.key for e in cache.enforce(root / "features")}
    finally:
        hold.release()


def test_an_eviction_error_is_a_warning(tmp_path, monkeypatch):
    root = _scenario(tmp_path / "s")

    def broken(features: Path) -> list:
        raise PermissionError(errno.EACCES, "Permission denied", str(features))

    monkeypatch.setattr(cache, "scan_features", broken)
    with pytest.warns(RuntimeWarning, match="WSL_GYM_CACHE_GB.*Permission denied"):
        assert cache.enforce(root / "features") == []


@pytest.mark.parametrize(("selection", "freed", "left"), [
    (["--seeds", "aaaa", SEED_B], "2.1 kB", {"k1", "k2", "rows-f00d"}),
    (["--civ"], "9.0 kB", {SEED_A, SEED_B}),
    (["--all"], "11.1 kB", set()),
])
def test_cache_clear_frees_what_it_names_and_says_how_much(tmp_path, capsys, selection, freed,
                                                          left):
    root = _scenario(tmp_path / "s")
    assert main(["cache", "clear", "--scenario", str(root), *selection]) == 0
    assert capsys.readouterr().out.startswith(f"freed {freed}: s: ")
    assert set(_by_key(cache.scan(root))) == left | {"features"}
    assert (root / "features" / "stream.boxes.npy").stat().st_size == 1000
    assert (root / "scenario.json").exists()


def test_cache_clear_refuses_without_a_selection(tmp_path, capsys):
    root = _scenario(tmp_path / "s")
    assert main(["cache", "clear", "--scenario", str(root)]) == 2
    err = capsys.readouterr().err
    assert "nothing selected to clear: pass --seeds KEY ..." in err and "--civ, or --all" in err
    assert len(cache.scan(root)) == 6


def test_cache_command_parses():
    args = build_parser().parse_args(["cache", "list"])
    assert args.cache_command == "list" and args.scenario is None
    args = build_parser().parse_args(["cache", "clear", "--scenario", "a,b", "--scenario", "c",
                                      "--seeds", "k1", "k2", "--civ"])
    assert (args.scenario, args.seeds, args.civ, args.all) == (["a,b", "c"], ["k1", "k2"],
                                                               True, False)


def _no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


def _assert_full(error: pytest.ExceptionInfo, path: Path, needed: int) -> None:
    message = str(error.value)
    assert str(path) in message and f"{needed:,} bytes needed" in message
    assert "WSL_GYM_CACHE_GB" in message and "wsl-gym cache clear" in message
    assert error.value.errno == errno.ENOSPC and isinstance(error.value, OSError)


@pytest.mark.parametrize("where", ["write", "replace"])
def test_a_full_disk_fails_atomic_write_bytes_cleanly(tmp_path, monkeypatch, where):
    path = tmp_path / "cache.bin"
    path.write_bytes(b"before")
    monkeypatch.setattr(os, where, _no_space)
    with pytest.raises(CacheFullError) as error:
        atomic_write_bytes(path, b"y" * 12345)
    monkeypatch.undo()
    _assert_full(error, path, 12345)
    assert path.read_bytes() == b"before" and os.listdir(tmp_path) == ["cache.bin"]


@pytest.mark.parametrize("where", ["posix_fallocate", "replace"])
def test_a_full_disk_fails_atomic_npy_cleanly(tmp_path, monkeypatch, where):
    path = tmp_path / "rows.npy"
    np.save(path, np.arange(3.0))
    monkeypatch.setattr(os, where, _no_space)
    with pytest.raises(CacheFullError) as error:
        with atomic_npy(path, (10, 4)) as array:
            array[:] = 1
    monkeypatch.undo()
    _assert_full(error, path, 10 * 4 * 4)
    np.testing.assert_array_equal(np.load(path), np.arange(3.0))
    assert os.listdir(tmp_path) == ["rows.npy"]


def test_a_full_disk_fails_a_feature_cache_write_cleanly(tmp_path, monkeypatch):
    from wsl_gym.features.cache import _save_npy

    path = tmp_path / "features" / "stream.boxes.npy"
    _save_npy(path, np.zeros(4, np.float32))
    monkeypatch.setattr(os, "write", _no_space)
    with pytest.raises(CacheFullError) as error:
        _save_npy(path, np.ones(1000, np.float32))
    monkeypatch.undo()
    _assert_full(error, path, 4000 + 128)
    np.testing.assert_array_equal(np.load(path), np.zeros(4, np.float32))
    assert os.listdir(path.parent) == ["stream.boxes.npy"]


def test_a_civ_store_being_written_is_kept_and_its_lock_never_deleted(tmp_path, capsys):
    """A memory-mapped CIV store (a folder: its slots file and its writers' lock) goes as a
    unit, only when no writer holds its lock."""
    from wsl_gym._io import file_lock

    root = _scenario(tmp_path / "s")
    store = root / "features" / "civ" / "rows-f00d-int16"
    _file(store / "slots", 6000)
    found = _by_key(cache.scan(root))["rows-f00d-int16"]
    assert (found.kind, found.size, found.describe()) == ("civ-rows", 6000,
                                                         "CIV rows f00d-int16")
    with file_lock(store / "lock"):  # a writer
        assert main(["cache", "clear", "--civ", "--scenario", str(root)]) == 0
        out = capsys.readouterr().out
        assert out.startswith("freed 9.0 kB: ")
        assert "s: CIV rows f00d-int16: in use by a running process, kept" in out
        assert (store / "slots").exists()
    assert main(["cache", "clear", "--civ", "--scenario", str(root)]) == 0
    assert capsys.readouterr().out == "freed 6.0 kB: s: CIV rows f00d-int16 (6.0 kB)\n"
    assert not (store / "slots").exists() and (store / "lock").exists()
