"""The frozen first stage of the detector: backbone + class-agnostic RPN + RoIAlign.

`FeatureExtractor.extract` turns images (arrays, in memory: CIV feeds it stitched images)
into, per image, 300 proposals with their objectness, one pooled feature vector per
proposal, an image-level feature (global average of the stride-32 map) and the feature
vectors of any extra boxes given (ground-truth boxes, pasted boxes). Images are resized so
that their height is ``input_height`` (the RPN's anchors are in those pixels); all boxes in
and out are in the original image's pixels, VOC inclusive convention.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from wsl_gym._device import checked_device
from wsl_gym.features.backbone import EfficientNetLite0, load_backbone
from wsl_gym.features.roi_align import roi_align
from wsl_gym.features.rpn import (
    DEFAULT_RPN_WEIGHTS,
    RPNHead,
    fuse_maps,
    grid_anchors,
    load_rpn,
    proposals,
)


@dataclass(frozen=True)
class ExtractorConfig:
    """How features are computed. ``roi_maps``: (backbone map, RoIAlign output side) pairs
    whose pooled cells are concatenated into a RoI's feature vector.

    The default, 4x4 cells of the stride-8 map + 2x2 of the stride-16 map (1,088 dims),
    keeps a RoI's vector close to its own pixels: the same object crop pasted into another
    image moves it by 0.56 of the median distance between different objects (0.71 with
    the earlier 3x3 stride-16 + 1x1 stride-32 cells), which cross-image validation needs.
    """

    backbone: str = "efficientnet_lite0"
    input_height: int = 240
    roi_maps: tuple[tuple[str, int], ...] = (("stride8", 4), ("stride16", 2))
    sampling_ratio: int = 2
    image_map: str = "stride32"
    batch_size: int = 8


@dataclass(frozen=True)
class ImageFeatures:
    """What the detector needs of one image.

    boxes: (P, 4) float32 proposals, descending objectness; objectness: (P,) float32 in
    [0, 1]; roi_features: (P, D) float32; image_feature: (F,) float32; extra_features:
    (E, D) float32, one row per extra box given to `FeatureExtractor.extract`.
    """

    boxes: np.ndarray
    objectness: np.ndarray
    roi_features: np.ndarray
    image_feature: np.ndarray
    extra_features: np.ndarray


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def to_input_boxes(boxes: np.ndarray, scale: float) -> np.ndarray:
    """Inclusive-pixel boxes of an image -> those of the image resized by ``scale``."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    return np.concatenate([b[:, :2] * scale, (b[:, 2:] + 1) * scale - 1], axis=1)


def from_input_boxes(boxes: np.ndarray, scale: float) -> np.ndarray:
    """Inverse of `to_input_boxes`."""
    return to_input_boxes(boxes, 1.0 / scale)


def check_extract_inputs(
    images: np.ndarray | Sequence[np.ndarray], extra_boxes: Sequence[np.ndarray | None] | None
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Validate `extract`'s arguments: a list of uint8 RGB (H, W, 3) images with H, W > 0
    (or one such array) and one (E_i, 4) finite box array or None per image. Returns the
    images and the extra boxes as (E_i, 4) float64 arrays."""
    if isinstance(images, np.ndarray) and images.ndim == 3:
        images = [images]
    images = list(images)
    extra = [None] * len(images) if extra_boxes is None else list(extra_boxes)
    if len(extra) != len(images):
        raise ValueError(f"extra_boxes must have one entry per image "
                         f"(found {len(extra)} for {len(images)} images)")
    boxes = []
    for i, (im, e) in enumerate(zip(images, extra, strict=True)):
        if not isinstance(im, np.ndarray) or im.dtype != np.uint8 or im.ndim != 3 \
                or im.shape[2] != 3 or min(im.shape[:2]) == 0:
            found = f"{im.dtype} {im.shape}" if isinstance(im, np.ndarray) else type(im).__name__
            raise ValueError(f"image {i}: expected uint8 RGB (H, W, 3) with H, W > 0, "
                             f"found {found}")
        b = np.zeros((0, 4)) if e is None else np.asarray(e, np.float64)
        if b.ndim != 2 or b.shape[1] != 4 or not np.isfinite(b).all():
            raise ValueError(f"extra_boxes[{i}]: expected finite (E, 4) boxes, "
                             f"found shape {b.shape}")
        boxes.append(b)
    return images, boxes


def same_size_batches(images: Sequence[np.ndarray], batch_size: int) -> list[tuple[int, int]]:
    """(start, stop) runs of consecutive same-size images, at most ``batch_size`` long, so
    that a batch never needs padding and features never depend on the neighbours."""
    runs, start = [], 0
    while start < len(images):
        stop = start + 1
        while (stop < len(images) and stop - start < batch_size
               and images[stop].shape == images[start].shape):
            stop += 1
        runs.append((start, stop))
        start = stop
    return runs


class FeatureExtractor:
    """Frozen backbone + RPN + RoIAlign; see the module docstring.

    ``rpn_weights=None`` builds an extractor without proposals (`backbone_maps` only, as
    used to train the RPN itself). ``device`` (e.g. ``"cuda"``) is where the networks and
    RoIAlign run; results are numpy arrays on the host either way, and the device is not
    part of the fingerprint (its features differ from the CPU's in the last bits).
    """

    def __init__(
        self, config: ExtractorConfig = ExtractorConfig(),
        rpn_weights: str | Path | None = DEFAULT_RPN_WEIGHTS,
        device: str | torch.device = "cpu",
    ) -> None:
        self.config = config
        self.device = checked_device(device)
        self.backbone: EfficientNetLite0 = load_backbone(config.backbone).to(self.device)
        self.rpn: RPNHead | None = (None if rpn_weights is None
                                    else load_rpn(rpn_weights).to(self.device))
        self.rpn_weights = None if rpn_weights is None else Path(rpn_weights)
        self._anchors: dict[tuple[int, int], np.ndarray] = {}

    @property
    def feature_dim(self) -> int:
        """Length D of a RoI feature vector."""
        ch = EfficientNetLite0.FEATURE_CHANNELS
        return sum(ch[name] * side * side for name, side in self.config.roi_maps)

    @property
    def num_proposals(self) -> int:
        """Most proposals kept per image (the RPN's ``post_nms_top_n``)."""
        if self.rpn is None:
            raise RuntimeError("this FeatureExtractor was built without RPN weights")
        return self.rpn.config.post_nms_top_n

    def fingerprint(self) -> dict:
        """What the features depend on: the config and the hashes of both weight files."""
        return {
            "config": asdict(self.config),
            "backbone_sha256": self.backbone.weights_sha256,
            "backbone_batchnorm": "folded",  # features made before the folding differ in bits
            "rpn_sha256": None if self.rpn_weights is None else file_sha256(self.rpn_weights),
        }

    def input_size(self, image: np.ndarray) -> tuple[tuple[int, int], float]:
        """(height, width) of ``image`` once resized for the backbone, and the factor."""
        h, w = image.shape[:2]
        scale = self.config.input_height / h
        return (self.config.input_height, max(1, int(round(w * scale)))), scale

    def backbone_maps(self, images: Sequence[np.ndarray]) -> tuple[dict[str, torch.Tensor], float]:
        """Backbone maps of same-size uint8 RGB images, and their resize factor."""
        shapes = {im.shape for im in images}
        if len(shapes) != 1:
            raise ValueError(f"backbone_maps needs images of one size, found {sorted(shapes)}")
        size, scale = self.input_size(images[0])
        x = self.backbone.preprocess(list(images), None if scale == 1.0 else size)
        return self.backbone.feature_maps(x), scale

    def extract(
        self, images: np.ndarray | Sequence[np.ndarray],
        extra_boxes: Sequence[np.ndarray | None] | None = None,
    ) -> list[ImageFeatures]:
        """Features of uint8 RGB images (H, W, 3); ``extra_boxes[i]`` (E_i, 4) are boxes of
        image i to pool as well. Images are batched by size, ``batch_size`` at a time."""
        if self.rpn is None:
            raise RuntimeError("this FeatureExtractor was built without RPN weights")
        images, extra = check_extract_inputs(images, extra_boxes)
        results: list[ImageFeatures] = []
        for start, stop in same_size_batches(images, self.config.batch_size):
            results += self._extract_batch(images[start:stop], extra[start:stop])
        return results

    def _extract_batch(
        self, images: list[np.ndarray], extra: list[np.ndarray]
    ) -> list[ImageFeatures]:
        maps, scale = self.backbone_maps(images)
        with torch.inference_mode():
            fused = fuse_maps(maps, self.rpn.config.maps)
            logits, deltas = self.rpn(fused)
        grid = tuple(fused.shape[-2:])
        if grid not in self._anchors:
            self._anchors[grid] = grid_anchors(grid[0], grid[1], self.rpn.config)
        anchors = self._anchors[grid]
        (in_h, in_w), _ = self.input_size(images[0])
        per_image = []
        for i in range(len(images)):
            boxes, obj = proposals(logits[i].cpu().numpy(), deltas[i].cpu().numpy(), anchors,
                                   in_w, in_h, self.rpn.config)
            per_image.append((boxes, obj, to_input_boxes(extra[i], scale)))
        pooled = self._pool(maps, [np.concatenate([b, e]) for b, _, e in per_image])
        image_features = maps[self.config.image_map].float().mean(dim=(2, 3)).cpu().numpy()
        out = []
        for i, (boxes, obj, _) in enumerate(per_image):
            feats = pooled[i]
            out.append(ImageFeatures(
                boxes=from_input_boxes(boxes, scale).astype(np.float32),
                objectness=obj,
                roi_features=feats[: len(boxes)],
                image_feature=image_features[i].astype(np.float32),
                extra_features=feats[len(boxes):],
            ))
        return out

    def _pool(self, maps: dict[str, torch.Tensor], boxes: list[np.ndarray]) -> list[np.ndarray]:
        """RoI feature vectors (K_i, D) float32 of inclusive-pixel boxes in input pixels."""
        rois = [torch.from_numpy(np.concatenate([b[:, :2], b[:, 2:] + 1], 1)).float()
                for b in boxes]
        parts = []
        with torch.inference_mode():
            for name, side in self.config.roi_maps:
                fmap = maps[name].float()
                stride = int(name.removeprefix("stride"))
                pooled = roi_align(fmap, rois, side, 1.0 / stride,
                                   sampling_ratio=self.config.sampling_ratio, aligned=True)
                parts.append(pooled.flatten(1))
            flat = torch.cat(parts, dim=1).cpu().numpy().astype(np.float32)
        counts = np.cumsum([0] + [len(b) for b in boxes])
        return [flat[counts[i]:counts[i + 1]] for i in range(len(boxes))]

