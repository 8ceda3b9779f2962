"""Look at a scenario: per-split statistics and a contact sheet of frames with their boxes."""

from __future__ import annotations

import cv2
import numpy as np

from wsl_gym.data.boxes import box_area
from wsl_gym.data.scenario import SPLITS, Scenario


def split_stats(scenario: Scenario) -> dict[str, dict[str, object]]:
    """Per split: images, sequences, boxes (and difficult ones), boxes per class, mean box
    side sqrt(area) in pixels and mean boxes per image."""
    stats: dict[str, dict[str, object]] = {}
    for split in SPLITS:
        frames = scenario.splits[split]
        labels = np.concatenate([f.labels for f in frames]) if frames else np.zeros(0, int)
        boxes = np.concatenate([f.boxes for f in frames]) if frames else np.zeros((0, 4))
        difficult = np.concatenate([f.difficult for f in frames]) if frames else np.zeros(0, bool)
        per_class = np.bincount(labels, minlength=len(scenario.class_names))
        stats[split] = {
            "images": len(frames),
            "sequences": len({f.sequence for f in frames}),
            "boxes": int(len(labels)),
            "difficult": int(difficult.sum()),
            "boxes_per_class": {
                n: int(c) for n, c in zip(scenario.class_names, per_class, strict=True)
            },
            "mean_box_side": float(np.sqrt(box_area(boxes)).mean()) if len(boxes) else 0.0,
            "boxes_per_image": len(labels) / max(len(frames), 1),
        }
    return stats


def format_stats(scenario: Scenario, stats: dict[str, dict[str, object]]) -> str:
    """The statistics as a plain-text table: one row per split, then boxes per class."""
    lines = [
        f"scenario {scenario.name!r}: {len(scenario.class_names)} classes",
        f"{'split':<8} {'images':>7} {'seqs':>5} {'boxes':>6} {'diffic.':>7} "
        f"{'box/img':>7} {'side px':>7}",
    ]
    for split, s in stats.items():
        lines.append(
            f"{split:<8} {s['images']:>7} {s['sequences']:>5} {s['boxes']:>6} "
            f"{s['difficult']:>7} {s['boxes_per_image']:>7.2f} {s['mean_box_side']:>7.1f}"
        )
    lines.append(
        "boxes per class: "
        + ", ".join(
            f"{name} " + "/".join(str(stats[s]["boxes_per_class"][name]) for s in SPLITS)
            for name in scenario.class_names
        )
        + "  (labeled/stream/val/test)"
    )
    return "\n".join(lines)


def _palette(n: int) -> list[tuple[int, int, int]]:
    hues = (np.arange(n) * 180 // max(n, 1)).astype(np.uint8)
    hsv = np.stack([hues, np.full(n, 220, np.uint8), np.full(n, 255, np.uint8)], 1)[None]
    return [tuple(int(c) for c in rgb) for rgb in cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0]]


def draw_boxes(
    image: np.ndarray,
    boxes: np.ndarray,
    labels: np.ndarray,
    class_names: tuple[str, ...],
    difficult: np.ndarray | None = None,
    scores: np.ndarray | None = None,
) -> np.ndarray:
    """A copy of an RGB uint8 image with boxes and class names drawn (difficult: dashed grey)."""
    out = np.ascontiguousarray(image).copy()
    colours = _palette(len(class_names))
    scale = max(0.3, image.shape[0] / 600)
    for k, (box, label) in enumerate(zip(boxes, labels, strict=True)):
        x1, y1, x2, y2 = (int(round(v)) for v in box)
        hard = difficult is not None and bool(difficult[k])
        colour = (160, 160, 160) if hard else colours[int(label)]
        cv2.rectangle(out, (x1, y1), (x2, y2), colour, 1)
        text = class_names[int(label)] + (f" {scores[k]:.2f}" if scores is not None else "")
        cv2.putText(
            out, text, (x1, max(8, y1 - 2)), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA
        )
    return out


def contact_sheet(scenario: Scenario, per_split: int = 6, cell_width: int = 320) -> np.ndarray:
    """An RGB image: one row per split of ``per_split`` evenly spaced frames with boxes."""
    rows = []
    for split in SPLITS:
        frames = scenario.splits[split]
        picks = np.linspace(0, len(frames) - 1, per_split).round().astype(int) if frames else []
        cells = []
        for i in picks:
            f = frames[i]
            image = cv2.imread(str(f.image_path), cv2.IMREAD_COLOR)
            if image is None:
                raise OSError(f"cannot read image {f.image_path}")
            image = draw_boxes(
                cv2.cvtColor(image, cv2.COLOR_BGR2RGB),
                f.boxes,
                f.labels,
                scenario.class_names,
                f.difficult,
            )
            h = int(round(image.shape[0] * cell_width / image.shape[1]))
            cells.append(cv2.resize(image, (cell_width, h), interpolation=cv2.INTER_AREA))
        height = cells[0].shape[0] if cells else cell_width * 3 // 4
        cells += [np.zeros((height, cell_width, 3), np.uint8)] * (per_split - len(cells))
        label = np.zeros((height + 4, 90, 3), np.uint8)
        cv2.putText(
            label,
            split,
            (4, height // 2),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
        rows.append(np.hstack([label, *[np.pad(c, ((2, 2), (2, 2), (0, 0))) for c in cells]]))
    width = max(r.shape[1] for r in rows)
    return np.vstack([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows])
