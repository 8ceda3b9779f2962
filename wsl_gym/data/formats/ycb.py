"""A scenario from the YCB-Video layout: `load_ycb`.

Frames are ``ROOT/data/NNNN/XXXXXX-color.png`` (or ``ROOT/NNNN/...`` when there is no
``data/`` folder) with ``XXXXXX-box.txt`` beside each: one ``class_name x1 y1 x2 y2`` line
per object, 0-based pixel coordinates. A box may extend up to `CLIP_TOLERANCE` pixels past
the image and is then clipped to it; further out is an error.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

from ..scenario import SPLITS, Frame, Scenario, ScenarioError
from ._common import (
    Issues,
    OnError,
    check_box,
    check_class_names,
    check_split_keys,
    make_scenario,
    parse_float,
)

CLIP_TOLERANCE = 1.0
"""Pixels a YCB box may extend past the image before it is an error (it is clipped)."""

_COLOR = re.compile(r"(\d+)-color\.png")


class _RawFrame(NamedTuple):
    """A frame read from disk whose class names are not yet mapped to labels."""

    frame_id: str
    image_path: Path
    box_path: Path
    width: int
    height: int
    sequence: str
    index: int
    objects: list[tuple[int, str, tuple[float, float, float, float]]]  # (line, name, box)


def load_ycb(
    root: str | Path,
    splits: Mapping[str, Sequence[str]],
    class_names: Sequence[str] | None = None,
    frame_step: int = 1,
    ignore_unknown_classes: bool = False,
    on_error: OnError = "raise",
    *,
    name: str | None = None,
) -> Scenario:
    """Load a scenario from YCB-Video sequences; each split lists ``"NNNN"`` or ``"NNNN/XXXXXX"``.

    A sequence id stands for its frames in index order, every ``frame_step``-th kept; a
    missing split is empty. Class names are ``class_names``, else ``ROOT/classes.txt``
    (or ``ROOT/image_sets/classes.txt``), else the sorted names found. With
    ``ignore_unknown_classes`` boxes of other classes are dropped. With ``on_error="skip"``
    bad frames are left out and listed in ``Scenario.skipped``; a missing sequence folder
    or a malformed split entry always raises.
    """
    root = Path(root)
    check_split_keys(splits, "load_ycb: splits")
    if isinstance(frame_step, bool) or not isinstance(frame_step, int) or frame_step < 1:
        raise ValueError(f"load_ycb: frame_step must be an int >= 1 (found {frame_step!r})")
    base = root / "data" if (root / "data").is_dir() else root
    issues = Issues(on_error)
    first_split: dict[str, str] = {}
    raw: dict[str, list[_RawFrame]] = {}
    for split in SPLITS:
        raw[split] = []
        for sequence, stem in _expand(base, split, splits.get(split, ()), frame_step):
            color = base / sequence / f"{stem}-color.png"
            frame_id = f"{sequence}/{stem}"
            if frame_id in first_split:
                issues.report(color, ScenarioError(
                    f"{color}: frame {frame_id!r} listed twice "
                    f"(in splits {first_split[frame_id]!r} and {split!r})"
                ))
                continue
            first_split[frame_id] = split
            try:
                raw[split].append(_read_raw(color, sequence, stem))
            except ScenarioError as error:
                issues.report(color, error)
    names = _class_names(root, class_names, raw)
    label_of = {n: i for i, n in enumerate(names)}
    frames: dict[str, list[Frame]] = {s: [] for s in SPLITS}
    for split, items in raw.items():
        for item in items:
            try:
                frames[split].append(_to_frame(item, label_of, ignore_unknown_classes))
            except ScenarioError as error:
                issues.report(item.image_path, error)
    metadata = {"source_format": "ycb-video", "frame_step": frame_step,
                "ignore_unknown_classes": ignore_unknown_classes}
    name = root.name if name is None else name
    return make_scenario(name, names, frames, metadata, root, issues, root)


def _expand(
    base: Path, split: str, entries: Sequence[str], frame_step: int
) -> list[tuple[str, str]]:
    """``(sequence, frame stem)`` pairs of a split's entries, in order."""
    if isinstance(entries, str):
        raise ValueError(f"load_ycb: splits[{split!r}] must be a list of ids, not a string")
    pairs = []
    for entry in entries:
        parts = entry.strip("/").split("/") if isinstance(entry, str) else []
        if len(parts) == 2 and parts[1].isdigit():
            pairs.append((parts[0], parts[1]))
        elif len(parts) == 1 and parts[0]:
            folder = base / parts[0]
            try:
                with os.scandir(folder) as it:
                    found = [m[1] for e in it if (m := _COLOR.fullmatch(e.name))]
            except OSError:
                raise ScenarioError(
                    f"{folder}: sequence folder not found (listed in split {split!r})"
                ) from None
            if not found:
                raise ScenarioError(f"{folder}: no *-color.png frames in this sequence folder")
            found.sort(key=int)
            pairs.extend((parts[0], stem) for stem in found[::frame_step])
        else:
            raise ScenarioError(
                f"{base}: split {split!r} entry {entry!r} must be 'NNNN' or 'NNNN/XXXXXX'"
            )
    return pairs


def _read_raw(color: Path, sequence: str, stem: str) -> _RawFrame:
    """Image size (from the PNG header) and the box file's objects of one frame."""
    from PIL import Image  # pillow is needed only by this reader

    try:
        with Image.open(color) as image:
            width, height = image.size
    except FileNotFoundError:
        raise ScenarioError(f"{color}: image file not found") from None
    except OSError as error:
        raise ScenarioError(f"{color}: cannot read image header ({error})") from None
    box_path = color.with_name(f"{stem}-box.txt")
    try:
        lines = box_path.read_text(encoding="utf-8").splitlines()
    except OSError as error:
        raise ScenarioError(f"{box_path}: cannot read box file ({error.strerror})") from None
    objects = []
    for n, line in enumerate(lines, 1):
        fields = line.split()
        if not fields:
            continue
        where = f"{box_path}: line {n}"
        if len(fields) != 5:
            raise ScenarioError(f"{where}: expected 'class_name x1 y1 x2 y2' (found {line!r})")
        box = [parse_float(v, where) for v in fields[1:]]
        objects.append((n, fields[0], check_box(box, width, height, where, CLIP_TOLERANCE)))
    frame_id = f"{sequence}/{stem}"
    return _RawFrame(frame_id, color, box_path, width, height, sequence, int(stem), objects)


def _class_names(
    root: Path, given: Sequence[str] | None, raw: Mapping[str, list[_RawFrame]]
) -> tuple[str, ...]:
    """The given class names, else those of classes.txt, else the sorted names found."""
    if given is not None:
        return check_class_names(given, "load_ycb: class_names")
    for path in (root / "classes.txt", root / "image_sets" / "classes.txt"):
        if path.is_file():
            lines = path.read_text(encoding="utf-8").splitlines()
            return check_class_names([s.strip() for s in lines if s.strip()], str(path))
    found = {name for items in raw.values() for item in items for _, name, _ in item.objects}
    return check_class_names(sorted(found), f"{root}: class names found in box files")


def _to_frame(item: _RawFrame, label_of: Mapping[str, int], ignore_unknown: bool) -> Frame:
    """The `Frame` of a raw frame, its class names mapped to labels."""
    boxes, labels = [], []
    for line, name, box in item.objects:
        if name in label_of:
            boxes.append(box)
            labels.append(label_of[name])
        elif not ignore_unknown:
            raise ScenarioError(
                f"{item.box_path}: line {line}: unknown class {name!r} "
                f"(pass ignore_unknown_classes=True to drop it)"
            )
    return Frame(item.frame_id, item.image_path, item.width, item.height, boxes, labels,
                 [False] * len(labels), item.sequence, item.index)
