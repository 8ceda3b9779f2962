"""Frame sequences of the two domains, rendered with their boxes.

- `handheld_sequence`: one object large in view, held by a hand in front of indoor
  clutter, moving along one viewpoint transformation (the iCubWorld teacher-learner
  setting).
- `tabletop_sequence`: several objects standing on a table, seen by a camera that pans
  slowly over it (the robot's exploration): consecutive frames overlap heavily.

Boxes are the tight box of an object's *visible* pixels, 0-based inclusive ``xyxy``; an
object with less than `MIN_VISIBLE` of its pixels in view, or a box side under
`MIN_SIDE` of the image height, is marked difficult (ignored by the VOC metric).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from wsl_gym.data.synthetic.backgrounds import back_wall, indoor_clutter, tablecloth
from wsl_gym.data.synthetic.objects import Light, ObjectClass, Pose, render_object

MIN_VISIBLE = 0.35
MIN_SIDE = 0.025
TRANSFORMATIONS: tuple[str, ...] = ("transl", "rot2d", "rot3d", "scale", "mix")
HAND_ID = -1


@dataclass(frozen=True)
class RenderedFrame:
    """One rendered image (h, w, 3) uint8 RGB with boxes (M, 4) float32, labels (M,)
    int64 and difficult (M,) bool."""

    image: np.ndarray
    boxes: np.ndarray
    labels: np.ndarray
    difficult: np.ndarray


def composite(
    canvas: np.ndarray,
    ids: np.ndarray,
    rgb: np.ndarray,
    alpha: np.ndarray,
    x0: int,
    y0: int,
    obj_id: int,
) -> int:
    """Alpha-blend a sprite with top-left corner (x0, y0) into ``canvas`` and write
    ``obj_id`` into ``ids`` where the sprite is opaque; returns its opaque pixel count."""
    h, w = alpha.shape
    H, W = ids.shape
    cx0, cy0, cx1, cy1 = max(0, x0), max(0, y0), min(W, x0 + w), min(H, y0 + h)
    if cx0 >= cx1 or cy0 >= cy1:
        return 0
    a = alpha[cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0]
    region = canvas[cy0:cy1, cx0:cx1]
    region[:] = (
        region * (1 - a[..., None]) + rgb[cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0] * a[..., None]
    )
    opaque = a > 0.5
    ids[cy0:cy1, cx0:cx1][opaque] = obj_id
    return int(opaque.sum())


def annotate(
    ids: np.ndarray, label_of: dict[int, int], full_pixels: dict[int, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes of the visible pixels of every labeled object id present in ``ids``."""
    min_side = MIN_SIDE * ids.shape[0]
    boxes, labels, difficult = [], [], []
    for obj_id, label in label_of.items():
        mask = ids == obj_id
        count = int(mask.sum())
        if count < 4:
            continue
        rows = np.flatnonzero(mask.any(axis=1))
        cols = np.flatnonzero(mask.any(axis=0))
        box = (cols[0], rows[0], cols[-1], rows[-1])
        side = min(box[2] - box[0] + 1, box[3] - box[1] + 1)
        visible = count / max(full_pixels[obj_id], 1.0)
        boxes.append(box)
        labels.append(label)
        difficult.append(bool(visible < MIN_VISIBLE or side < min_side))
    return (
        np.asarray(boxes, np.float32).reshape(-1, 4),
        np.asarray(labels, np.int64),
        np.asarray(difficult, bool),
    )


def _to_uint8(img: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    """Sensor model: a little brightness flicker and Gaussian noise, then 8-bit."""
    img = img * np.float32(rng.uniform(0.97, 1.03))
    img += np.float32(noise) * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _draw_hand(
    canvas: np.ndarray,
    ids: np.ndarray,
    centre: np.ndarray,
    extent: float,
    angle: float,
    skin: np.ndarray,
    sleeve: np.ndarray,
) -> None:
    """A hand gripping the object from direction ``angle``: an arm from the image border,
    a palm at the object's edge and four fingers over it."""
    h, w = ids.shape
    mask = np.zeros((h, w), np.uint8)
    arm_mask = np.zeros((h, w), np.uint8)
    direction = np.array([np.cos(angle), np.sin(angle)])
    palm = centre + direction * extent * 0.55
    far = palm + direction * 2.0 * max(h, w)
    width = max(2, int(extent * 0.24))
    cv2.line(arm_mask, tuple(np.int32(palm)), tuple(np.int32(far)), 255, width * 2, cv2.LINE_AA)
    cv2.ellipse(
        mask,
        tuple(np.int32(palm)),
        (max(1, int(extent * 0.28)), max(1, int(extent * 0.36))),
        float(np.degrees(angle)),
        0,
        360,
        255,
        -1,
        cv2.LINE_AA,
    )
    normal = np.array([-direction[1], direction[0]])
    finger = max(1, int(extent * 0.085))
    for k in range(4):
        base = palm + normal * (k - 1.5) * finger * 2.1
        tip = base - direction * extent * (0.6 - 0.08 * abs(k - 1.5))
        cv2.line(mask, tuple(np.int32(base)), tuple(np.int32(tip)), 255, finger * 2, cv2.LINE_AA)
    for m, colour in ((arm_mask, sleeve), (mask, skin)):
        a = m.astype(np.float32) / 255.0
        shade = 0.85 + 0.15 * a
        canvas[:] = canvas * (1 - a[..., None]) + (colour * shade[..., None]) * a[..., None]
        ids[a > 0.5] = HAND_ID


def _wave(
    t: np.ndarray | float, rng: np.random.Generator, cycles: tuple[float, float]
) -> np.ndarray:
    """A smooth trajectory in [-1, 1]: a sine with random frequency and phase."""
    f = rng.uniform(*cycles)
    return np.sin(2 * np.pi * f * np.asarray(t) + rng.uniform(0, 2 * np.pi))


def handheld_sequence(
    classes: list[ObjectClass],
    label: int,
    transformation: str,
    n_frames: int,
    frame_step: int,
    width: int,
    height: int,
    size_range: tuple[float, float],
    light: Light,
    rng: np.random.Generator,
    noise: float = 0.012,
) -> list[RenderedFrame]:
    """Frames of object ``label`` held by a teacher, moving along ``transformation``
    (one of `TRANSFORMATIONS`); every ``frame_step``-th frame of the trajectory is kept."""
    if transformation not in TRANSFORMATIONS:
        raise ValueError(f"unknown transformation {transformation!r}; known: {TRANSFORMATIONS}")
    cls = classes[label]
    total = n_frames * frame_step
    t = np.arange(total) / max(total - 1, 1)
    mix = transformation == "mix"
    amp = 0.6 if mix else 1.0
    lo, hi = size_range
    size0 = rng.uniform(lo, hi) * height
    cx0, cy0 = rng.uniform(0.38, 0.62) * width, rng.uniform(0.4, 0.6) * height
    cx = cx0 + (
        0.2 * width * amp * _wave(t, rng, (0.5, 1.2))
        if transformation in ("transl", "mix")
        else 0.02 * width * _wave(t, rng, (0.5, 1.0))
    )
    cy = cy0 + (
        0.12 * height * amp * _wave(t, rng, (0.5, 1.2))
        if transformation in ("transl", "mix")
        else 0.02 * height * _wave(t, rng, (0.5, 1))
    )
    roll = rng.uniform(-0.2, 0.2) + (
        1.2 * amp * _wave(t, rng, (0.4, 1.0)) if transformation in ("rot2d", "mix") else 0 * t
    )
    yaw0 = rng.uniform(0, 2 * np.pi)
    yaw = yaw0 + (
        rng.choice([-1, 1]) * 2 * np.pi * rng.uniform(0.7, 1.3) * t * amp
        if transformation in ("rot3d", "mix")
        else 0.25 * _wave(t, rng, (0.3, 0.8))
    )
    pitch = np.clip(
        0.12 + (0.25 * _wave(t, rng, (0.5, 1.0)) if transformation in ("rot3d", "mix") else 0 * t),
        0,
        0.5,
    )
    if transformation in ("scale", "mix"):
        size = lo * height + (hi - lo) * height * (0.5 + 0.5 * amp * _wave(t, rng, (0.4, 0.9)))
    else:
        size = np.full(total, size0)
    pad = int(0.08 * max(width, height))
    background = indoor_clutter(rng, height + 2 * pad, width + 2 * pad)
    bx = pad + 0.6 * pad * _wave(t, rng, (0.2, 0.6))
    by = pad + 0.4 * pad * _wave(t, rng, (0.2, 0.6))
    hand_angle = (
        rng.uniform(0.2 * np.pi, 0.8 * np.pi)
        if rng.uniform() < 0.7
        else rng.choice([0.0, np.pi]) + rng.uniform(-0.3, 0.3)
    )
    skin = np.asarray(
        cv2.cvtColor(
            np.array(
                [[[rng.uniform(15, 30), rng.uniform(0.3, 0.6), rng.uniform(0.45, 0.95)]]],
                np.float32,
            ),
            cv2.COLOR_HSV2RGB,
        )[0, 0]
    )
    sleeve = rng.uniform(0.05, 0.8, 3).astype(np.float32)
    frames = []
    for k in range(0, total, frame_step):
        x0, y0 = int(round(bx[k])), int(round(by[k]))
        canvas = background[y0 : y0 + height, x0 : x0 + width].copy()
        ids = np.zeros((height, width), np.int16)
        pose = Pose(
            yaw=float(yaw[k]), pitch=float(pitch[k]), roll=float(roll[k] + rng.normal(0, 0.02))
        )
        rgb, alpha = render_object(cls, float(size[k]), pose, light)
        sh, sw = alpha.shape
        px = int(round(cx[k] + rng.normal(0, 1.0) - sw / 2))
        py = int(round(cy[k] + rng.normal(0, 1.0) - sh / 2))
        full = float((alpha > 0.5).sum())
        composite(canvas, ids, rgb, alpha, px, py, 1)
        _draw_hand(
            canvas,
            ids,
            np.array([px + sw / 2, py + sh / 2]),
            max(sw, sh) / 2 + 2,
            hand_angle - float(roll[k]) * 0.3,
            skin,
            sleeve,
        )
        boxes, labels, difficult = annotate(ids, {1: label}, {1: full})
        frames.append(RenderedFrame(_to_uint8(canvas, rng, noise), boxes, labels, difficult))
    return frames


@dataclass(frozen=True)
class _Placed:
    obj_id: int
    label: int
    rgb: np.ndarray
    alpha: np.ndarray
    x0: int
    y0: int


def tabletop_sequence(
    classes: list[ObjectClass],
    labels: list[int],
    distractors: list[ObjectClass],
    cloth: str,
    n_frames: int,
    frame_step: int,
    width: int,
    height: int,
    size_range: tuple[float, float],
    pitch: float,
    light: Light,
    rng: np.random.Generator,
    noise: float = 0.012,
    canvas_scale: float = 1.7,
) -> list[RenderedFrame]:
    """Frames of a camera panning slowly over a table holding the objects ``labels``
    (indices into ``classes``) and unlabeled ``distractors`` on a ``cloth``."""
    ch, cw = int(height * canvas_scale), int(width * canvas_scale)
    canvas = tablecloth(cloth, rng, ch, cw, scale=height / 240)
    ids = np.zeros((ch, cw), np.int16)
    wall = int(rng.uniform(0.1, 0.2) * ch) if rng.uniform() < 0.4 else 0
    if wall:
        canvas[:wall] = back_wall(rng, wall, cw)
    items = [(i + 1, lab, classes[lab]) for i, lab in enumerate(labels)]
    items += [(-2 - i, -1, d) for i, d in enumerate(distractors)]
    placed: list[tuple[float, float, float, int, int, ObjectClass]] = []
    for obj_id, lab, cls in items:
        for _ in range(50):
            x = rng.uniform(0.12, 0.88) * cw
            y = rng.uniform(max(0.15, wall / ch + 0.12), 0.9) * ch
            size = rng.uniform(*size_range) * height * (0.85 + 0.3 * y / ch)
            if all(np.hypot(x - px, y - py) > 0.55 * (size + ps) for px, py, ps, *_ in placed):
                break
        placed.append((x, y, size, obj_id, lab, cls))
    placed.sort(key=lambda p: p[1])  # far (top) first, near ones occlude them
    full_pixels: dict[int, float] = {}
    label_of: dict[int, int] = {}
    shadow = np.zeros((ch, cw), np.float32)
    sprites = []
    for x, y, size, obj_id, lab, cls in placed:
        pose = Pose(
            yaw=rng.uniform(0, 2 * np.pi),
            pitch=float(np.clip(pitch + rng.normal(0, 0.05), 0, 1.2)),
            roll=rng.normal(0, 0.06),
        )
        rgb, alpha = render_object(cls, size, pose, light)
        sh, sw = alpha.shape
        x0, y0 = int(round(x - sw / 2)), int(round(y - sh))
        offset = -light.direction[0] * sw * 0.3
        cv2.ellipse(
            shadow,
            (int(x + offset), int(y - sh * 0.05)),
            (int(sw * 0.6), max(1, int(sh * 0.12))),
            0,
            0,
            360,
            1.0,
            -1,
        )
        sprites.append(_Placed(obj_id, lab, rgb, alpha, x0, y0))
    shadow = cv2.GaussianBlur(shadow, (0, 0), max(1.0, height / 120))
    canvas *= (1 - 0.35 * shadow)[..., None]
    for s in sprites:
        composite(canvas, ids, s.rgb, s.alpha, s.x0, s.y0, s.obj_id)
        if s.label >= 0:
            full_pixels[s.obj_id] = float((s.alpha > 0.5).sum())
            label_of[s.obj_id] = s.label
    total = n_frames * frame_step
    t = np.arange(total) / max(total - 1, 1)
    zoom = rng.uniform(0.95, 1.1) + 0.06 * _wave(t, rng, (0.3, 0.8))
    angle = rng.normal(0, 0.04) + 0.05 * _wave(t, rng, (0.3, 0.8))
    reach_x = (cw - width / zoom.min()) / 2 * 0.8
    reach_y = (ch - height / zoom.min()) / 2 * 0.8
    cx = cw / 2 + reach_x * _wave(t, rng, (0.4, 1.0))
    cy = ch / 2 + reach_y * _wave(t, rng, (0.4, 1.0))
    frames = []
    for k in range(0, total, frame_step):
        c, s = np.cos(angle[k]) * zoom[k], np.sin(angle[k]) * zoom[k]
        m = np.array(
            [
                [c, -s, width / 2 - c * cx[k] + s * cy[k]],
                [s, c, height / 2 - s * cx[k] - c * cy[k]],
            ],
            np.float64,
        )
        frame = cv2.warpAffine(
            canvas, m, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
        )
        frame_ids = cv2.warpAffine(
            ids,
            m,
            (width, height),
            flags=cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        scaled = {i: p * zoom[k] ** 2 for i, p in full_pixels.items()}
        boxes, labs, difficult = annotate(frame_ids, label_of, scaled)
        frames.append(RenderedFrame(_to_uint8(frame, rng, noise), boxes, labs, difficult))
    return frames
