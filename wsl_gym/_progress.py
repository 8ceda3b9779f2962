"""Progress bars that show on a terminal and stay quiet under ``CI=true``."""

from __future__ import annotations

import os
import sys

from tqdm.auto import tqdm


def progress_enabled() -> bool:
    """True on an interactive terminal unless the ``CI`` environment variable is true."""
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        return False
    return sys.stderr.isatty()


def progress_bar(total: int, desc: str, enabled: bool = True) -> tqdm:
    """A tqdm bar over ``total`` items, disabled off-terminal, under CI or when not ``enabled``."""
    return tqdm(
        total=total,
        desc=desc,
        disable=not (enabled and progress_enabled()),
        unit="img",
        dynamic_ncols=True,
    )
