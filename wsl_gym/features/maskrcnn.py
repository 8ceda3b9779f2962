"""Optional first stage as in the paper: frozen torchvision Mask R-CNN R50-FPN layers.

`MaskRCNNExtractor` is a drop-in alternative to `FeatureExtractor` (same ``config``,
``feature_dim``, ``num_proposals``, ``fingerprint()`` and ``extract()``, so
`wsl_gym.features.cache.prepare_features` takes it) for users who have COCO weights. Per
image it returns the RPN's post-NMS proposals (at most ``num_proposals``, torchvision's
test-time ``rpn_post_nms_top_n_test``) with their objectness (sigmoid of the RPN logits),
the box head's 1024-d representation of each proposal (MultiScaleRoIAlign 7 x 7 on FPN
levels P2-P5, then fc6 and fc7 with ReLU), an image-level feature and the box-head
features of any extra boxes. The class and mask predictors are never run.

torchvision is not a dependency of the project: it is imported when an extractor is built,
and a missing one raises ImportError saying to install the ``[maskrcnn]`` extra. Nothing is
downloaded: the model is built without weights and loaded from the state_dict file the user
gives, e.g. torchvision's ``maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth``. Only the backbone,
RPN and box-head entries are read, so a ``fasterrcnn_resnet50_fpn`` (v1) file, which has the
same layers, works too. Boxes in and out are in the original image's pixels, VOC inclusive
convention (torchvision's continuous ``x2`` is our ``x2 + 1``).
"""

from __future__ import annotations

import hashlib
import io
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wsl_gym._device import checked_device
from wsl_gym.features.extractor import ImageFeatures, check_extract_inputs, same_size_batches

INSTALL_HINT = "install the [maskrcnn] extra: pip install 'wsl-gym[maskrcnn]'"
IMAGE_MAPS = {"pool": 256, "c5": 2048}
"""Choices of `MaskRCNNConfig.image_map` and the length of the image feature each gives."""
_LOADED_PREFIXES = ("backbone.", "rpn.", "roi_heads.box_head.")


@dataclass(frozen=True)
class MaskRCNNConfig:
    """How Mask R-CNN features are computed.

    ``min_size`` / ``max_size``: torchvision's test-time resize (shorter side to
    ``min_size``, longer side at most ``max_size``); 800 / 1333 is the COCO scale the weights
    were trained at, so the paper's 640 x 480 frames run at 1067 x 800. ``min_size=480``
    keeps them at their own size, about 2.5 times faster, with the anchors (32-512 px) then
    covering more of the image. ``num_proposals``, ``rpn_pre_nms_top_n`` (per FPN level) and
    ``rpn_nms_thresh``: the RPN's test-time settings. ``image_map``: the map whose spatial
    mean is the image feature, ``"pool"`` (the FPN's coarsest level, stride 64, 256-d) or
    ``"c5"`` (the ResNet body's last stage, stride 32, 2048-d). ``bn_eps``: epsilon of the
    frozen batch norms; torchvision's official COCO v1 checkpoint is used with 0.0 (it
    calls ``overwrite_eps(model, 0.0)`` after loading it), models trained with torchvision's
    own references with 1e-5. ``batch_size``: images per forward pass (and per cache chunk).
    """

    weights_path: str
    min_size: int = 800
    max_size: int = 1333
    num_proposals: int = 300
    rpn_pre_nms_top_n: int = 1000
    rpn_nms_thresh: float = 0.7
    image_map: str = "pool"
    bn_eps: float = 0.0
    batch_size: int = 2

    def __post_init__(self) -> None:
        for name in ("min_size", "max_size", "num_proposals", "rpn_pre_nms_top_n",
                     "batch_size"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"MaskRCNNConfig.{name} must be a positive int, found {value!r}")
        if self.max_size < self.min_size:
            raise ValueError(f"MaskRCNNConfig.max_size must be >= min_size "
                             f"(found {self.max_size} and {self.min_size})")
        if not 0.0 < self.rpn_nms_thresh <= 1.0:
            raise ValueError(f"MaskRCNNConfig.rpn_nms_thresh must be in (0, 1], "
                             f"found {self.rpn_nms_thresh}")
        if self.image_map not in IMAGE_MAPS:
            raise ValueError(f"MaskRCNNConfig.image_map must be one of {sorted(IMAGE_MAPS)}, "
                             f"found {self.image_map!r}")
        if not self.bn_eps >= 0.0:
            raise ValueError(f"MaskRCNNConfig.bn_eps must be >= 0, found {self.bn_eps}")


def _import_torchvision() -> Any:
    try:
        import torchvision
    except ImportError as error:
        raise ImportError(f"MaskRCNNExtractor needs torchvision, which is not installed; "
                          f"{INSTALL_HINT}") from error
    return torchvision


def build_model(config: MaskRCNNConfig) -> torch.nn.Module:
    """An untrained torchvision ``maskrcnn_resnet50_fpn`` (91 classes) with frozen batch norms
    and the RPN / resize settings of ``config``; downloads nothing."""
    tv = _import_torchvision()
    from torchvision.models.detection import MaskRCNN
    from torchvision.models.detection.backbone_utils import resnet_fpn_backbone

    norm = partial(tv.ops.FrozenBatchNorm2d, eps=config.bn_eps)
    backbone = resnet_fpn_backbone(backbone_name="resnet50", weights=None, norm_layer=norm,
                                   trainable_layers=0)
    return MaskRCNN(
        backbone, num_classes=91, min_size=config.min_size, max_size=config.max_size,
        rpn_pre_nms_top_n_test=config.rpn_pre_nms_top_n,
        rpn_post_nms_top_n_test=config.num_proposals, rpn_nms_thresh=config.rpn_nms_thresh,
    )


def load_weights(model: torch.nn.Module, path: Path) -> str:
    """Load the backbone, RPN and box-head entries of the state_dict file ``path`` into
    ``model``; returns the file's SHA-256. A training checkpoint ``{"model": state_dict,
    ...}`` (torchvision's references) is accepted too."""
    if not path.is_file():
        raise FileNotFoundError(f"Mask R-CNN weights file not found: {path} (expected a "
                                f"torchvision maskrcnn_resnet50_fpn state_dict, e.g. "
                                f"maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth)")
    data = path.read_bytes()
    try:
        state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as error:
        raise ValueError(f"{path}: cannot read as a torch state_dict ({error})") from error
    if isinstance(state, dict) and isinstance(state.get("model"), dict):
        state = state["model"]
    if not isinstance(state, dict):
        raise ValueError(f"{path}: expected a state_dict (dict), found {type(state).__name__}")
    state = {k.removeprefix("module."): v for k, v in state.items()}
    wanted = {k for k in model.state_dict() if k.startswith(_LOADED_PREFIXES)}
    given = {k: v for k, v in state.items() if k.startswith(_LOADED_PREFIXES)
             and not k.endswith("num_batches_tracked")}
    missing, unexpected = sorted(wanted - given.keys()), sorted(given.keys() - wanted)
    if missing or unexpected:
        raise ValueError(f"{path}: not a maskrcnn_resnet50_fpn state_dict ({len(missing)} "
                         f"entries missing, e.g. {missing[:3]}; {len(unexpected)} unexpected, "
                         f"e.g. {unexpected[:3]})")
    try:
        model.load_state_dict(given, strict=False)
    except RuntimeError as error:
        raise ValueError(f"{path}: weights do not fit maskrcnn_resnet50_fpn: {error}") from error
    return hashlib.sha256(data).hexdigest()


class MaskRCNNExtractor:
    """Frozen Mask R-CNN R50-FPN backbone + RPN + box head; see the module docstring.

    ``device`` (e.g. ``"cuda"``) is where the model runs; results are numpy arrays on the
    host either way, and the device is not part of the fingerprint.
    """

    def __init__(self, config: MaskRCNNConfig, *, device: str | torch.device = "cpu") -> None:
        self.config = config
        self.device = checked_device(device)
        self.torchvision_version = _import_torchvision().__version__
        self.model = build_model(config)
        self.weights_sha256 = load_weights(self.model, Path(config.weights_path))
        self.model.eval().requires_grad_(False).to(self.device)

    @property
    def feature_dim(self) -> int:
        """Length D of a RoI feature vector (the box head's fc7: 1024)."""
        return self.model.roi_heads.box_head.fc7.out_features

    @property
    def image_feature_dim(self) -> int:
        """Length F of the image feature (256 for ``"pool"``, 2048 for ``"c5"``)."""
        return IMAGE_MAPS[self.config.image_map]

    @property
    def num_proposals(self) -> int:
        """Most proposals kept per image (the RPN's ``post_nms_top_n`` at test time)."""
        return self.config.num_proposals

    def fingerprint(self) -> dict:
        """What the features depend on: the config (less the file's path), the weights'
        SHA-256 and the torchvision version. JSON-safe."""
        config = asdict(self.config)
        del config["weights_path"]
        return {"extractor": "torchvision_maskrcnn_resnet50_fpn", "config": config,
                "weights_sha256": self.weights_sha256, "torchvision": self.torchvision_version}

    def extract(
        self, images: np.ndarray | Sequence[np.ndarray],
        extra_boxes: Sequence[np.ndarray | None] | None = None,
    ) -> list[ImageFeatures]:
        """Features of uint8 RGB images (H, W, 3); ``extra_boxes[i]`` (E_i, 4) are boxes of
        image i to pool as well. Consecutive images of one size are batched, ``batch_size``
        at a time (so padding never depends on the neighbours)."""
        images, boxes = check_extract_inputs(images, extra_boxes)
        results: list[ImageFeatures] = []
        for start, stop in same_size_batches(images, self.config.batch_size):
            results += self._extract_batch(images[start:stop], boxes[start:stop])
        return results

    def _extract_batch(self, images: list[np.ndarray],
                       extra: list[np.ndarray]) -> list[ImageFeatures]:
        model = self.model
        tensors = [torch.tensor(im, device=self.device).permute(2, 0, 1).float().div_(255.0)
                   for im in images]
        with torch.inference_mode():
            image_list, _ = model.transform(tensors)
            body = model.backbone.body(image_list.tensors)
            maps = model.backbone.fpn(body)
            proposals, scores = self._proposals(image_list, maps)
            sizes = image_list.image_sizes
            ratios = [(rh / im.shape[0], rw / im.shape[1])
                      for im, (rh, rw) in zip(images, sizes, strict=True)]
            out_boxes = [self._to_original(p.cpu().numpy(), r)
                         for p, r in zip(proposals, ratios, strict=True)]
            rois = [torch.from_numpy(self._to_input(np.concatenate([b, e]), r)).to(self.device)
                    for b, e, r in zip(out_boxes, extra, ratios, strict=True)]
            pooled = model.roi_heads.box_roi_pool(maps, rois, sizes)
            feats = model.roi_heads.box_head(pooled).float().cpu().numpy()
            image_map = body["3"] if self.config.image_map == "c5" else maps["pool"]
            image_feats = self._image_features(image_map, image_list.tensors.shape[-2:], sizes)
        out, offset = [], 0
        for i, boxes in enumerate(out_boxes):
            n, e = len(boxes), len(extra[i])
            out.append(ImageFeatures(
                boxes=boxes,
                objectness=scores[i].float().cpu().numpy(),
                roi_features=feats[offset:offset + n],
                image_feature=image_feats[i],
                extra_features=feats[offset + n:offset + n + e],
            ))
            offset += n + e
        return out

    def _proposals(self, image_list: Any, maps: dict[str, torch.Tensor]
                   ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """torchvision's ``RegionProposalNetwork.forward`` at test time, keeping the scores:
        per image (P, 4) continuous xyxy boxes in resized pixels and (P,) sigmoid scores,
        descending (``batched_nms`` returns its survivors by score)."""
        from torchvision.models.detection.rpn import concat_box_prediction_layers

        rpn = self.model.rpn
        features = list(maps.values())
        logits, deltas = rpn.head(features)
        anchors = rpn.anchor_generator(image_list, features)
        per_level = [o[0].numel() for o in logits]
        logits, deltas = concat_box_prediction_layers(logits, deltas)
        boxes = rpn.box_coder.decode(deltas, anchors).view(len(anchors), -1, 4)
        return rpn.filter_proposals(boxes, logits, image_list.image_sizes, per_level)

    @staticmethod
    def _to_original(boxes: np.ndarray, ratio: tuple[float, float]) -> np.ndarray:
        """Continuous xyxy in resized pixels -> inclusive xyxy float32 in original pixels."""
        rh, rw = ratio
        b = boxes.astype(np.float64) / np.array([rw, rh, rw, rh])
        b[:, 2:] -= 1.0
        return b.astype(np.float32)

    @staticmethod
    def _to_input(boxes: np.ndarray, ratio: tuple[float, float]) -> np.ndarray:
        """Inverse of `_to_original`, as float32 RoIs for MultiScaleRoIAlign."""
        rh, rw = ratio
        b = boxes.astype(np.float64).copy()
        b[:, 2:] += 1.0
        return (b * np.array([rw, rh, rw, rh])).astype(np.float32)

    @staticmethod
    def _image_features(fmap: torch.Tensor, padded: Sequence[int],
                        sizes: list[tuple[int, int]]) -> list[np.ndarray]:
        """Spatial mean of each image's map over the cells that cover the image (not the
        batch padding): (F,) float32 per image."""
        fh, fw = fmap.shape[-2:]
        out = []
        for i, (h, w) in enumerate(sizes):
            vh = max(1, min(fh, math.ceil(h * fh / padded[0])))
            vw = max(1, min(fw, math.ceil(w * fw / padded[1])))
            out.append(fmap[i, :, :vh, :vw].float().mean(dim=(1, 2)).cpu().numpy())
        return out
