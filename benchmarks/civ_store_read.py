"""A stitched image's warm CIV cost, read + scored, for each way of keeping its rows.

Writes ``--images`` images of the real shapes (300 RoI boxes, kernel rows against
M = 1,000 centres, 256 refinement features) four ways and, interleaved, three rounds,
times reading one image and scoring its 300 RoIs for one class (from the page cache):

- ``npys float32``: the per-image file of ``rows_on_disk`` before the store (reference),
  read whole, scored ``K alpha`` in float64;
- ``store float32``: the rows store's exact kind (``CIVConfig(rows="float32")``), scored
  the same way from the mapped file;
- ``store int16``: the default kind, scored by the compiled int16 loop from the mapped file;
- ``recompute``: rows made again from the RoI features (what a warm image costs without
  rows on disk), one image of 300 x 1,088 float16 features.

It also prints each kind's bytes an image on disk.

    python benchmarks/civ_store_read.py [--images 300]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from wsl_gym.detector.falkon import GaussianKernel
from wsl_gym.scoring.civ import _read_arrays, _write_arrays
from wsl_gym.scoring.civ_store import RowsStore, quantise_rows, quantised_scores

P, M, R, D = 300, 1000, 256, 1088


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--images", type=int, default=300)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    alpha = rng.normal(size=M)
    beta = rng.normal(size=M).astype(np.float32)
    centers = rng.normal(size=(M, D)).astype(np.float32)
    kernel = GaussianKernel(float(np.sqrt(D)), dtype="float32")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        exact = RowsStore(root / "f32", "float32", P, M, R, capacity=10**12)
        quant = RowsStore(root / "i16", "int16", P, M, R, capacity=10**12)
        keys = [f"{k:032x}" for k in range(args.images)]
        for key in keys:
            boxes = rng.random((P, 4), dtype=np.float32)
            K = rng.random((P, M), dtype=np.float32)
            refine = rng.random((P, R), dtype=np.float32)
            _write_arrays(root / f"{key}.npys", boxes, K, refine)
            exact.put(key, boxes, K, np.ones(P, np.float32), refine)
            q, scale = quantise_rows(K / np.sqrt(M))
            quant.put(key, boxes, q, scale, refine.astype(np.float16))
        feats = rng.normal(size=(P, D)).astype(np.float16)
        for round_ in range(3):
            seconds = dict.fromkeys(("npys float32", "store float32", "store int16",
                                     "recompute"), 0.0)
            for k, key in enumerate(keys):
                start = time.perf_counter()
                _, K, _ = _read_arrays(root / f"{key}.npys", 3)
                float(np.max(K.astype(np.float64) @ alpha))
                seconds["npys float32"] += time.perf_counter() - start
                start = time.perf_counter()
                arrays, token = exact.get(key)
                float(np.max(np.asarray(arrays["rows"], np.float64) @ alpha))
                assert exact.valid(token)
                seconds["store float32"] += time.perf_counter() - start
                start = time.perf_counter()
                arrays, token = quant.get(key)
                float(quantised_scores(arrays["rows"], arrays["scale"], beta).max())
                assert quant.valid(token)
                seconds["store int16"] += time.perf_counter() - start
                if k % 10 == 0:  # slow: a tenth of the images
                    start = time.perf_counter()
                    x = torch.from_numpy(feats.astype(np.float32))
                    for _, block in kernel.blocks(x.numpy(), centers, "cpu"):
                        block.numpy()
                    seconds["recompute"] += 10 * (time.perf_counter() - start)
            ms = {name: 1e3 * s / args.images for name, s in seconds.items()}
            print(f"round {round_ + 1}: " + ", ".join(f"{name} {v:.3f} ms"
                                                      for name, v in ms.items())
                  + " an image (read + scored)")
        for name, store in (("float32", exact), ("int16", quant)):
            print(f"store {name}: {store.slot_bytes / 1e6:.3f} MB an image "
                  f"(+ the RoI file {(root / f'{keys[0]}.npys').stat().st_size / 1e6:.2f} MB "
                  "of the float32 rows before)")


if __name__ == "__main__":
    main()
