"""The seed detectors' on-disk caches stay within their byte budget: the least recently
used seeds go first, a seed in use is never pulled from under its user, and a pruned seed
comes back as it was."""

from __future__ import annotations

import os
from pathlib import Path
from shutil import copytree

import numpy as np
import pytest

from wsl_gym._io import file_lock
from wsl_gym.detector.online import DetectorConfig
from wsl_gym.envs.assets import (
    SEED_CACHE_BUDGET,
    load_assets,
    prune_seed_caches,
    seed_cache_budget,
)

SPLIT_FILES = ("pkl", "stream.kernel.npy", "stream.refine.npy")


def _seed_entry(folder: Path, key: str, size: int, used: float) -> list[Path]:
    """A fake seed cache: a pickle and one split's rows of ``size`` bytes in all, last
    used at ``used`` (seconds since the epoch), with the lock files the real ones have."""
    paths = [folder / f"seed-detector-{key}.{suffix}" for suffix in SPLIT_FILES]
    for path in paths:
        path.write_bytes(b"x" * (size // len(paths)))
        os.utime(path, (used, used))
    for lock in ("lock", "stream.lock"):
        (folder / f"seed-detector-{key}.{lock}").touch()
    return paths


def test_prune_deletes_least_recently_used_seeds_down_to_the_budget(tmp_path):
    keys = [f"{i:016x}" for i in range(4)]
    entries = {key: _seed_entry(tmp_path, key, 300, used=1000.0 + i)
               for i, key in enumerate(keys)}
    other = tmp_path / "manifest.json"
    other.write_text("{}")
    # keys[3] is the one in use; the other three hold 900 bytes, 400 allowed
    pruned = prune_seed_caches(tmp_path, keep=keys[3], budget=400)
    assert pruned == [keys[0], keys[1]]
    assert not any(p.exists() for key in pruned for p in entries[key])
    assert all(p.exists() for key in keys[2:] for p in entries[key])
    assert other.exists() and (tmp_path / f"seed-detector-{keys[0]}.lock").exists()
    assert prune_seed_caches(tmp_path, keep=keys[3], budget=400) == []


def test_prune_never_deletes_the_kept_seed_however_small_the_budget(tmp_path):
    kept = _seed_entry(tmp_path, "a" * 16, 300, used=1.0)  # the oldest, but in use
    _seed_entry(tmp_path, "b" * 16, 300, used=2.0)
    assert prune_seed_caches(tmp_path, keep="a" * 16, budget=0) == ["b" * 16]
    assert all(p.exists() for p in kept)


def test_prune_leaves_a_seed_whose_lock_another_user_holds(tmp_path):
    busy = _seed_entry(tmp_path, "a" * 16, 300, used=1.0)
    _seed_entry(tmp_path, "b" * 16, 300, used=2.0)
    with file_lock(tmp_path / f"seed-detector-{'a' * 16}.stream.lock"):  # its rows being written
        assert prune_seed_caches(tmp_path, keep="c" * 16, budget=0) == ["b" * 16]
    assert all(p.exists() for p in busy)
    assert prune_seed_caches(tmp_path, keep="c" * 16, budget=0) == ["a" * 16]


def test_seed_cache_budget_reads_gigabytes_and_refuses_nonsense(monkeypatch):
    monkeypatch.delenv(SEED_CACHE_BUDGET, raising=False)
    assert seed_cache_budget() == 20 * 10**9
    monkeypatch.setenv(SEED_CACHE_BUDGET, "0.5")
    assert seed_cache_budget() == 5 * 10**8
    for bad in ("-1", "lots", "nan", "inf"):
        monkeypatch.setenv(SEED_CACHE_BUDGET, bad)
        with pytest.raises(ValueError, match=f"{SEED_CACHE_BUDGET}.*{bad}"):
            seed_cache_budget()


def test_a_pruned_seed_stays_readable_where_open_and_comes_back_the_same(
        tiny_features, tmp_path, monkeypatch):
    scenario, _ = tiny_features
    root = copytree(scenario.root, tmp_path / "tiny",
                    ignore=lambda _, names: [n for n in names if n.startswith("seed-")])
    monkeypatch.setenv(SEED_CACHE_BUDGET, "0")
    first = load_assets(root, DetectorConfig(seed=1))
    bank = first.bank("test")
    rows = np.array(bank.kernel_block(np.arange(len(bank))))
    map_before = first.seed.evaluate(bank).map
    second = load_assets(root, DetectorConfig(seed=2))  # budget 0: seed 1 goes
    features = root / "features"
    # rows another process wrote meanwhile go when this one maps its own
    written_meanwhile = _seed_entry(features, "f" * 16, 300, used=1.0)
    second.bank("test")
    assert not any(p.exists() for p in written_meanwhile)
    assert not list(features.glob(f"{first.cache.name}.*.npy"))
    assert not first.cache.with_suffix(".pkl").exists()
    assert list(features.glob(f"{second.cache.name}.*.npy"))  # the seed in use stays
    np.testing.assert_array_equal(bank.kernel_block(np.arange(len(bank))), rows)  # map open
    again = load_assets(root, DetectorConfig(seed=1))  # seed 2 goes, seed 1 is refitted
    assert again.fit_seconds is not None
    assert not second.cache.with_suffix(".pkl").exists()
    rebuilt = again.bank("test")
    np.testing.assert_array_equal(rebuilt.kernel_block(np.arange(len(rebuilt))), rows)
    assert again.seed.evaluate(rebuilt).map == map_before


def test_benchmark_prefits_only_the_seeds_its_budget_keeps(tiny_features, tmp_path, monkeypatch):
    """Seeds fitted ahead of the workers beyond the budget would be pruned before their
    trials run: those are left to the workers."""
    from baselines.benchmark import _make_seeds

    scenario, _ = tiny_features
    root = copytree(scenario.root, tmp_path / "tiny",
                    ignore=lambda _, names: [n for n in names if n.startswith("seed-")])
    monkeypatch.setenv(SEED_CACHE_BUDGET, "0")
    _make_seeds([(str(root), "supervised", 0, trial, {}) for trial in range(3)], progress=False)
    assert len(list((root / "features").glob("seed-detector-*.pkl"))) == 1


def test_a_full_disk_fails_a_seeds_rows_cleanly_and_they_come_back(tiny_features, tmp_path,
                                                                   monkeypatch):
    """Writing a split's kernel rows on a full disk is a CacheFullError naming the file; no
    temp file is left, the seed is held in use meanwhile, and the next try writes them."""
    import errno

    from wsl_gym._io import CacheFullError, Claim

    scenario, _ = tiny_features
    root = copytree(scenario.root, tmp_path / "tiny",
                    ignore=lambda _, names: [n for n in names if n.startswith("seed-")])
    assets = load_assets(root, DetectorConfig(seed=1))
    assert Claim.take(assets.cache.with_suffix(".inuse")) is None  # an evictor skips it

    def no_space(*args):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", no_space)
    with pytest.raises(CacheFullError, match=r"\.test\.kernel-int16\.npy.*bytes needed.*"
                       r"wsl-gym cache clear.*WSL_GYM_CACHE_GB"):
        assets.bank("test")
    monkeypatch.undo()
    features = root / "features"
    assert not list(features.glob(f"{assets.cache.name}.test.*.npy"))
    assert not list(features.glob(".*.tmp"))
    bank = assets.bank("test")
    assert list(features.glob(f"{assets.cache.name}.test.*.npy"))
    assert len(bank) and np.isfinite(bank.kernel_block(np.arange(len(bank)))).all()


def test_int16_seed_rows_halve_the_kernel_files_and_score_within_their_rounding(
        tiny_features, tmp_path):
    """``rows="int16"``: the kernel file at half the bytes beside its scales; boxes within
    a twentieth of a pixel; scores within
    the rounding bound (half a step per entry times ``|beta|_1``) of the float32 rows'; a
    frame scored alone has the bits of its block; the files read back the same; a file of
    the other dtype under a name is an error naming the cache."""
    scenario, _ = tiny_features
    root = copytree(scenario.root, tmp_path / "tiny",
                    ignore=lambda _, names: [n for n in names if n.startswith("seed-")])
    assets = load_assets(root, DetectorConfig(seed=1))
    exact, half = assets.bank("val", rows="float32"), assets.bank("val", rows="int16")
    prefix = f"{assets.cache.name}.val"
    sizes = {p.name.removeprefix(prefix): p.stat().st_size
             for p in (root / "features").glob(f"{prefix}.*.npy")}
    assert set(sizes) == {".kernel.npy", ".refine.npy", ".kernel-int16.npy",
                          ".scale-int16.npy"}  # the refinement features' file is shared
    assert sizes[".kernel-int16.npy"] + sizes[".scale-int16.npy"] < 0.51 * sizes[".kernel.npy"]
    frames = np.arange(len(exact))
    beta = assets.seed._beta32
    S, S16 = exact.scores_block(frames, beta), half.scores_block(frames, beta)
    bound = half._scale[..., None] * 0.502 * np.abs(beta).sum(0) + 1e-5
    assert (np.abs(S16 - S) <= bound).all()
    for i in (0, len(half) - 1):
        np.testing.assert_array_equal(half.frame_scores(i, beta), S16[i, :half.counts[i]])
        np.testing.assert_allclose(half.kernel(i), exact.kernel(i), atol=2e-5)
    np.testing.assert_allclose(assets.seed.predict(half, 0).boxes,
                               assets.seed.predict(exact, 0).boxes, atol=0.05)
    assert abs(assets.seed.evaluate(half).map - assets.seed.evaluate(exact).map) < 0.01
    reopened = load_assets(root, DetectorConfig(seed=1)).bank("val", rows="int16")
    np.testing.assert_array_equal(reopened.scores_block(frames, beta), S16)
    (root / "features" / f"{prefix}.scale-int16.npy").unlink()  # one file of it gone
    rebuilt = load_assets(root, DetectorConfig(seed=1)).bank("val", rows="int16")
    np.testing.assert_array_equal(rebuilt.scores_block(frames, beta), S16)
    assert (root / "features" / f"{prefix}.scale-int16.npy").exists()
    wrong = root / "features" / f"{prefix}.kernel-int16.npy"
    np.save(wrong, np.zeros((1, 2, 3), np.float32))
    with pytest.raises(ValueError, match=f"{prefix}.*delete it"):
        load_assets(root, DetectorConfig(seed=1)).bank("val", rows="int16")
    with pytest.raises(ValueError, match="rows"):
        assets.seed.bank(assets.features["val"], scenario.splits["val"], rows="float16")
