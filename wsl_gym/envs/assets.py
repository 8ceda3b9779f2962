"""What an environment needs on disk, made on first use and cached: scenario, features, seed.

``resolve_scenario("tiny")`` renders a preset into ``$WSL_GYM_HOME/scenarios/<preset>``
(default ``~/.cache/wsl-gym``) unless it is there and intact; a path is used as is.
``load_assets`` prepares the feature cache when needed and fits the seed detector, whose
pickle is cached beside the features under a name derived from the detector's
``MODEL_VERSION``, its config and the feature fingerprint (temp file + rename). Each
seed (each detector seed of a benchmark's trials) keeps its kernel rows beside it, a few
GB on a large scenario, so each time a seed is loaded and each time a split's rows are
mapped (written by this process, or, while it fitted, by others), :meth:`Assets.prune`
brings the scenario's caches within ``$WSL_GYM_CACHE_GB`` (:mod:`wsl_gym.cache`) and its
other seeds within ``$WSL_GYM_SEED_CACHE_GB`` (20, :func:`prune_seed_caches`), least
recently used first out. A loaded seed is held in use (:class:`~wsl_gym._io.InUse`)
while its detector lives: other processes' evictions leave it.

This runs inside ``gym.make``, from whatever script the user wrote, so it starts no
processes: a spawned or forkserver worker re-imports the caller's ``__main__``, which
without an ``if __name__ == "__main__"`` guard makes the environment again in the worker
(a preset renders in-process; ``wsl-gym make-scenario`` is the parallel way). Each step
that writes a cache holds a file lock (rendering a preset, preparing its features,
fitting the seed), so processes making the same environment at once (the workers of a
vector env on a fresh machine) wait for the first, then reuse its work.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import time
import weakref
from dataclasses import asdict, dataclass
from pathlib import Path

from wsl_gym._io import InUse, atomic_write_bytes, file_lock
from wsl_gym.cache import EVICT_LOCK, enforce, evict, gigabytes, scan_features
from wsl_gym.data import Scenario, load_scenario
from wsl_gym.data.synthetic import make_scenario
from wsl_gym.data.synthetic.presets import PRESETS
from wsl_gym.detector.bank import FrameBank
from wsl_gym.detector.online import MODEL_VERSION, DetectorConfig, OnlineDetector
from wsl_gym.detector.protocol import seed_detector
from wsl_gym.features.cache import SplitFeatures, load_features, prepare_features

__all__ = ["SEED_ROWS", "Assets", "home", "load_assets", "prune_seed_caches", "resolve_scenario",
           "seed_cache_budget", "seed_cache_bytes"]

SEED_CACHE_BUDGET = "WSL_GYM_SEED_CACHE_GB"

SEED_ROWS = "int16"
"""How a seed's kernel rows are kept by default (:class:`~wsl_gym.detector.bank.FrameBank`'s
``rows``): int16 with one scale per row, 60% of float32's bytes; the mAP, Table I and the
env's speed as with float32 rows (docs/caches.md, "Seed rows in int16")."""


def home() -> Path:
    """Where presets are rendered: ``$WSL_GYM_HOME`` or ``~/.cache/wsl-gym``."""
    return Path(os.environ.get("WSL_GYM_HOME", "~/.cache/wsl-gym")).expanduser()


def resolve_scenario(scenario: str | Path) -> Path:
    """A scenario directory: a preset name is rendered (once) under :func:`home`."""
    if isinstance(scenario, str) and scenario in PRESETS:
        root = home() / "scenarios" / scenario
        with file_lock(root.parent / f".{scenario}.lock"):  # beside it: a render replaces root
            return make_scenario(scenario, root, n_jobs=1, progress=False)
    path = Path(scenario)
    if not (path / "scenario.json").exists():
        raise FileNotFoundError(f"scenario {str(scenario)!r} is neither a preset "
                                f"({', '.join(sorted(PRESETS))}) nor a directory with a "
                                f"scenario.json")
    return path


@dataclass
class Assets:
    """A scenario with its loaded features and its fitted seed detector; ``cache`` is the
    path prefix of the seed's per-split kernel-row caches (:meth:`bank`);
    ``fit_seconds`` is the seed's fitting time, None when it was loaded from its cache."""

    scenario: Scenario
    features: dict[str, SplitFeatures]
    seed: OnlineDetector
    cache: Path
    fit_seconds: float | None = None

    def bank(self, split: str, device: str = "cpu", rows: str = SEED_ROWS) -> FrameBank:
        """The seed's :class:`~wsl_gym.detector.bank.FrameBank` of ``split``, its kernel
        rows (``rows``: float32 or int16) computed once per seed (on ``device``) and
        memory-mapped from ``<cache>.<split>.*.npy``."""
        bank = self.seed.bank(self.features[split], self.scenario.splits[split],
                              cache=self.cache.with_name(f"{self.cache.name}.{split}"),
                              device=device, rows=rows).precompute()
        self.prune()  # its rows may be new, and other processes' seeds too
        return bank

    def prune(self) -> list[str]:
        """Bring the scenario's caches within their bounds (:func:`wsl_gym.cache.enforce`:
        all of them within ``$WSL_GYM_CACHE_GB``, the other seeds within
        :func:`seed_cache_budget`); returns the keys of the seeds deleted."""
        evicted = enforce(self.cache.parent, keep=self.cache.name.split("-")[-1],
                          seed_budget=seed_cache_budget())
        return [entry.key for entry in evicted if entry.kind == "seed"]


def load_assets(scenario: str | Path, config: DetectorConfig) -> Assets:
    """Scenario, features (prepared if missing) and seed detector (fitted once, cached)."""
    root = resolve_scenario(scenario)
    loaded = load_scenario(root)
    prepare_features(loaded, progress=False)
    features = load_features(loaded)
    manifest = json.loads((root / "features" / "manifest.json").read_text())
    key = hashlib.sha256(json.dumps([MODEL_VERSION, asdict(config), manifest], sort_keys=True,
                                    default=str).encode()).hexdigest()[:16]
    path = root / "features" / f"seed-detector-{key}.pkl"
    fit_seconds = None
    with file_lock(path.with_suffix(".lock")):
        in_use = InUse.hold(path.with_suffix(".inuse"))  # before looking: then it stays
        try:
            if path.exists():
                with open(path, "rb") as f:
                    detector = pickle.load(f)
                os.utime(path)  # used now: the last to be pruned
            else:
                start = time.perf_counter()
                detector = seed_detector(loaded, features, config)
                fit_seconds = time.perf_counter() - start
                atomic_write_bytes(path, pickle.dumps(detector, protocol=pickle.HIGHEST_PROTOCOL))
        except BaseException:
            in_use.release()
            raise
    weakref.finalize(detector, in_use.release)  # an env keeps its seed detector
    assets = Assets(loaded, features, detector, path.with_suffix(""), fit_seconds)
    assets.prune()
    return assets


def seed_cache_budget() -> int:
    """Bytes of other seeds' caches a scenario keeps: ``$WSL_GYM_SEED_CACHE_GB`` GB (20)."""
    return gigabytes(SEED_CACHE_BUDGET, "20")


def seed_cache_bytes(cache: Path) -> int:
    """Bytes on disk of the seed cache ``cache`` (:attr:`Assets.cache`): its pickle and
    its kernel rows."""
    return sum(path.stat().st_size for path in cache.parent.glob(f"{cache.name}.*")
               if path.suffix not in (".lock", ".inuse"))


def prune_seed_caches(features_dir: Path, keep: str, budget: int) -> list[str]:
    """Delete the seed-detector caches of ``features_dir`` (pickle and kernel rows) other
    than ``keep``'s, least recently used first, until the rest hold at most ``budget``
    bytes; returns the keys deleted. A seed that another process uses, or that a process
    is loading, fitting or writing rows of (one of its locks held) is left; one whose
    rows this process has open stays readable here (the files go, the maps stay valid),
    and a process that finds its seed pruned fits it, or computes its rows, again."""
    with file_lock(features_dir / EVICT_LOCK):
        seeds = [e for e in scan_features(features_dir) if e.kind == "seed" and e.key != keep]
        return [entry.key for entry in evict(seeds, budget)]
