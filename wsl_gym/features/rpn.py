"""A class-agnostic region proposal network (RPN) on the frozen backbone's maps.

The backbone's stride-8, -16 and -32 maps are resized to the stride-8 grid and stacked
(`fuse_maps`); a 3x3 conv head predicts, for every anchor (a few sizes and aspect ratios
at each grid cell), an objectness logit and R-CNN box deltas. `proposals` decodes them,
keeps the best ``pre_nms_top_n``, applies NMS and keeps ``post_nms_top_n`` boxes.

The head is trained by `wsl_gym.features.rpn_training` on the synthetic *pretraining*
classes only, the analogue of the paper's COCO-pretrained RPN: it never sees the target
objects. Boxes follow the VOC inclusive-pixel convention.
"""

from __future__ import annotations

import io
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from wsl_gym.data.boxes import clip_boxes, decode_deltas, nms

WEIGHTS_DIR = Path(__file__).parent / "weights"
DEFAULT_RPN_WEIGHTS = WEIGHTS_DIR / "rpn_efficientnet_lite0.pt"


@dataclass(frozen=True)
class RPNConfig:
    """Anchors, head size and proposal selection of the RPN.

    ``sizes`` are anchor sides sqrt(w * h) in pixels of the network input (images are
    resized to ``input_height`` by the extractor); ``ratios`` are height / width.
    """

    maps: tuple[str, ...] = ("stride8", "stride16", "stride32")
    stride: int = 8
    sizes: tuple[float, ...] = (12.0, 17.0, 24.0, 34.0, 48.0, 68.0, 96.0, 136.0)
    ratios: tuple[float, ...] = (0.5, 1.0, 2.0, 3.0)
    hidden: int = 128
    pre_nms_top_n: int = 3000
    post_nms_top_n: int = 300
    nms_threshold: float = 0.7
    min_size: float = 3.0

    @property
    def anchors_per_cell(self) -> int:
        return len(self.sizes) * len(self.ratios)


def cell_anchors(config: RPNConfig) -> np.ndarray:
    """(A, 4) anchors centred on (0, 0), size-major then ratio (VOC inclusive)."""
    out = []
    for size in config.sizes:
        for ratio in config.ratios:
            w = size / np.sqrt(ratio)
            h = size * np.sqrt(ratio)
            out.append([-0.5 * w, -0.5 * h, 0.5 * w - 1, 0.5 * h - 1])
    return np.asarray(out, np.float64)


def grid_anchors(grid_h: int, grid_w: int, config: RPNConfig) -> np.ndarray:
    """(grid_h * grid_w * A, 4) anchors ordered (y, x, anchor), matching `RPNHead`'s output."""
    s = config.stride
    ys, xs = np.meshgrid(np.arange(grid_h) * s + s / 2, np.arange(grid_w) * s + s / 2,
                         indexing="ij")
    shifts = np.stack([xs, ys, xs, ys], axis=-1).reshape(-1, 1, 4)
    return (shifts + cell_anchors(config)[None]).reshape(-1, 4)


def fuse_maps(maps: dict[str, torch.Tensor], names: tuple[str, ...]) -> torch.Tensor:
    """Resize the named maps to the first one's grid (bilinear) and stack their channels."""
    first = maps[names[0]]
    size = first.shape[-2:]
    parts = [first] + [
        F.interpolate(maps[n].float(), size=size, mode="bilinear", align_corners=False)
        for n in names[1:]
    ]
    return torch.cat([p.float() for p in parts], dim=1)


class RPNHead(nn.Module):
    """1x1 conv (channel reduction) + ReLU, 3x3 conv + ReLU, then per-anchor objectness
    logits and box deltas."""

    def __init__(self, in_channels: int, config: RPNConfig) -> None:
        super().__init__()
        a = config.anchors_per_cell
        self.config = config
        self.in_channels = in_channels
        self.reduce = nn.Conv2d(in_channels, config.hidden, 1)
        self.conv = nn.Conv2d(config.hidden, config.hidden, 3, padding=1)
        self.objectness = nn.Conv2d(config.hidden, a, 1)
        self.deltas = nn.Conv2d(config.hidden, 4 * a, 1)

    def reset_parameters(self, generator: torch.Generator) -> None:
        """Initialise weights from ``generator`` (normal, std 0.01; zero biases)."""
        for layer in (self.reduce, self.conv, self.objectness, self.deltas):
            nn.init.normal_(layer.weight, std=0.01, generator=generator)
            nn.init.zeros_(layer.bias)

    def forward(self, fused: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, C, h, w) -> logits (N, h*w*A) and deltas (N, h*w*A, 4), ordered (y, x, a)."""
        x = F.relu(self.conv(F.relu(self.reduce(fused), inplace=True)), inplace=True)
        n, _, h, w = x.shape
        logits = self.objectness(x).permute(0, 2, 3, 1).reshape(n, -1)
        deltas = self.deltas(x).view(n, -1, 4, h, w).permute(0, 3, 4, 1, 2).reshape(n, -1, 4)
        return logits, deltas


def top_k_order(values: np.ndarray, k: int) -> np.ndarray:
    """Indices of the ``k`` largest values, largest first, equal values in index order:
    ``np.argsort(-values, kind="stable")[:k]``, without sorting the whole array."""
    negated = -values
    if k >= len(values) or not np.isfinite(values).all():
        return np.argsort(negated, kind="stable")[:k]
    kth = np.partition(negated, k - 1)[k - 1]
    below = np.flatnonzero(negated < kth)
    chosen = np.concatenate([below, np.flatnonzero(negated == kth)[: k - len(below)]])
    return chosen[np.argsort(negated[chosen], kind="stable")]


def proposals(
    logits: np.ndarray, deltas: np.ndarray, anchors: np.ndarray, width: int, height: int,
    config: RPNConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Decode one image's outputs into (K, 4) proposals and (K,) objectness probabilities,
    K <= ``post_nms_top_n``, in descending objectness; boxes clipped to the image."""
    order = top_k_order(logits, config.pre_nms_top_n)
    boxes = clip_boxes(decode_deltas(anchors[order], deltas[order]), width, height)
    scores = 1.0 / (1.0 + np.exp(-logits[order].astype(np.float64)))
    keep = ((boxes[:, 2] - boxes[:, 0] + 1) >= config.min_size) & (
        (boxes[:, 3] - boxes[:, 1] + 1) >= config.min_size)
    boxes, scores = boxes[keep], scores[keep]
    kept = nms(boxes, scores, config.nms_threshold, max_output=config.post_nms_top_n)
    return boxes[kept].astype(np.float32), scores[kept].astype(np.float32)


def save_rpn(head: RPNHead, path: str | Path, record: dict) -> Path:
    """Write the head's weights, config and training record (command, seed, figures)."""
    from wsl_gym._io import atomic_write_bytes, atomic_write_json

    path = Path(path)
    buf = io.BytesIO()
    torch.save({"state_dict": head.state_dict(), "config": asdict(head.config),
                "in_channels": head.in_channels}, buf)
    atomic_write_bytes(path, buf.getvalue())
    atomic_write_json(path.with_suffix(".json"), record)
    return path


def load_rpn(path: str | Path = DEFAULT_RPN_WEIGHTS) -> RPNHead:
    """Load a head written by `save_rpn`, frozen and in eval mode."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"RPN weights {path} not found; train them with `wsl-gym train-rpn`")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    config = RPNConfig(**{k: tuple(v) if isinstance(v, list) else v
                          for k, v in blob["config"].items()})
    head = RPNHead(int(blob["in_channels"]), config)
    head.load_state_dict(blob["state_dict"])
    for p in head.parameters():
        p.requires_grad_(False)
    return head.eval()

