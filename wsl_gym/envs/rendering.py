"""Pictures of :class:`~wsl_gym.envs.StreamLabelingEnv`: the captioned frame that its
``render()`` returns, and :func:`episode_strip`, a policy's episode as one image (the
README's picture, written by ``docs/make_episode_strip.py``).

Everything here is deterministic: the same env, policy and seed give the same pixels.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import cv2
import numpy as np

__all__ = ["ACTION_COLOURS", "caption_band", "draw_frame", "episode_strip", "upscale"]

FONT = cv2.FONT_HERSHEY_SIMPLEX
CAPTION_SCALE = 0.5
"""Font scale of captions (about 11 px high capitals)."""
CAPTION_LINE = 20
"""Pixels per caption line."""
CAPTION_BACKGROUND = (24, 24, 24)
"""The caption band's colour (near black, so that white text reads on any frame)."""
CAPTION_TEXT = (255, 255, 255)
PASS_COLOUR = (90, 230, 90)
FAIL_COLOUR = (255, 110, 110)
ACTION_COLOURS = {0: (200, 200, 200), 1: (255, 190, 60), 2: (90, 200, 255)}
"""Caption colours of the actions skip (grey), query (amber) and pseudo-label (sky blue)."""
ACTION_NAMES = {0: "SKIP", 1: "QUERY", 2: "PSEUDO-LABEL"}
ACTION_MEANING = {0: "left unlabeled", 1: "the human labels it",
                  2: "its confident detections become labels"}


def upscale(image: np.ndarray, width: int) -> tuple[np.ndarray, float, float]:
    """``image`` resized (bilinear) to exactly ``width`` px wide, keeping its aspect, when it
    is narrower; else as it is. Returns it and the x and y scale factors."""
    h, w = image.shape[:2]
    if w >= width:
        return np.ascontiguousarray(image), 1.0, 1.0
    new_h = max(1, round(h * width / w))
    out = cv2.resize(image, (width, new_h), interpolation=cv2.INTER_LINEAR)
    return out, width / w, new_h / h


def _palette(n: int) -> list[tuple[int, int, int]]:
    hues = (np.arange(n) * 180 // max(n, 1)).astype(np.uint8)
    hsv = np.stack([hues, np.full(n, 230, np.uint8), np.full(n, 235, np.uint8)], 1)[None]
    return [tuple(int(c) for c in rgb) for rgb in cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0]]


def _luminance(rgb: Sequence[int]) -> float:
    return 0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2]


def _draw_detections(image: np.ndarray, boxes: np.ndarray, labels: np.ndarray,
                     scores: np.ndarray, class_names: Sequence[str]) -> None:
    """Boxes (in ``image``'s pixels) drawn in place: a class-coloured frame with a dark
    outline, and a filled tag ``name score`` above it (inside the image)."""
    colours = _palette(len(class_names))
    H, W = image.shape[:2]
    # worst last, so the best detection's tag is drawn on top
    for box, label, score in reversed(list(zip(boxes, labels, scores, strict=True))):
        x1, y1, x2, y2 = (int(round(v)) for v in box)
        colour = colours[int(label)]
        cv2.rectangle(image, (x1, y1), (x2, y2), (0, 0, 0), 4, cv2.LINE_AA)
        cv2.rectangle(image, (x1, y1), (x2, y2), colour, 2, cv2.LINE_AA)
        text = f"{class_names[int(label)]} {score:.2f}"
        (tw, th), base = cv2.getTextSize(text, FONT, 0.45, 1)
        tx = min(max(x1 - 1, 0), max(W - tw - 4, 0))
        ty = y1 - 3 if y1 - th - base - 3 >= 0 else min(y1 + th + 4, H - base)
        cv2.rectangle(image, (tx, ty - th - 3), (tx + tw + 4, ty + base - 1), colour, -1)
        ink = (0, 0, 0) if _luminance(colour) > 140 else (255, 255, 255)
        cv2.putText(image, text, (tx + 2, ty - 1), FONT, 0.45, ink, 1, cv2.LINE_AA)


def caption_band(width: int, lines: Sequence[Sequence[tuple[str, tuple[int, int, int]]]],
                 scale: float = CAPTION_SCALE, thickness: int = 1) -> np.ndarray:
    """A dark ``(len(lines) * CAPTION_LINE + 4, width, 3)`` uint8 band; each line is a list
    of ``(text, rgb)`` pieces written one after the other."""
    line = round(CAPTION_LINE * scale / CAPTION_SCALE)
    band = np.empty((len(lines) * line + 4, width, 3), np.uint8)
    band[:] = CAPTION_BACKGROUND
    for k, pieces in enumerate(lines):
        x, y = 6, (k + 1) * line - 2
        for text, colour in pieces:
            cv2.putText(band, text, (x, y), FONT, scale, colour, thickness, cv2.LINE_AA)
            x += cv2.getTextSize(text, FONT, scale, thickness)[0][0]
    return band


def draw_frame(image: np.ndarray, boxes: np.ndarray, labels: np.ndarray,
               scores: np.ndarray, class_names: Sequence[str],
               caption: Sequence[Sequence[tuple[str, tuple[int, int, int]]]],
               width: int = 480) -> np.ndarray:
    """``image`` (RGB uint8) upscaled to at least ``width`` px wide, its detections (boxes
    in ``image``'s pixels, VOC inclusive) drawn, under a dark caption band
    (:func:`caption_band`'s ``lines``)."""
    out, fx, fy = upscale(image, width)
    out = out.copy()
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    scaled = (boxes + 0.5) * np.array([fx, fy, fx, fy]) - 0.5
    _draw_detections(out, scaled, np.asarray(labels), np.asarray(scores), class_names)
    return np.concatenate([caption_band(out.shape[1], caption), out])


def _pick(kinds: list[str], n: int) -> list[int]:
    """``n`` steps (in episode order) that show every kind of step there is: the kinds take
    turns (the rarest first), each giving its steps evenly spread over the episode."""
    groups: dict[str, list[int]] = {}
    for t, kind in enumerate(kinds):
        groups.setdefault(kind, []).append(t)
    order = sorted(groups, key=lambda k: (len(groups[k]), k))
    quota = dict.fromkeys(order, 0)
    left = min(n, len(kinds))
    while left:
        for kind in order:
            if left and quota[kind] < len(groups[kind]):
                quota[kind] += 1
                left -= 1
    chosen = []
    for kind, q in quota.items():
        steps = groups[kind]
        chosen += [steps[(2 * k + 1) * len(steps) // (2 * q)] for k in range(q)]
    return sorted(chosen)


def episode_strip(env, policy, seed: int = 0, n_frames: int = 6, columns: int = 3,
                  options: dict | None = None, max_width: int = 1600,
                  title: str | Callable[[dict], str] | None = None
                  ) -> tuple[np.ndarray, dict[str, Any]]:
    """One episode of ``policy`` (``reset(env)``, ``predict(obs, info)`` and
    ``episode_options()``, as in :mod:`baselines.policies`) on ``env`` (made with
    ``render_mode="rgb_array"``) from ``reset(seed=seed, options=policy.episode_options()
    | options)``, as ``n_frames`` of its rendered frames tiled ``columns`` to a row.

    Each tile is ``env.render()`` of a frame before the action (its detections, CIV
    verdict, budget), with the action the policy took on it written underneath. The
    frames are picked so that every kind of step shows: queries, pseudo-labels, skips of
    frames whose detections failed CIV and other skips. Tiles shrink to keep the image
    within ``max_width``; ``title`` (or ``title(summary)``) goes in a band above. Returns
    the RGB uint8 image and a summary (``steps``, ``actions`` counts, ``picked`` steps,
    ``first_frame``, ``map_val`` at the end).
    """
    if getattr(env, "render_mode", None) != "rgb_array":
        raise ValueError("episode_strip needs an env made with render_mode='rgb_array'")
    opts = {**policy.episode_options(), **(options or {})}
    obs, info = env.reset(seed=seed, options=opts)
    policy.reset(env)
    renders, actions, kinds = [], [], []
    first_frame, terminated, truncated = info["frame_index"], False, False
    while not (terminated or truncated):
        image = env.render()
        action = int(policy.predict(obs, info))
        had_detections, civ_passed = obs[2] > 0, bool(obs[5] > 0.5)
        obs, _, terminated, truncated, info = env.step(action)
        if info["invalid_action"]:
            action = 0
        renders.append(image)
        actions.append(action)
        kinds.append(ACTION_NAMES[action] if action else
                     "SKIP-CIV-FAIL" if had_detections and not civ_passed else "SKIP")
    picked = _pick(kinds, n_frames)
    tiles = []
    for t in picked:
        a = actions[t]
        under = [[(f"-> {ACTION_NAMES[a]}", ACTION_COLOURS[a]),
                  (f"  {ACTION_MEANING[a]}", CAPTION_TEXT)]]
        band = caption_band(renders[t].shape[1], under, scale=0.6, thickness=2 if a else 1)
        tiles.append(np.concatenate([renders[t], band]))
    summary = {"steps": len(actions), "first_frame": first_frame, "picked": picked,
               "actions": {ACTION_NAMES[a]: actions.count(a) for a in sorted(set(actions))},
               "map_val": info["map_val"]}
    if callable(title):
        title = title(summary)
    return _tile(tiles, columns, max_width, title), summary


def _tile(tiles: list[np.ndarray], columns: int, max_width: int,
          title: str | None, gap: int = 6) -> np.ndarray:
    """Tiles (of one size) in rows of ``columns`` on a dark ground, shrunk (area
    interpolation) to fit ``max_width``; ``title`` in a band above."""
    h, w = max(t.shape[0] for t in tiles), max(t.shape[1] for t in tiles)
    columns = max(1, min(columns, len(tiles)))
    rows = -(-len(tiles) // columns)
    cell = min(1.0, (max_width - gap * (columns + 1)) / (columns * w))
    ch, cw = round(h * cell), round(w * cell)
    sheet = np.empty((rows * (ch + gap) + gap, columns * (cw + gap) + gap, 3), np.uint8)
    sheet[:] = CAPTION_BACKGROUND
    for k, tile in enumerate(tiles):
        if tile.shape[:2] != (ch, cw):
            tile = cv2.resize(tile, (cw, ch), interpolation=cv2.INTER_AREA)
        r, c = divmod(k, columns)
        y, x = gap + r * (ch + gap), gap + c * (cw + gap)
        sheet[y:y + ch, x:x + cw] = tile
    if title:
        band = caption_band(sheet.shape[1], [[(title, CAPTION_TEXT)]], scale=0.6)
        sheet = np.concatenate([band, sheet])
    return sheet
