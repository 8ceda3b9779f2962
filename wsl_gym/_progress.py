"""Progress: a bar on a terminal, a plain line a minute in a log, nothing under ``CI=true``."""

from __future__ import annotations

import os
import sys
import time

from tqdm.auto import tqdm

LOG_INTERVAL = 60.0
"""Seconds between two progress lines off a terminal (``nohup``, a batch job's log)."""


def _under_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


class ProgressLines:
    """Progress as plain lines on stderr, at most one every ``interval`` seconds and one at
    the end (the count, elapsed time, rate and time left as tqdm words them): a log keeps
    them readable, where a bar's carriage returns would pile up on one line."""

    def __init__(self, total: int, desc: str, unit: str, interval: float = LOG_INTERVAL):
        self.total, self.desc, self.unit, self.interval = total, desc, unit, interval
        self.n, self._shown = 0, -1
        self._start = self._last = time.monotonic()

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self._last >= self.interval:
            self._write(now)

    def close(self) -> None:
        if self.n != self._shown:
            self._write(time.monotonic())

    def _write(self, now: float) -> None:
        self._last, self._shown = now, self.n
        line = tqdm.format_meter(self.n, self.total, now - self._start, prefix=self.desc,
                                 unit=self.unit, ncols=0)
        print(line, file=sys.stderr, flush=True)

    def __enter__(self) -> ProgressLines:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def progress_bar(total: int, desc: str, enabled: bool = True,
                 unit: str = "img") -> tqdm | ProgressLines:
    """Progress over ``total`` items: a tqdm bar on a terminal, :class:`ProgressLines` off
    one, nothing under CI or when not ``enabled``."""
    shown = enabled and not _under_ci()
    if shown and not sys.stderr.isatty():
        return ProgressLines(total, desc, unit)
    return tqdm(total=total, desc=desc, disable=not shown, unit=unit, dynamic_ncols=True)
