"""Procedural object classes and their shaded rendering at a given pose.

An `ObjectClass` is a small set of numbers (silhouette, colours, surface pattern, a logo);
`render_object` turns one into an RGB sprite with an alpha mask for a pose
(out-of-plane yaw, camera pitch, in-plane roll) under a directional light. Surfaces carry
(u, v) coordinates, so patterns wrap around a can and a logo on its far side comes into
view when the object turns, as on a real object.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

SHAPES: tuple[str, ...] = ("can", "bottle", "cup", "ball", "box", "carton", "cone", "tube")
PATTERNS: tuple[str, ...] = (
    "plain",
    "hstripes",
    "vstripes",
    "dots",
    "checker",
    "diagonal",
    "band",
    "gradient",
)


@dataclass(frozen=True)
class ObjectClass:
    """The parameters of one procedurally generated object.

    Colours are RGB floats in [0, 1]; ``width`` is the object's width relative to its
    height; ``depth`` is a box's depth relative to its width.
    """

    name: str
    shape: str
    width: float
    depth: float
    primary: tuple[float, float, float]
    secondary: tuple[float, float, float]
    accent: tuple[float, float, float]
    pattern: str
    frequency: int
    logo_u: float
    logo_v: float
    logo_radius: float
    shininess: float


@dataclass(frozen=True)
class Pose:
    """Viewing angles in radians: yaw about the object's axis, camera pitch (elevation
    above the object's equator, shows the top), roll in the image plane."""

    yaw: float = 0.0
    pitch: float = 0.0
    roll: float = 0.0


@dataclass(frozen=True)
class Light:
    """A directional light (unit vector towards the light, camera frame: x right, y up,
    z to the camera), its ambient share and a colour tint multiplying every channel."""

    direction: tuple[float, float, float] = (-0.4, 0.5, 0.77)
    ambient: float = 0.35
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    rgb = cv2.cvtColor(np.array([[[h * 360.0, s, v]]], np.float32), cv2.COLOR_HSV2RGB)[0, 0]
    return tuple(float(c) for c in rgb)


def _random_colour(rng: np.random.Generator) -> tuple[float, float, float]:
    return _hsv(rng.uniform(), rng.uniform(0.35, 1.0), rng.uniform(0.35, 0.95))


def make_classes(
    n: int, rng: np.random.Generator, prefix: str = "obj", sibling_every: int = 4
) -> list[ObjectClass]:
    """Draw ``n`` distinct object classes; every ``sibling_every``-th one is a near copy of
    an earlier class (same silhouette and pattern, other colours or logo), so that
    telling classes apart is not trivial."""
    classes: list[ObjectClass] = []
    for i in range(n):
        if sibling_every and i % sibling_every == sibling_every - 1 and classes:
            base = classes[int(rng.integers(len(classes)))]
            if rng.uniform() < 0.5:
                hue_shift = rng.uniform(0.12, 0.25) * rng.choice([-1, 1])
                h, s, v = cv2.cvtColor(np.array([[base.primary]], np.float32), cv2.COLOR_RGB2HSV)[
                    0, 0
                ]
                primary = _hsv(((h / 360.0) + hue_shift) % 1.0, s, v)
                cls = replace(base, primary=primary)
            else:
                cls = replace(
                    base,
                    accent=_random_colour(rng),
                    logo_u=float(rng.uniform()),
                    pattern=str(rng.choice(PATTERNS)),
                )
            classes.append(replace(cls, name=f"{prefix}_{i:02d}"))
            continue
        shape = str(SHAPES[i % len(SHAPES)] if i < len(SHAPES) else rng.choice(SHAPES))
        width_range = {
            "can": (0.45, 0.75),
            "bottle": (0.3, 0.45),
            "cup": (0.6, 0.95),
            "ball": (1.0, 1.0),
            "box": (0.55, 0.85),
            "carton": (0.35, 0.55),
            "cone": (0.5, 0.8),
            "tube": (0.18, 0.3),
        }[shape]
        classes.append(
            ObjectClass(
                name=f"{prefix}_{i:02d}",
                shape=shape,
                width=float(rng.uniform(*width_range)),
                depth=float(rng.uniform(0.3, 0.8)),
                primary=_random_colour(rng),
                secondary=_random_colour(rng),
                accent=_random_colour(rng),
                pattern=str(rng.choice(PATTERNS)),
                frequency=int(rng.integers(2, 7)),
                logo_u=float(rng.uniform()),
                logo_v=float(rng.uniform(0.3, 0.7)),
                logo_radius=float(rng.uniform(0.08, 0.16)),
                shininess=float(rng.uniform(0.0, 0.5)),
            )
        )
    return classes


def _pattern(cls: ObjectClass, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Surface colour (H, W, 3) at surface coordinates u (wraps around) and v (0 top, 1 bottom)."""
    p, s, a = (np.asarray(c, np.float32) for c in (cls.primary, cls.secondary, cls.accent))
    f = cls.frequency
    if cls.pattern == "hstripes":
        w = (np.floor(v * f * 2) % 2)[..., None]
    elif cls.pattern == "vstripes":
        w = (np.floor(u * f * 4) % 2)[..., None]
    elif cls.pattern == "dots":
        du = (u * f * 4) % 1 - 0.5
        dv = (v * f * 2) % 1 - 0.5
        w = (du**2 + dv**2 < 0.09)[..., None].astype(np.float32)
    elif cls.pattern == "checker":
        w = ((np.floor(u * f * 4) + np.floor(v * f * 2)) % 2)[..., None]
    elif cls.pattern == "diagonal":
        w = (np.floor((u * 4 + v) * f) % 2)[..., None]
    elif cls.pattern == "band":
        w = (np.abs(v - 0.5) < 0.18)[..., None].astype(np.float32)
    elif cls.pattern == "gradient":
        w = v[..., None]
    else:
        w = np.zeros(u.shape + (1,), np.float32)
    colour = p * (1 - w) + s * w
    du = np.minimum(np.abs(u - cls.logo_u), 1 - np.abs(u - cls.logo_u)) * 4.0
    logo = (du**2 + ((v - cls.logo_v) / 1.0) ** 2) < cls.logo_radius**2
    return np.where(logo[..., None], a, colour).astype(np.float32)


def _shade(normal: np.ndarray, light: Light, shininess: float) -> np.ndarray:
    """Lambert + a little Blinn-Phong highlight; normal: (..., 3) unit vectors."""
    d = np.asarray(light.direction, np.float32)
    d = d / np.linalg.norm(d)
    diffuse = np.clip(normal @ d, 0.0, 1.0)
    half = d + np.array([0.0, 0.0, 1.0], np.float32)
    half /= np.linalg.norm(half)
    specular = shininess * np.clip(normal @ half, 0.0, 1.0) ** 24
    return (light.ambient + (1 - light.ambient) * diffuse)[..., None], specular[..., None]


def _profile(cls: ObjectClass, v: np.ndarray) -> np.ndarray:
    """Radius (relative to the half width) of a surface of revolution at height v in [0, 1]."""
    if cls.shape == "bottle":
        neck = np.clip((0.35 - v) / 0.15, 0, 1)
        return 1.0 - 0.6 * neck
    if cls.shape == "cup":
        return 1.0 - 0.2 * v
    if cls.shape == "cone":
        return 0.25 + 0.75 * v
    if cls.shape == "ball":
        return np.sqrt(np.clip(1 - (2 * v - 1) ** 2, 0, 1))
    return np.ones_like(v)


def render_object(
    cls: ObjectClass, size: float, pose: Pose, light: Light, supersample: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """Render ``cls`` so that its height is ``size`` pixels.

    Returns ``rgb`` (h, w, 3) float32 in [0, 1] and ``alpha`` (h, w) float32 in [0, 1],
    the sprite already rolled in the image plane and antialiased.
    """
    ss = supersample
    height = max(4.0, size * ss * np.cos(pose.pitch) * (0.85 if cls.shape == "ball" else 1.0))
    half_w = max(2.0, size * ss * cls.width / 2)
    top = half_w * np.sin(pose.pitch) * (cls.depth if cls.shape in ("box", "carton") else 1.0)
    pad = 2
    h_px = int(np.ceil(height + 2 * top)) + 2 * pad
    w_px = int(np.ceil(2 * half_w * (1.5 if cls.shape in ("box", "carton") else 1.0))) + 2 * pad
    ys, xs = np.mgrid[0:h_px, 0:w_px].astype(np.float32)
    x = (xs - w_px / 2 + 0.5) / half_w
    v = (ys - pad - top) / height
    inside_v = (v >= 0) & (v <= 1)
    rgb = np.zeros((h_px, w_px, 3), np.float32)
    alpha = np.zeros((h_px, w_px), np.float32)
    if cls.shape in ("box", "carton"):
        body, u, normal = _box_faces(cls, x, pose.yaw)
    else:
        r = _profile(cls, np.clip(v, 0, 1))
        body = np.abs(x) < r
        sin_t = np.clip(x / np.maximum(r, 1e-3), -1, 1)
        theta = np.arcsin(sin_t)
        u = ((theta + pose.yaw) / (2 * np.pi)) % 1.0
        normal = np.stack([sin_t, np.zeros_like(sin_t), np.cos(theta)], axis=-1)
        if cls.shape == "ball":
            ny = 1 - 2 * np.clip(v, 0, 1)
            normal = np.stack([sin_t * r, ny, np.cos(theta) * r], axis=-1)
            normal /= np.linalg.norm(normal, axis=-1, keepdims=True) + 1e-6
    body &= inside_v
    shade, spec = _shade(normal.astype(np.float32), light, cls.shininess)
    colour = _pattern(cls, u, np.clip(v, 0, 1)) * shade + spec
    rgb[body] = colour[body]
    alpha[body] = 1.0
    if pose.pitch > 0.02 and cls.shape != "ball":
        _draw_top(cls, rgb, alpha, w_px / 2, pad + top, half_w, top, pose.yaw, light)
    if cls.shape == "cup":
        _draw_handle(cls, rgb, alpha, w_px / 2, pad + top, half_w, height, pose.yaw, light)
    rgb = np.clip(rgb * np.asarray(light.tint, np.float32), 0, 1)
    rgb, alpha = _roll(rgb, alpha, np.degrees(pose.roll))
    out_w = max(1, int(round(alpha.shape[1] / ss)))
    out_h = max(1, int(round(alpha.shape[0] / ss)))
    premult = cv2.resize(rgb * alpha[..., None], (out_w, out_h), interpolation=cv2.INTER_AREA)
    alpha = cv2.resize(alpha, (out_w, out_h), interpolation=cv2.INTER_AREA)
    rgb = premult / np.maximum(alpha[..., None], 1e-4)
    return np.clip(rgb, 0, 1).astype(np.float32), np.clip(alpha, 0, 1).astype(np.float32)


def _box_faces(
    cls: ObjectClass, x: np.ndarray, yaw: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which vertical face of a cuboid each column sees, its u coordinate and normal."""
    w, d = 1.0, cls.depth
    corners = np.array([[-w, -d], [w, -d], [w, d], [-w, d]], np.float32)
    c, s = np.cos(yaw), np.sin(yaw)
    rot = corners @ np.array([[c, -s], [s, c]], np.float32).T  # (x, z): z towards camera
    lengths = np.array([2 * w, 2 * d, 2 * w, 2 * d], np.float32)
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]]) / lengths.sum()
    body = np.zeros(x.shape, bool)
    u = np.zeros(x.shape, np.float32)
    normal = np.zeros(x.shape + (3,), np.float32)
    for k in range(4):
        a, b = rot[k], rot[(k + 1) % 4]
        edge = b - a
        n = np.array([edge[1], -edge[0]], np.float32)  # outward for this winding
        n /= np.linalg.norm(n)
        if n[1] <= 1e-3:  # facing away from the camera
            continue
        lo, hi = sorted((a[0], b[0]))
        cols = (x >= lo) & (x < hi)
        t = (x - a[0]) / (edge[0] if abs(edge[0]) > 1e-6 else 1e-6)
        body |= cols
        u = np.where(cols, starts[k] + np.clip(t, 0, 1) * lengths[k] / lengths.sum(), u)
        normal[cols] = (n[0], 0.0, n[1])
    return body, u, normal


def _draw_top(
    cls: ObjectClass,
    rgb: np.ndarray,
    alpha: np.ndarray,
    cx: float,
    y0: float,
    half_w: float,
    top: float,
    yaw: float,
    light: Light,
) -> None:
    """The top face seen from above: an ellipse, or the rotated footprint of a box."""
    shade, _ = _shade(np.array([0.0, 0.8, 0.6], np.float32), light, 0.0)
    colour = tuple(float(c) for c in np.asarray(cls.secondary) * shade[0])
    mask = np.zeros(alpha.shape, np.uint8)
    scale = 16
    if cls.shape in ("box", "carton"):
        corners = np.array([[-1, -cls.depth], [1, -cls.depth], [1, cls.depth], [-1, cls.depth]])
        c, s = np.cos(yaw), np.sin(yaw)
        rot = corners @ np.array([[c, -s], [s, c]]).T
        pts = np.stack([cx + rot[:, 0] * half_w, y0 - rot[:, 1] * top / cls.depth], axis=1)
        cv2.fillConvexPoly(mask, np.round(pts * scale).astype(np.int32), 1, cv2.LINE_8, 4)
    else:
        radius = float(_profile(cls, np.array([0.0]))[0]) * half_w
        axes = (int(radius * scale), int(max(1.0, top) * scale))
        cv2.ellipse(mask, (int(cx * scale), int(y0 * scale)), axes, 0, 0, 360, 1, -1, cv2.LINE_8, 4)
    sel = mask.astype(bool)
    rgb[sel] = colour
    alpha[sel] = 1.0


def _draw_handle(
    cls: ObjectClass,
    rgb: np.ndarray,
    alpha: np.ndarray,
    cx: float,
    y0: float,
    half_w: float,
    height: float,
    yaw: float,
    light: Light,
) -> None:
    """A mug's handle: a ring whose side and visibility follow the yaw."""
    side = np.sin(yaw)
    if abs(side) < 0.25:
        return
    shade, _ = _shade(np.array([np.sign(side) * 0.7, 0.0, 0.7], np.float32), light, 0.0)
    colour = tuple(float(c) for c in np.asarray(cls.primary) * shade[0])
    hx = cx + np.sign(side) * half_w * (0.9 + 0.25 * abs(side))
    centre = (int(round(hx)), int(round(y0 + height * 0.45)))
    axes = (max(1, int(half_w * 0.35 * abs(side))), max(1, int(height * 0.22)))
    thickness = max(1, int(half_w * 0.14))
    mask = np.zeros(alpha.shape, np.uint8)
    cv2.ellipse(mask, centre, axes, 0, 0, 360, 1, thickness)
    sel = mask.astype(bool) & (alpha < 0.5)
    rgb[sel] = colour
    alpha[sel] = 1.0


def _roll(rgb: np.ndarray, alpha: np.ndarray, degrees: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotate the sprite in the image plane, growing the canvas so nothing is cut."""
    if abs(degrees) < 0.5:
        return rgb, alpha
    h, w = alpha.shape
    m = cv2.getRotationMatrix2D((w / 2, h / 2), degrees, 1.0)
    cos, sin = abs(m[0, 0]), abs(m[0, 1])
    nw, nh = int(np.ceil(h * sin + w * cos)), int(np.ceil(h * cos + w * sin))
    m[0, 2] += nw / 2 - w / 2
    m[1, 2] += nh / 2 - h / 2
    rgb = cv2.warpAffine(rgb, m, (nw, nh), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))
    alpha = cv2.warpAffine(alpha, m, (nw, nh), flags=cv2.INTER_LINEAR, borderValue=0)
    return rgb, alpha
