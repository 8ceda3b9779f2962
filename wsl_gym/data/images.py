"""Reading images from disk with clear errors: missing, unreadable, truncated, non-RGB, empty."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


class ImageError(ValueError):
    """An image file cannot be used; the message names the file and the problem."""


_JPEG_END = b"\xff\xd9"
_PNG_END = b"IEND\xaeB`\x82"


def read_image(path: str | Path) -> np.ndarray:
    """Read an 8-bit 3-channel image as (H, W, 3) uint8 RGB.

    Raises `ImageError` naming ``path`` when the file is missing, empty, truncated (a JPEG
    without its end marker, a PNG without its IEND chunk), undecodable, not 3-channel
    colour or of zero size.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise ImageError(f"{path}: cannot read image ({error.strerror or error})") from None
    if not data:
        raise ImageError(f"{path}: empty image file")
    if data[:2] == b"\xff\xd8" and not data.rstrip(b"\x00").endswith(_JPEG_END):
        raise ImageError(f"{path}: truncated JPEG (no end-of-image marker)")
    if data[:8] == b"\x89PNG\r\n\x1a\n" and not data.endswith(_PNG_END):
        raise ImageError(f"{path}: truncated PNG (no IEND chunk)")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ImageError(f"{path}: not a decodable image")
    if image.ndim != 3 or image.shape[2] != 3:
        channels = 1 if image.ndim == 2 else image.shape[2]
        raise ImageError(f"{path}: expected a 3-channel RGB image, found {channels} channel(s)")
    if image.dtype != np.uint8:
        raise ImageError(f"{path}: expected 8-bit pixels, found {image.dtype}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ImageError(f"{path}: image of zero size {image.shape[:2]}")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
