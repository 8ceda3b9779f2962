"""RoIAlign in plain torch, with the semantics of `torchvision.ops.roi_align` (its CPU kernel).

Each box is cut into ``ph x pw`` bins; each bin is the average of a regular grid of bilinear
samples of the feature map. The rules are torchvision's / Detectron2's, to the letter:

- a box ``[x1, y1, x2, y2]`` in input-image pixels maps to ``x * spatial_scale - offset`` with
  ``offset = 0.5`` when ``aligned`` (continuous coordinates, pixel centres at ``i + 0.5``) and
  ``0`` otherwise; without ``aligned`` the RoI's width and height are clamped to at least 1;
- ``sampling_ratio > 0`` samples that many points per bin along each axis, ``<= 0`` samples
  ``ceil(roi_h / ph) x ceil(roi_w / pw)`` points, per RoI (an empty grid gives 0);
- a sample with ``y < -1``, ``y > H``, ``x < -1`` or ``x > W`` contributes 0 (and still counts
  in the average); otherwise coordinates are clamped into ``[0, H - 1] x [0, W - 1]``.

The sampling is separable, so a RoI's output is ``Wy @ F @ Wx.T`` with ``Wy: (ph, H)`` and
``Wx: (pw, W)`` holding each bin's summed bilinear weights (zero for dropped samples, divided by
the grid size). That turns the work into one GEMM and one batched GEMM per image, instead of
gathering ``4 * ph * pw * grid**2`` values per RoI and channel, and gives the same numbers up to
floating-point summation order. Gradients flow to ``features`` (not to ``boxes``, as in
torchvision). Unlike torchvision, non-finite feature values are refused with a ValueError (the
dense weights would spread them to every RoI of their image and channel).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import torch

__all__ = ["roi_align"]


def roi_align(
    features: torch.Tensor,
    boxes: torch.Tensor | Sequence[torch.Tensor],
    output_size: int | tuple[int, int],
    spatial_scale: float,
    sampling_ratio: int = 2,
    aligned: bool = True,
) -> torch.Tensor:
    """Pool ``features`` inside each box into a fixed ``(ph, pw)`` grid (torchvision semantics).

    features: (N, C, H, W) float; boxes: (K, 5) ``[batch_index, x1, y1, x2, y2]`` in input-image
    pixels, or a list of N tensors (Ki, 4) ``xyxy``, one per image (boxes with VOC inclusive
    pixels, ``x2`` = last pixel, cover ``[x1, x2 + 1]`` in these coordinates); output_size: ``ph``
    or ``(ph, pw)``; spatial_scale: feature size / image size, e.g. 1/16; sampling_ratio: samples
    per bin along each axis, or ``<= 0`` for the adaptive ``ceil(roi_size / bins)``; aligned: the
    half-pixel offset of Detectron2 (``False`` is the legacy behaviour). Returns (K, C, ph, pw)
    in the dtype of ``features``, the rows in the order of ``boxes``.
    """
    _check_features(features)
    pooled_h, pooled_w = _pair(output_size)
    if not _is_real(spatial_scale) or not (math.isfinite(spatial_scale) and spatial_scale > 0):
        raise ValueError(
            f"spatial_scale must be a positive finite number (found {spatial_scale!r})"
        )
    if not _is_int(sampling_ratio):
        raise ValueError(f"sampling_ratio must be an int (found {sampling_ratio!r})")
    if not isinstance(aligned, bool):
        raise ValueError(f"aligned must be a bool (found {aligned!r})")

    num_images, channels, height, width = features.shape
    dtype = features.dtype if features.dtype in (torch.float32, torch.float64) else torch.float32
    rois = _as_rois(boxes, num_images, dtype, features.device)
    num_rois = rois.shape[0]
    if num_rois == 0:
        return features.new_zeros((0, channels, pooled_h, pooled_w))

    offset = 0.5 if aligned else 0.0
    start_x, start_y, end_x, end_y = (rois[:, 1:] * spatial_scale - offset).unbind(1)
    roi_w, roi_h = end_x - start_x, end_y - start_y
    if not aligned:  # legacy: malformed RoIs become 1 x 1
        roi_w, roi_h = roi_w.clamp(min=1.0), roi_h.clamp(min=1.0)
    weights_y = _axis_weights(start_y, roi_h, pooled_h, height, sampling_ratio)
    weights_x = _axis_weights(start_x, roi_w, pooled_w, width, sampling_ratio)

    feats = features.to(dtype)
    if num_images == 1:
        out = _pool(feats[0], weights_y, weights_x)
    else:
        batch_index = rois[:, 0].long()
        order = torch.argsort(batch_index, stable=True)
        pieces, first = [], 0
        for image, count in enumerate(torch.bincount(batch_index, minlength=num_images).tolist()):
            if count:
                rows = order[first : first + count]
                pieces.append(_pool(feats[image], weights_y[rows], weights_x[rows]))
                first += count
        out = torch.cat(pieces).index_select(0, torch.argsort(order))
    return out.to(features.dtype)


def _axis_weights(
    start: torch.Tensor, size: torch.Tensor, bins: int, length: int, sampling_ratio: int
) -> torch.Tensor:
    """Summed bilinear weights of each bin's samples along one axis: (K, bins, length).

    start, size: (K,) RoI start and extent in feature pixels; length: H or W. A bin's row holds
    ``sum over its samples of (1 - frac) at floor(pos) and frac at floor(pos) + 1``, zero for the
    samples outside ``[-1, length]``, divided by the grid size (so rows of interior bins sum to 1).
    Adaptive grids differ per RoI: every RoI gets the largest grid and the extra samples a weight 0.
    """
    num_rois = start.shape[0]
    weights = start.new_zeros((num_rois, bins, length))
    bin_size = size / bins
    if sampling_ratio > 0:
        grid = torch.full_like(size, float(sampling_ratio))
        max_grid = sampling_ratio
    else:
        grid = torch.ceil(bin_size).clamp(min=0.0)  # C++: (int) ceil(roi_size / bins)
        max_grid = int(grid.max())
        if max_grid == 0:
            return weights
    divisor = grid.clamp(min=1.0)[:, None, None]
    bin_index = torch.arange(bins, dtype=start.dtype, device=start.device)[None, :, None]
    sample = torch.arange(max_grid, dtype=start.dtype, device=start.device)[None, None, :]
    # Same operation order as the C++ kernel: start + p * bin + (i + .5) * bin / grid.
    pos = (
        start[:, None, None]
        + bin_index * bin_size[:, None, None]
        + (sample + 0.5) * bin_size[:, None, None] / divisor
    )
    keep = (pos >= -1.0) & (pos <= length)
    if sampling_ratio <= 0:
        keep &= sample < grid[:, None, None]
    pos = pos.clamp(min=0.0)
    low = pos.floor()
    at_edge = low >= length - 1
    low = torch.where(at_edge, torch.full_like(low, length - 1), low)
    pos = torch.where(at_edge, low, pos)
    frac = pos - low
    scale = keep.to(start.dtype) / divisor
    low_index = low.long()
    high_index = torch.where(at_edge, low_index, low_index + 1)
    weights.scatter_add_(2, low_index, (1.0 - frac) * scale)
    weights.scatter_add_(2, high_index, frac * scale)
    return weights


def _pool(feats: torch.Tensor, weights_y: torch.Tensor, weights_x: torch.Tensor) -> torch.Tensor:
    """``Wy[k] @ feats[c] @ Wx[k].T`` for every RoI k and channel c: (K, C, ph, pw).

    feats: (C, H, W); weights_y: (K, ph, H); weights_x: (K, pw, W).
    """
    channels, height, width = feats.shape
    num_rois, pooled_h, _ = weights_y.shape
    pooled_w = weights_x.shape[1]
    by_row = feats.transpose(0, 1).reshape(height, channels * width)
    rows = weights_y.reshape(num_rois * pooled_h, height) @ by_row  # (K * ph, C * W)
    rows = rows.view(num_rois, pooled_h * channels, width)
    out = torch.bmm(weights_x, rows.transpose(1, 2))  # (K, pw, ph * C)
    return out.view(num_rois, pooled_w, pooled_h, channels).permute(0, 3, 2, 1).contiguous()


def _check_features(features: object) -> None:
    if not isinstance(features, torch.Tensor):
        raise ValueError(f"features must be a torch.Tensor (found {type(features).__name__})")
    if features.ndim != 4:
        raise ValueError(
            f"features must be a 4-D (N, C, H, W) tensor (found {features.ndim}-D with shape "
            f"{tuple(features.shape)})"
        )
    if not features.is_floating_point():
        raise ValueError(f"features must be a floating-point tensor (found {features.dtype})")
    if features.shape[2] == 0 or features.shape[3] == 0:
        raise ValueError(
            f"features must have a non-empty H x W map (found shape {tuple(features.shape)})"
        )
    # The dense weight matrices multiply every pixel (0 * NaN = NaN), so a non-finite value
    # would spread to every RoI of its image and channel: refuse it instead.
    finite = torch.isfinite(features).flatten(2).all(dim=2)
    if not bool(finite.all()):
        image, channel = (int(i) for i in (~finite).nonzero()[0])
        raise ValueError(
            f"features must be finite (found NaN or inf in image {image}, channel {channel})"
        )


def _pair(output_size: int | tuple[int, int]) -> tuple[int, int]:
    sizes = (output_size, output_size) if _is_int(output_size) else output_size
    if (
        not isinstance(sizes, Sequence)
        or len(sizes) != 2
        or not all(_is_int(s) and s > 0 for s in sizes)
    ):
        raise ValueError(
            f"output_size must be a positive int or a pair (ph, pw) of them (found {output_size!r})"
        )
    return int(sizes[0]), int(sizes[1])


def _is_int(value: object) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_real(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _as_rois(
    boxes: torch.Tensor | Sequence[torch.Tensor],
    num_images: int,
    dtype: torch.dtype,
    device: torch.device,
) -> torch.Tensor:
    """Validated, detached (K, 5) ``[batch_index, x1, y1, x2, y2]`` in ``dtype`` on ``device``."""
    if isinstance(boxes, torch.Tensor):
        if boxes.ndim != 2 or boxes.shape[1] != 5:
            raise ValueError(
                "boxes must be a (K, 5) tensor [batch_index, x1, y1, x2, y2] or a list of (Ki, 4) "
                f"tensors, one per image (found a tensor of shape {tuple(boxes.shape)})"
            )
        rois = boxes.detach().to(device=device, dtype=dtype)
    elif isinstance(boxes, Sequence) and all(isinstance(b, torch.Tensor) for b in boxes):
        if len(boxes) != num_images:
            raise ValueError(
                f"boxes as a list must hold one (Ki, 4) tensor per image (found {len(boxes)} "
                f"tensors for {num_images} images)"
            )
        parts = []
        for image, image_boxes in enumerate(boxes):
            if image_boxes.ndim != 2 or image_boxes.shape[1] != 4:
                raise ValueError(
                    f"boxes[{image}] must be a (Ki, 4) tensor xyxy (found shape "
                    f"{tuple(image_boxes.shape)})"
                )
            xyxy = image_boxes.detach().to(device=device, dtype=dtype)
            parts.append(torch.cat([torch.full_like(xyxy[:, :1], image), xyxy], dim=1))
        rois = torch.cat(parts) if parts else torch.zeros((0, 5), dtype=dtype, device=device)
    else:
        raise ValueError(
            "boxes must be a (K, 5) tensor or a list of (Ki, 4) tensors "
            f"(found {type(boxes).__name__})"
        )
    finite = torch.isfinite(rois).all(dim=1)
    if not bool(finite.all()):
        row = int((~finite).nonzero()[0, 0])
        raise ValueError(f"boxes must be finite (found NaN or inf in box {row})")
    batch_index = rois[:, 0]
    bad_index = (batch_index != batch_index.round()) | (batch_index < 0)
    bad_index |= batch_index >= num_images
    if bool(bad_index.any()):
        row = int(bad_index.nonzero()[0, 0])
        raise ValueError(
            f"box {row} has batch index {batch_index[row].item():g}; batch indices must be "
            f"integers in [0, {num_images}) for a batch of {num_images} images"
        )
    return rois
