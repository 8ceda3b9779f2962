"""Helpers shared by the format readers and the writer: error policy, parsing, box checks.

Boxes are ``(x1, y1, x2, y2)`` in 0-based inclusive pixels: inside a W x H image means
``0 <= x1 <= x2 <= W - 1`` and ``0 <= y1 <= y2 <= H - 1``.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Literal

from ..scenario import SPLITS, Frame, Scenario, ScenarioError

OnError = Literal["raise", "skip"]


class Issues:
    """Per-frame errors of one load: raised at once (``"raise"``) or recorded (``"skip"``)."""

    def __init__(self, on_error: str) -> None:
        if on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip' (found {on_error!r})")
        self.on_error = on_error
        self.skipped: list[tuple[str, str]] = []

    def report(self, file: str | Path, error: ScenarioError) -> None:
        """Raise ``error``, or record ``(file, message)`` when skipping."""
        if self.on_error == "raise":
            raise error
        self.skipped.append((str(file), str(error)))


def make_scenario(
    name: str,
    class_names: Sequence[str],
    splits: Mapping[str, Sequence[Frame]],
    metadata: Mapping[str, object],
    root: Path | None,
    issues: Issues,
    source: str | Path,
) -> Scenario:
    """Build the `Scenario`, warning once if any input was skipped."""
    if issues.skipped:
        warnings.warn(
            f"{source}: skipped {len(issues.skipped)} bad input(s); see Scenario.skipped "
            f"(first: {issues.skipped[0][1]})",
            stacklevel=3,
        )
    return Scenario(
        name=name,
        class_names=tuple(class_names),
        splits={s: tuple(splits.get(s, ())) for s in SPLITS},
        metadata=dict(metadata),
        root=root,
        skipped=tuple(issues.skipped),
    )


def check_split_keys(mapping: Mapping[str, object], argument: str) -> None:
    """Raise if ``mapping`` has a key that is not one of `SPLITS`."""
    unknown = [k for k in mapping if k not in SPLITS]
    if unknown:
        raise ValueError(f"{argument}: unknown split(s) {unknown} (expected some of {SPLITS})")


def check_class_names(names: Iterable[object], where: str) -> tuple[str, ...]:
    """Return ``names`` as a tuple of unique, non-empty, single-line strings, or raise."""
    if isinstance(names, str):
        raise ScenarioError(f"{where}: class names must be a list of strings (found a string)")
    names = tuple(names)
    if not names:
        raise ScenarioError(f"{where}: class names must not be empty")
    for i, n in enumerate(names):
        if not isinstance(n, str) or not n.strip() or n != n.strip() or "\n" in n:
            raise ScenarioError(f"{where}: class name {i} must be a non-empty string (found {n!r})")
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ScenarioError(f"{where}: duplicate class names {duplicates}")
    return names


def parse_float(value: object, where: str) -> float:
    """``float(value)`` or a `ScenarioError` naming ``where``."""
    if isinstance(value, bool):
        raise ScenarioError(f"{where}: expected a number, found {value!r}")
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ScenarioError(f"{where}: expected a number, found {value!r}") from None


def parse_int(value: object, where: str, minimum: int | None = None) -> int:
    """An integral number (``3``, ``"3"``, ``3.0``) as `int`, at least ``minimum``, or raise."""
    number = parse_float(value, where)
    if not number.is_integer():
        raise ScenarioError(f"{where}: expected an integer, found {value!r}")
    if minimum is not None and number < minimum:
        raise ScenarioError(f"{where}: expected an integer >= {minimum}, found {value!r}")
    return int(number)


def check_box(
    box: Sequence[float], width: int, height: int, where: str, tolerance: float = 0.0
) -> tuple[float, float, float, float]:
    """Validate a 0-based inclusive xyxy box in a W x H image; clip it if within ``tolerance``.

    Raises `ScenarioError` (naming ``where``) for a non-finite box, one that extends more
    than ``tolerance`` pixels past the image, or one that is degenerate (x2 < x1 or
    y2 < y1) after clipping.
    """
    x1, y1, x2, y2 = (float(v) for v in box)
    shown = f"({x1:g}, {y1:g}, {x2:g}, {y2:g})"
    if not all(math.isfinite(v) for v in (x1, y1, x2, y2)):
        raise ScenarioError(f"{where}: box {shown} is not finite")
    xmax, ymax = width - 1, height - 1
    t = tolerance
    if x1 < -t or y1 < -t or x2 > xmax + t or y2 > ymax + t:
        raise ScenarioError(
            f"{where}: box {shown} (0-based) lies outside the {width}x{height} image "
            f"(expected 0 <= x1, y1 and x2 <= {xmax}, y2 <= {ymax})"
        )
    x1, y1 = max(x1, 0.0), max(y1, 0.0)
    x2, y2 = min(x2, float(xmax)), min(y2, float(ymax))
    if x2 < x1 or y2 < y1:
        raise ScenarioError(f"{where}: box {shown} is degenerate (x2 < x1 or y2 < y1)")
    return x1, y1, x2, y2


class ExistingFiles:
    """Answers ``path in files`` from one cached listing per folder (fast for thousands)."""

    def __init__(self) -> None:
        self._listings: dict[Path, frozenset[str]] = {}

    def __contains__(self, path: object) -> bool:
        if not isinstance(path, Path):
            return False
        names = self._listings.get(path.parent)
        if names is None:
            try:
                with os.scandir(path.parent) as entries:
                    names = frozenset(e.name for e in entries if e.is_file())
            except OSError:
                names = frozenset()
            self._listings[path.parent] = names
        return path.name in names


def read_json_object(path: Path, missing: str) -> dict:
    """The top-level JSON object of ``path``; `ScenarioError` naming the file when it is
    absent (with the ``missing`` explanation), unreadable, not JSON or not an object."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError(f"{path}: {missing}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ScenarioError(f"{path}: cannot read JSON ({error})") from None
    if not isinstance(data, dict):
        raise ScenarioError(f"{path}: expected a JSON object, found {type(data).__name__}")
    return data
