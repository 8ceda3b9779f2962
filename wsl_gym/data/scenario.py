"""The `Scenario`: class names and four ordered splits of annotated frames.

Boxes are float ``xyxy`` in 0-based pixel coordinates with the VOC inclusive-pixel
convention (width = x2 - x1 + 1): a box covering the whole W x H image is
``(0, 0, W - 1, H - 1)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np

SPLITS: tuple[str, ...] = ("labeled", "stream", "val", "test")
"""The four splits, in protocol order: handheld (supervised), stream (unlabeled,
time-ordered), val (env reward), test (reported only)."""


class ScenarioError(ValueError):
    """A scenario file is missing, malformed or inconsistent; the message names the file."""


@dataclass(frozen=True, eq=False)
class Frame:
    """One annotated image of a split.

    boxes: (M, 4) float32 xyxy, 0-based inclusive pixels; labels: (M,) int64 indices into
    the scenario's class names; difficult: (M,) bool. ``sequence`` and ``index`` place the
    frame in time (frames of one sequence are consecutive camera frames).
    """

    frame_id: str
    image_path: Path
    width: int
    height: int
    boxes: np.ndarray
    labels: np.ndarray
    difficult: np.ndarray
    sequence: str = "default"
    index: int = 0

    def __post_init__(self) -> None:
        boxes = np.asarray(self.boxes, dtype=np.float32).reshape(-1, 4)
        labels = np.asarray(self.labels, dtype=np.int64).reshape(-1)
        difficult = np.asarray(self.difficult, dtype=bool).reshape(-1)
        if not (len(boxes) == len(labels) == len(difficult)):
            raise ScenarioError(
                f"frame {self.frame_id!r}: boxes, labels and difficult must have the same "
                f"length (found {len(boxes)}, {len(labels)} and {len(difficult)})"
            )
        for name, array in (("boxes", boxes), ("labels", labels), ("difficult", difficult)):
            array.setflags(write=False)
            object.__setattr__(self, name, array)
        object.__setattr__(self, "image_path", Path(self.image_path))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Frame):
            return NotImplemented
        return (
            (self.frame_id, self.image_path, self.width, self.height, self.sequence, self.index)
            == (other.frame_id, other.image_path, other.width, other.height, other.sequence,
                other.index)
            and np.array_equal(self.boxes, other.boxes)
            and np.array_equal(self.labels, other.labels)
            and np.array_equal(self.difficult, other.difficult)
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class Scenario:
    """Class names, the four splits (each a tuple of frames in order) and free metadata.

    ``skipped`` lists ``(file, reason)`` for inputs dropped by a loader called with
    ``on_error="skip"``; it is empty otherwise.
    """

    name: str
    class_names: tuple[str, ...]
    splits: Mapping[str, tuple[Frame, ...]]
    metadata: Mapping[str, object] = field(default_factory=dict)
    root: Path | None = None
    skipped: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        missing = [s for s in SPLITS if s not in self.splits]
        extra = [s for s in self.splits if s not in SPLITS]
        if missing or extra:
            raise ScenarioError(
                f"scenario {self.name!r}: splits must be exactly {SPLITS} "
                f"(missing {missing}, unexpected {extra})"
            )
        object.__setattr__(self, "class_names", tuple(self.class_names))
        ordered = {s: tuple(self.splits[s]) for s in SPLITS}
        object.__setattr__(self, "splits", MappingProxyType(ordered))
        n_classes = len(self.class_names)
        for split, frames in ordered.items():
            for frame in frames:
                bad = (frame.labels < 0) | (frame.labels >= n_classes)
                if bad.any():
                    raise ScenarioError(
                        f"scenario {self.name!r}, split {split!r}, frame {frame.frame_id!r}: "
                        f"label {int(frame.labels[bad][0])} outside 0..{n_classes - 1}"
                    )

    @property
    def labeled(self) -> tuple[Frame, ...]:
        return self.splits["labeled"]

    @property
    def stream(self) -> tuple[Frame, ...]:
        return self.splits["stream"]

    @property
    def val(self) -> tuple[Frame, ...]:
        return self.splits["val"]

    @property
    def test(self) -> tuple[Frame, ...]:
        return self.splits["test"]

    def annotations(self, split: str) -> list[dict[str, np.ndarray]]:
        """Ground truth of a split in the format of `wsl_gym.metrics.evaluate_detections`."""
        return frame_annotations(self.splits[split])


def frame_annotations(frames: Sequence[Frame]) -> list[dict[str, np.ndarray]]:
    """The ``boxes``, ``labels`` and ``difficult`` flags of each frame, in the format of
    `wsl_gym.metrics.evaluate_detections`."""
    return [{"boxes": f.boxes, "labels": f.labels, "difficult": f.difficult} for f in frames]
