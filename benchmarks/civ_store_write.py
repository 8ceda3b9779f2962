"""A write into a full CIV rows store, and a refresh, against reading every slot header.

Builds a store of the training layout (int16 rows, ``--proposals`` RoIs, M = 1,000
centres, r = 256) holding ``--slots`` images (their slot headers written, their payloads
left zero), touches some slots, then times :meth:`RowsStore.put` of new images (each
evicts the least recently used) and :meth:`RowsStore.refresh`. Reference in the same
process: one read of every slot header (``_refresh(full=True)``), what each write and
refresh did before the file header journaled the slots written. The store lives in a
temporary folder (``--dir``), deleted at the end.

    python benchmarks/civ_store_write.py [--slots 23000] [--proposals 100] [--writes 200]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from wsl_gym.scoring import civ_store
from wsl_gym.scoring.civ_store import RowsStore


def _filled_store(path: Path, slots: int, P: int) -> RowsStore:
    """A store of ``slots`` images whose headers say they are written (payloads zero)."""
    store = RowsStore(path, "int16", P, 1000, 256, capacity=slots * 2**20)
    size = civ_store.FILE_HEADER + slots * store.slot_bytes
    with open(store.file, "r+b") as f:
        os.posix_fallocate(f.fileno(), 0, size)
        for i in range(slots):
            header = np.array([2, np.float64(1.0 + i).view(np.uint64), P, 0], np.uint64)
            f.seek(civ_store.FILE_HEADER + i * store.slot_bytes)
            f.write(header.tobytes() + f"{i:032x}".encode())
        f.seek(civ_store._TALLY)
        f.write(np.array([civ_store._TALLY_MARK, slots, 0], np.uint64).tobytes())
    return RowsStore(path, "int16", P, 1000, 256, capacity=slots * store.slot_bytes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--slots", type=int, default=23_000)
    parser.add_argument("--proposals", type=int, default=100, help="RoIs a slot holds")
    parser.add_argument("--writes", type=int, default=200)
    parser.add_argument("--dir", default=None, help="where the temporary store goes")
    args = parser.parse_args()
    folder = Path(tempfile.mkdtemp(prefix="civ-store-", dir=args.dir))
    try:
        store = _filled_store(folder / "rows", args.slots, args.proposals)
        rng = np.random.default_rng(0)
        P = args.proposals
        arrays = (rng.random((P, 4)).astype(np.float32),
                  rng.integers(-3000, 3000, (P, 1000)).astype(np.int16),
                  rng.random(P).astype(np.float32), rng.random((P, 256)).astype(np.float16))
        keys = iter(f"{k:032x}" for k in range(10**9, 2 * 10**9))
        for _ in range(args.writes):  # first writes into never-written pages: not timed
            store.put(next(keys), *arrays)
        start = time.perf_counter()
        for _ in range(args.writes):
            store.put(next(keys), *arrays)
        put = (time.perf_counter() - start) / args.writes
        start = time.perf_counter()
        for _ in range(50):
            store.refresh()
        refresh = (time.perf_counter() - start) / 50
        start = time.perf_counter()
        for _ in range(20):
            store._refresh(full=True)
        full = (time.perf_counter() - start) / 20
        print(f"{args.slots} slots of {store.slot_bytes} bytes: a write {put * 1e3:.2f} ms, "
              f"a refresh {refresh * 1e3:.3f} ms; reading every slot header "
              f"{full * 1e3:.2f} ms (ratio write / that read {put / full:.2f})")
    finally:
        shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    main()
