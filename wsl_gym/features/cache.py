"""The on-disk feature cache of a scenario: computed once by ``wsl-gym prepare``.

Layout under ``SCENARIO/features/``::

    manifest.json                 extractor fingerprint (config + weight hashes), per split
                                  its input hash and whether it is complete
    chunks/<split>/<k>.npz        one extraction batch (frames [k*B, (k+1)*B)) while preparing
    <split>.<array>.npy           the consolidated arrays, memory-mapped when loaded

Work is saved one batch at a time (temp file + rename), so an interrupted or failed run
keeps every batch finished before it and the next run continues from there; batch
boundaries are fixed, so the result is identical to an uninterrupted run. A split counts
only once the manifest marks it complete, which happens after its arrays are written.
``prepare_features`` holds the lock file ``features/.lock`` throughout, so a second process
preparing the same scenario waits and then finds the work done. The cache is
rebuilt when the extractor fingerprint changes and a split is recomputed when its images
or boxes change. RoI features are stored as float16.
"""

from __future__ import annotations

import hashlib
import io
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wsl_gym._io import atomic_write_bytes, atomic_write_json, file_lock
from wsl_gym._progress import progress_bar
from wsl_gym.data.images import read_image
from wsl_gym.data.scenario import SPLITS, Frame, Scenario
from wsl_gym.features.extractor import FeatureExtractor

CACHE_VERSION = 1
ARRAYS = ("boxes", "objectness", "num_proposals", "roi_features", "image_features",
          "gt_features", "gt_offsets")
LOCK = ".lock"
"""The lock file in ``features/``, held while preparing (never deleted, see `file_lock`)."""


class CacheError(RuntimeError):
    """The feature cache is missing, incomplete or stale; the message says what to run."""


@dataclass(frozen=True)
class SplitFeatures:
    """Cached features of one split of N frames, P proposals each (zero-padded).

    boxes: (N, P, 4) float32; objectness: (N, P) float32; num_proposals: (N,) int64;
    roi_features: (N, P, D) float16; image_features: (N, F) float32; gt_features:
    (sum of boxes, D) float16, the rows of frame i being ``gt_offsets[i]:gt_offsets[i+1]``.
    """

    boxes: np.ndarray
    objectness: np.ndarray
    num_proposals: np.ndarray
    roi_features: np.ndarray
    image_features: np.ndarray
    gt_features: np.ndarray
    gt_offsets: np.ndarray

    def __len__(self) -> int:
        return len(self.num_proposals)

    def proposals(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame i's proposal boxes (P_i, 4), objectness (P_i,) and features (P_i, D)."""
        n = int(self.num_proposals[i])
        return self.boxes[i, :n], self.objectness[i, :n], self.roi_features[i, :n]

    def gt(self, i: int) -> np.ndarray:
        """Features (M_i, D) of frame i's ground-truth boxes, in annotation order."""
        return self.gt_features[self.gt_offsets[i]:self.gt_offsets[i + 1]]


def _fingerprint(extractor_fingerprint: dict) -> dict:
    """The manifest's fingerprint: cache version + extractor's, as JSON would give it back."""
    return json.loads(json.dumps({"version": CACHE_VERSION, **extractor_fingerprint}))


def _digest(obj: object) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def chunk_hash(frames: tuple[Frame, ...]) -> str:
    """Hash of what a batch's features depend on: frame ids, image bytes and boxes."""
    h = hashlib.sha256()
    for f in frames:
        h.update(f.frame_id.encode())
        try:
            h.update(hashlib.sha256(Path(f.image_path).read_bytes()).digest())
        except OSError:
            h.update(b"<missing>")
        h.update(np.ascontiguousarray(f.boxes, np.float32).tobytes())
    return h.hexdigest()[:16]


def _chunk_hashes(frames: tuple[Frame, ...], batch_size: int) -> list[str]:
    return [chunk_hash(frames[k:k + batch_size]) for k in range(0, len(frames), batch_size)]


def split_input_hash(frames: tuple[Frame, ...], batch_size: int) -> str:
    """Hash of a split's inputs (its batches' hashes)."""
    return _digest(_chunk_hashes(frames, batch_size))


def _chunk_arrays(
    extractor: FeatureExtractor, frames: tuple[Frame, ...], n_props: int
) -> dict[str, np.ndarray]:
    """Extract one batch of frames into padded arrays."""
    images = [read_image(f.image_path) for f in frames]
    for f, im in zip(frames, images, strict=True):
        if im.shape[:2] != (f.height, f.width):
            raise ValueError(f"{f.image_path}: image is {im.shape[1]}x{im.shape[0]}, "
                             f"annotation says {f.width}x{f.height}")
    results = extractor.extract(images, [f.boxes for f in frames])
    d = extractor.feature_dim
    out = {
        "boxes": np.zeros((len(frames), n_props, 4), np.float32),
        "objectness": np.zeros((len(frames), n_props), np.float32),
        "num_proposals": np.array([len(r.boxes) for r in results], np.int64),
        "roi_features": np.zeros((len(frames), n_props, d), np.float16),
        "image_features": np.stack([r.image_feature for r in results]).astype(np.float32),
        "gt_features": np.concatenate(
            [r.extra_features for r in results] + [np.zeros((0, d))]).astype(np.float16),
        "gt_counts": np.array([len(r.extra_features) for r in results], np.int64),
    }
    for i, r in enumerate(results):
        n = len(r.boxes)
        out["boxes"][i, :n] = r.boxes
        out["objectness"][i, :n] = r.objectness
        out["roi_features"][i, :n] = r.roi_features
    return out


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def _save_npy(path: Path, array: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array))
    atomic_write_bytes(path, buf.getvalue())


def prepare_features(
    scenario: Scenario, extractor: FeatureExtractor | None = None, *, progress: bool = True,
    splits: tuple[str, ...] = SPLITS,
) -> Path:
    """Compute (or complete) the feature cache of a scenario read from disk; returns its
    folder. Frames whose images cannot be read raise `ImageError` naming the file, after
    every earlier batch has been saved."""
    if scenario.root is None:
        raise ValueError(f"scenario {scenario.name!r} has no root directory to cache into")
    extractor = extractor or FeatureExtractor()
    root = Path(scenario.root) / "features"
    with file_lock(root / LOCK):
        _prepare(scenario, extractor, root, progress, splits)
    return root


def _prepare(scenario: Scenario, extractor: FeatureExtractor, root: Path, progress: bool,
             splits: tuple[str, ...]) -> None:
    """`prepare_features`' work, run while holding its lock."""
    fingerprint = _fingerprint(extractor.fingerprint())
    manifest_path = root / "manifest.json"
    manifest = _read_manifest(manifest_path)
    if manifest.get("fingerprint") != fingerprint:
        root.mkdir(parents=True, exist_ok=True)
        for entry in root.iterdir():  # everything but the lock we hold
            if entry.is_dir():
                shutil.rmtree(entry)
            elif entry.name != LOCK:
                entry.unlink()
        manifest = {"fingerprint": fingerprint, "splits": {}}
    n_props = extractor.num_proposals
    bs = extractor.config.batch_size
    for split in splits:
        frames = scenario.splits[split]
        hashes = _chunk_hashes(frames, bs)
        key = _digest(hashes)
        entry = manifest["splits"].get(split, {})
        if entry.get("input_hash") == key and entry.get("complete"):
            continue
        manifest["splits"][split] = {"input_hash": key, "complete": False,
                                     "frames": len(frames)}
        atomic_write_json(manifest_path, manifest)
        chunk_dir = root / "chunks" / split
        wanted = [chunk_dir / f"{k:05d}-{h}.npz" for k, h in enumerate(hashes)]
        for stale in set(chunk_dir.glob("*.npz")) - set(wanted):  # inputs changed since
            stale.unlink()
        with progress_bar(len(frames), f"prepare {scenario.name}/{split}",
                          enabled=progress) as bar:
            for k, path in enumerate(wanted):
                chunk = frames[k * bs:(k + 1) * bs]
                if not path.exists():
                    _save_npz(path, _chunk_arrays(extractor, chunk, n_props))
                bar.update(len(chunk))
        _consolidate(root, split, wanted, len(frames), n_props, extractor.feature_dim)
        manifest["splits"][split]["complete"] = True
        atomic_write_json(manifest_path, manifest)
        shutil.rmtree(chunk_dir, ignore_errors=True)
    shutil.rmtree(root / "chunks", ignore_errors=True)


def _consolidate(root: Path, split: str, chunks: list[Path], n: int, n_props: int,
                 d: int) -> None:
    """Concatenate a split's chunks into its .npy arrays (each written atomically)."""
    parts: dict[str, list[np.ndarray]] = {name: [] for name in ARRAYS + ("gt_counts",)}
    for path in chunks:
        with np.load(path) as z:
            for name in parts:
                if name in z:
                    parts[name].append(z[name])
    arrays = {name: (np.concatenate(v) if v else None) for name, v in parts.items()}
    if n == 0:
        arrays.update(boxes=np.zeros((0, n_props, 4), np.float32),
                      objectness=np.zeros((0, n_props), np.float32),
                      num_proposals=np.zeros(0, np.int64),
                      roi_features=np.zeros((0, n_props, d), np.float16),
                      image_features=np.zeros((0, 0), np.float32),
                      gt_features=np.zeros((0, d), np.float16), gt_counts=np.zeros(0, np.int64))
    arrays["gt_offsets"] = np.concatenate([[0], np.cumsum(arrays.pop("gt_counts"))])
    for name in ARRAYS:
        _save_npy(root / f"{split}.{name}.npy", arrays[name])


def _read_manifest(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def load_features(
    scenario: Scenario, extractor_fingerprint: dict | None = None, mmap: bool = True
) -> dict[str, SplitFeatures]:
    """The cached features of every split, memory-mapped; raises `CacheError` when the
    cache is missing, incomplete, or does not match the scenario's current files (or the
    given extractor fingerprint)."""
    if scenario.root is None:
        raise CacheError(f"scenario {scenario.name!r} has no root directory")
    root = Path(scenario.root) / "features"
    manifest = _read_manifest(root / "manifest.json")
    hint = f"run `wsl-gym prepare {scenario.root}`"
    if not manifest:
        raise CacheError(f"no feature cache in {root}; {hint}")
    if extractor_fingerprint is not None and manifest["fingerprint"] != _fingerprint(
            extractor_fingerprint):
        raise CacheError(f"feature cache in {root} was made by another extractor; {hint}")
    out = {}
    for split in SPLITS:
        entry = manifest["splits"].get(split, {})
        if not entry.get("complete"):
            raise CacheError(f"feature cache in {root} lacks split {split!r}; {hint}")
        batch_size = manifest["fingerprint"]["config"]["batch_size"]
        if entry["input_hash"] != split_input_hash(scenario.splits[split], batch_size):
            raise CacheError(f"feature cache of split {split!r} in {root} is stale "
                             f"(images or boxes changed); {hint}")
        # plain ndarray views of the maps: np.memmap's own indexing is ~0.2 ms a call
        arrays = {name: np.asarray(np.load(root / f"{split}.{name}.npy",
                                           mmap_mode="r" if mmap else None)).view(np.ndarray)
                  for name in ARRAYS}
        out[split] = SplitFeatures(**arrays)
    return out
