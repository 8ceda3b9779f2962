"""Image reading: every kind of bad file gets an error naming it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from wsl_gym.data.images import ImageError, read_image


@pytest.fixture
def rgb() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 255, (12, 16, 3), dtype=np.uint8)


@pytest.mark.parametrize("ext", [".png", ".jpg"])
def test_reads_rgb(tmp_path, rgb, ext):
    path = tmp_path / f"a{ext}"
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    image = read_image(path)
    assert image.shape == (12, 16, 3) and image.dtype == np.uint8
    if ext == ".png":
        np.testing.assert_array_equal(image, rgb)


@pytest.mark.parametrize("ext", [".png", ".jpg"])
def test_truncated_file_is_named(tmp_path, rgb, ext):
    path = tmp_path / f"cut{ext}"
    ok, buf = cv2.imencode(ext, rgb)
    path.write_bytes(buf.tobytes()[: len(buf) // 2])
    with pytest.raises(ImageError, match=r"cut\.(png|jpg).*truncated"):
        read_image(path)


def test_missing_empty_garbage_grey_files_are_named(tmp_path):
    with pytest.raises(ImageError, match="nope.png"):
        read_image(tmp_path / "nope.png")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(ImageError, match="empty.png: empty"):
        read_image(tmp_path / "empty.png")
    (tmp_path / "junk.jpg").write_bytes(b"not an image at all")
    with pytest.raises(ImageError, match="junk.jpg: not a decodable"):
        read_image(tmp_path / "junk.jpg")
    cv2.imwrite(str(tmp_path / "grey.png"), np.zeros((5, 5), np.uint8))
    with pytest.raises(ImageError, match="grey.png: expected a 3-channel"):
        read_image(tmp_path / "grey.png")
    cv2.imwrite(str(tmp_path / "rgba.png"), np.zeros((5, 5, 4), np.uint8))
    with pytest.raises(ImageError, match="rgba.png: expected a 3-channel"):
        read_image(tmp_path / "rgba.png")
