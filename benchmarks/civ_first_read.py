"""What a process's first read of a stitched image's slot in a CIV rows store costs.

A fresh process that plays warm windows reads each image's slot for the first time: the
store checks the slot's checksum over its mapped pages, then CIV scores its rows
(``kernel_top``'s float32 product). This script opens a scenario's float32 rows store
(``features/civ/rows-*-float32``, filled by a full-action run) in this process, and for
``--images`` slots drawn at random (first read into the page cache, as a warm run finds
them), each read once in each way, alternating which goes first, times:

- ``mapped``: :meth:`RowsStore.get` (the checksum over the mapped pages), then the product
  from the map: what CIV does;
- ``copied``: the slot's payload read with ``pread`` into a new array, its checksum and the
  product from the copy (the same file, the kernel copying the pages instead of mapping
  them);
- ``in memory``, the reference: the checksum and the product over a copy made
  :data:`HELD` slots earlier, in this process's memory (what the bytes cost with no first
  touch).

Figures are ms a slot and each one's ratio to the reference.

    python benchmarks/civ_first_read.py [--scenario out/scenarios/large-shift] [--images 600]
"""

from __future__ import annotations

import argparse
import os
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch

from wsl_gym.scoring.civ_store import (
    _SUM,
    FILE_HEADER,
    SLOT_HEADER,
    RowsStore,
    _checksum,
    header_layout,
)

HELD = 16
"""Copies held before the reference reads them (16 slots, 24 MB, read in between)."""


def _open(scenario: Path) -> RowsStore:
    stores = sorted((scenario / "features" / "civ").glob("rows-*-float32"))
    if not stores:
        raise SystemExit(f"no float32 CIV rows store under {scenario}/features/civ: run "
                         "benchmarks/env_speed.py on it first")
    with open(stores[0] / "slots", "rb") as f:
        layout = header_layout(f.read(FILE_HEADER))
    return RowsStore(stores[0], "float32", layout["P"], layout["M"], layout["r"],
                     capacity=10**13)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="out/scenarios/large-shift")
    parser.add_argument("--images", type=int, default=600)
    args = parser.parse_args()
    torch.set_num_threads(1)
    store = _open(Path(args.scenario))
    P, M = store.layout["P"], store.layout["M"]
    rows_at = next(off for name, _, _, off in store._parts if name == "rows") - SLOT_HEADER
    words = (store.slot_bytes - SLOT_HEADER) // 8
    slots = np.random.default_rng(0).permutation(sorted(store._index.values()))
    slots = slots[:args.images].tolist()
    alpha = np.random.default_rng(1).normal(size=M).astype(np.float32)
    reader = os.open(store.file, os.O_RDONLY)

    def score(payload: np.ndarray) -> float:
        rows = np.ndarray((P, M), np.float32, buffer=payload, offset=rows_at)
        return float(np.max(rows @ alpha))

    def copy(slot: int) -> np.ndarray:
        payload = np.empty(words, np.uint64)
        os.preadv(reader, [payload], store._base(slot) + SLOT_HEADER)
        return payload

    def mapped(slot: int) -> float:
        arrays, _ = store.get(store._key_at(slot).decode())
        return float(np.max(arrays["rows"] @ alpha))

    def copied(slot: int) -> float:
        payload = copy(slot)
        assert int(_checksum(payload)) == int(store._field(slot, _SUM)[0])
        return score(payload)

    for slot in slots:  # into the page cache, as a warm run finds them; compiled loops
        _checksum(copy(slot))
    seconds = {"mapped": 0.0, "copied": 0.0, "in memory": 0.0}
    half, held = len(slots) // 2, deque()
    for k, slot in enumerate(slots):
        ways = {"mapped": mapped, "copied": copied}
        if k >= half:  # the second half: the other way first
            ways = dict(reversed(ways.items()))
        found = []
        for name, way in ways.items():
            start = time.perf_counter()
            found.append(way(slot))
            seconds[name] += time.perf_counter() - start
        assert found[0] == found[1], slot
        held.append((slot, copy(slot), found[0]))
        if len(held) > HELD:  # copied HELD slots ago: out of the CPU's caches since
            old, payload, expected = held.popleft()
            start = time.perf_counter()
            assert int(_checksum(payload)) == int(store._field(old, _SUM)[0])
            assert score(payload) == expected, old
            seconds["in memory"] += time.perf_counter() - start
    counts = {"mapped": len(slots), "copied": len(slots), "in memory": len(slots) - HELD}
    ms = {name: 1e3 * s / counts[name] for name, s in seconds.items()}
    ref = ms["in memory"]
    print(f"{len(slots)} slots of {store.slot_bytes / 1e6:.2f} MB ({store.file}): first read "
          + ", ".join(f"{name} {v:.3f} ms (ratio {v / ref:.2f})" for name, v in ms.items()))


if __name__ == "__main__":
    main()
