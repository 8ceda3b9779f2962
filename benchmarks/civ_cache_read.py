"""Time to read one stitched image's kernel rows from CIV's disk cache (``rows_on_disk``).

Writes ``--images`` row files of the real shapes (300 RoI boxes, kernel rows against
M = 1,000 centres, 256 refinement features, float32: 1.5 MB) the way CIV does
(``.npy`` records one after another), and the same arrays as ``.npz`` archives, the
reference (CIV's format before: every read checks the zip CRC). Reads them interleaved,
three rounds, from the page cache (the files were just written), and prints ms per
image and the ratio. A 300-frame full-action episode scores ~1,000–2,300 stitched images.

    python benchmarks/civ_cache_read.py [--images 500]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from wsl_gym.scoring.civ import _read_arrays, _write_arrays

SHAPES = ((300, 4), (300, 1000), (300, 256))


def read_npz(path: Path) -> tuple[np.ndarray, ...]:
    with np.load(path) as data:
        return tuple(data[f"arr_{k}"] for k in range(len(SHAPES)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--images", type=int, default=500)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for k in range(args.images):
            arrays = [rng.random(shape, dtype=np.float32) for shape in SHAPES]
            _write_arrays(root / f"{k}.npys", *arrays)
            np.savez(root / f"{k}.npz", *arrays)
        for a, b in zip(read_npz(root / "0.npz"), _read_arrays(root / "0.npys", len(SHAPES)),
                        strict=True):
            assert np.array_equal(a, b) and a.dtype == b.dtype
        for round_ in range(3):
            seconds = {"npys": 0.0, "npz": 0.0}
            for k in range(args.images):
                start = time.perf_counter()
                _read_arrays(root / f"{k}.npys", len(SHAPES))
                seconds["npys"] += time.perf_counter() - start
                start = time.perf_counter()
                read_npz(root / f"{k}.npz")
                seconds["npz"] += time.perf_counter() - start
            ms = {name: 1e3 * s / args.images for name, s in seconds.items()}
            print(f"round {round_ + 1}: .npys {ms['npys']:.2f} ms an image, reference .npz "
                  f"{ms['npz']:.2f} ms (ratio {ms['npz'] / ms['npys']:.1f})")


if __name__ == "__main__":
    main()
