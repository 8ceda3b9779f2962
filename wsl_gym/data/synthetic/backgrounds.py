"""Backgrounds of the two domains: indoor clutter behind a teacher, and tablecloths.

All images are float32 RGB in [0, 1], shape (h, w, 3).
"""

from __future__ import annotations

import cv2
import numpy as np

CLOTHS: tuple[str, ...] = ("white", "pois", "wood", "checked", "plain")


def smooth_noise(rng: np.random.Generator, h: int, w: int, cells: int) -> np.ndarray:
    """Low-frequency noise in [-1, 1] of shape (h, w): ``cells`` random values across."""
    gh, gw = max(2, cells * h // max(w, 1)), max(2, cells)
    grid = rng.uniform(-1, 1, (gh, gw)).astype(np.float32)
    return cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)


def _muted(rng: np.random.Generator, lo: float, hi: float) -> tuple[float, float, float]:
    """A random colour pulled halfway towards grey, as indoor objects mostly are."""
    c = rng.uniform(lo, hi, 3)
    return tuple(float(x) for x in 0.5 * c + 0.5 * c.mean())


def indoor_clutter(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A room behind a teacher: wall, furniture, shelves with items, posters, the teacher's
    body, all slightly out of focus."""
    wall = np.asarray(rng.uniform(0.45, 0.85, 3), np.float32)
    img = np.broadcast_to(wall, (h, w, 3)).copy()
    img *= (1 + 0.12 * smooth_noise(rng, h, w, 4))[..., None]
    for _ in range(int(rng.integers(4, 9))):  # furniture, doors, posters
        x0, y0 = int(rng.uniform(-0.2, 0.9) * w), int(rng.uniform(-0.2, 0.8) * h)
        x1, y1 = x0 + int(rng.uniform(0.1, 0.5) * w), y0 + int(rng.uniform(0.1, 0.6) * h)
        colour = _muted(rng, 0.1, 0.9)
        cv2.rectangle(img, (x0, y0), (x1, y1), colour, -1)
        if rng.uniform() < 0.4:  # a framed poster with stripes
            for k in range(int(rng.integers(2, 6))):
                yy = y0 + (k + 1) * (y1 - y0) // 7
                cv2.line(img, (x0, yy), (x1, yy), _muted(rng, 0.0, 1.0), max(1, h // 60))
    for _ in range(int(rng.integers(1, 3))):  # shelves with small items
        y = int(rng.uniform(0.15, 0.7) * h)
        cv2.rectangle(img, (0, y), (w, y + max(2, h // 40)), (0.35, 0.25, 0.15), -1)
        x = int(rng.uniform(0, 0.1) * w)
        while x < w:
            iw, ih = int(rng.uniform(0.02, 0.07) * w), int(rng.uniform(0.04, 0.12) * h)
            colour = _muted(rng, 0.05, 0.95)
            cv2.rectangle(img, (x, y - ih), (x + iw, y), colour, -1)
            x += iw + int(rng.uniform(0.0, 0.08) * w)
    # the teacher's torso, standing behind the object
    cx = int(rng.uniform(0.3, 0.7) * w)
    shirt = _muted(rng, 0.05, 0.8)
    cv2.ellipse(img, (cx, int(h * 1.05)), (int(w * 0.32), int(h * 0.62)), 0, 180, 360, shirt, -1)
    sigma = float(rng.uniform(0.8, 2.0)) * h / 240
    img = cv2.GaussianBlur(img, (0, 0), sigma)
    return np.clip(img, 0, 1)


def tablecloth(kind: str, rng: np.random.Generator, h: int, w: int, scale: float) -> np.ndarray:
    """A table seen from above, covered by a cloth of the given kind (see `CLOTHS`).

    ``scale`` is pixels per unit of cloth pattern (the pattern period at scale 1 is ~20 px).
    """
    if kind == "white":
        base = np.array([0.9, 0.9, 0.88], np.float32) + rng.uniform(-0.03, 0.03, 3)
        img = np.broadcast_to(base.astype(np.float32), (h, w, 3)).copy()
    elif kind == "pois":
        pink = np.array([0.93, 0.68, 0.76], np.float32) + rng.uniform(-0.04, 0.04, 3)
        img = np.broadcast_to(pink.astype(np.float32), (h, w, 3)).copy()
        step = 20.0 * scale
        radius = max(1, int(round(step * rng.uniform(0.2, 0.3))))
        phase = rng.uniform(0, step, 2)
        for row, y in enumerate(np.arange(-step + phase[1], h + step, step)):
            offset = step / 2 if row % 2 else 0.0
            for x in np.arange(-step + phase[0] + offset, w + step, step):
                cv2.circle(img, (int(x), int(y)), radius, (0.97, 0.96, 0.95), -1, cv2.LINE_AA)
    elif kind == "wood":
        grain = smooth_noise(rng, h, w, 3) * 0.5 + np.sin(
            np.linspace(0, rng.uniform(20, 40), h)[:, None] + 3 * smooth_noise(rng, h, w, 5)
        )
        base = np.array([0.55, 0.38, 0.22], np.float32)
        img = base * (1 + 0.12 * grain[..., None])
    elif kind == "checked":
        c1 = rng.uniform(0.5, 0.95, 3).astype(np.float32)
        c2 = np.array([0.95, 0.95, 0.95], np.float32)
        ys, xs = np.mgrid[0:h, 0:w]
        period = 24.0 * scale
        chk = ((xs // period + ys // period) % 2).astype(np.float32)[..., None]
        img = c1 * chk + c2 * (1 - chk)
    elif kind == "plain":
        img = np.broadcast_to(rng.uniform(0.2, 0.9, 3).astype(np.float32), (h, w, 3)).copy()
    else:
        raise ValueError(f"unknown tablecloth {kind!r}; known: {CLOTHS}")
    folds = 1 + 0.07 * smooth_noise(rng, h, w, 5) + 0.02 * smooth_noise(rng, h, w, 20)
    return np.clip(img * folds[..., None], 0, 1).astype(np.float32)


def back_wall(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """The wall behind the far edge of a table."""
    colour = rng.uniform(0.35, 0.8, 3).astype(np.float32)
    img = np.broadcast_to(colour, (h, w, 3)) * (1 + 0.1 * smooth_noise(rng, h, w, 3))[..., None]
    return np.clip(cv2.GaussianBlur(img, (0, 0), 1.5), 0, 1).astype(np.float32)
