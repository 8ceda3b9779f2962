"""`roi_align` against a plain per-sample Python loop with torchvision's CPU-kernel rules."""

from __future__ import annotations

import math

import pytest
import torch

from wsl_gym.features.roi_align import roi_align


def _bilinear(plane: list[list[float]], y: float, x: float) -> float:
    """One bilinear sample of a (H, W) plane, with the border rules of torchvision's kernel."""
    height, width = len(plane), len(plane[0])
    if y < -1.0 or y > height or x < -1.0 or x > width:
        return 0.0
    y, x = max(y, 0.0), max(x, 0.0)
    y_low, x_low = int(y), int(x)
    if y_low >= height - 1:
        y_low = y_high = height - 1
        y = float(y_low)
    else:
        y_high = y_low + 1
    if x_low >= width - 1:
        x_low = x_high = width - 1
        x = float(x_low)
    else:
        x_high = x_low + 1
    ly, lx = y - y_low, x - x_low
    hy, hx = 1.0 - ly, 1.0 - lx
    return (
        hy * hx * plane[y_low][x_low]
        + hy * lx * plane[y_low][x_high]
        + ly * hx * plane[y_high][x_low]
        + ly * lx * plane[y_high][x_high]
    )


def naive_roi_align(
    features: torch.Tensor,
    rois: torch.Tensor,
    output_size: tuple[int, int],
    spatial_scale: float,
    sampling_ratio: int,
    aligned: bool,
) -> torch.Tensor:
    """Loop over RoIs, channels, bins and sample points, exactly as the C++ kernel does."""
    pooled_h, pooled_w = output_size
    feats = features.tolist()
    out = torch.zeros(len(rois), features.shape[1], pooled_h, pooled_w, dtype=torch.float64)
    offset = 0.5 if aligned else 0.0
    for k, (batch, x1, y1, x2, y2) in enumerate(rois.tolist()):
        start_x, start_y = x1 * spatial_scale - offset, y1 * spatial_scale - offset
        roi_w = x2 * spatial_scale - offset - start_x
        roi_h = y2 * spatial_scale - offset - start_y
        if not aligned:
            roi_w, roi_h = max(roi_w, 1.0), max(roi_h, 1.0)
        bin_h, bin_w = roi_h / pooled_h, roi_w / pooled_w
        grid_h = sampling_ratio if sampling_ratio > 0 else math.ceil(roi_h / pooled_h)
        grid_w = sampling_ratio if sampling_ratio > 0 else math.ceil(roi_w / pooled_w)
        count = max(grid_h * grid_w, 1)
        for c in range(features.shape[1]):
            plane = feats[int(batch)][c]
            for i in range(pooled_h):
                for j in range(pooled_w):
                    total = 0.0
                    for iy in range(grid_h):
                        y = start_y + i * bin_h + (iy + 0.5) * bin_h / grid_h
                        for ix in range(grid_w):
                            x = start_x + j * bin_w + (ix + 0.5) * bin_w / grid_w
                            total += _bilinear(plane, y, x)
                    out[k, c, i, j] = total / count
    return out


def _random_rois(
    gen: torch.Generator, num_images: int, image_w: float, image_h: float
) -> torch.Tensor:
    """Ordinary, partly outside, tiny, zero-size, inverted and fully outside boxes (K, 5)."""

    def uniform(n: int, low: float, high: float) -> torch.Tensor:
        return low + (high - low) * torch.rand(n, generator=gen, dtype=torch.float64)

    x1, y1 = uniform(4, 0, image_w * 0.7), uniform(4, 0, image_h * 0.7)
    normal = [x1, y1, x1 + uniform(4, 1, image_w * 0.5), y1 + uniform(4, 1, image_h * 0.5)]
    outside = [uniform(4, -0.4 * image_w, 1.4 * image_w) for _ in range(4)]
    outside = [
        torch.minimum(outside[0], outside[2]),
        torch.minimum(outside[1], outside[3]),
        torch.maximum(outside[0], outside[2]),
        torch.maximum(outside[1], outside[3]),
    ]
    tx, ty = uniform(3, -2, image_w + 2), uniform(3, -2, image_h + 2)
    tiny = [tx, ty, tx + uniform(3, 0, 1.5), ty + uniform(3, 0, 1.5)]
    special = torch.tensor(
        [
            [3.0, 2.0, 3.0, 2.0],  # zero size
            [5.0, 4.0, 2.0, 1.0],  # inverted
            [image_w + 8, image_h + 8, image_w + 20, image_h + 30],  # fully outside
            [-30.0, -20.0, -9.0, -6.0],  # fully outside, before the origin
        ],
        dtype=torch.float64,
    )
    xyxy = torch.cat(
        [torch.stack(normal, 1), torch.stack(outside, 1), torch.stack(tiny, 1), special]
    )
    batch = torch.randint(0, num_images, (len(xyxy), 1), generator=gen).to(torch.float64)
    return torch.cat([batch, xyxy], dim=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("aligned", [True, False], ids=["aligned", "legacy"])
@pytest.mark.parametrize("sampling_ratio", [1, 2, 0], ids=["sr1", "sr2", "adaptive"])
@pytest.mark.parametrize("output_size", [(3, 3), (2, 5)], ids=["3x3", "2x5"])
def test_matches_naive_loop(seed, aligned, sampling_ratio, output_size):
    gen = torch.Generator().manual_seed(seed)
    height, width = [(6, 9), (7, 5), (1, 4)][seed]
    spatial_scale = [0.5, 0.25, 1.0][seed]
    num_images = [2, 3, 1][seed]
    features = torch.randn(num_images, 2, height, width, generator=gen, dtype=torch.float64)
    rois = _random_rois(gen, num_images, width / spatial_scale, height / spatial_scale)

    got = roi_align(features, rois, output_size, spatial_scale, sampling_ratio, aligned)
    want = naive_roi_align(features, rois, output_size, spatial_scale, sampling_ratio, aligned)
    assert got.shape == (len(rois), 2, *output_size)
    assert got.dtype == torch.float64
    torch.testing.assert_close(got, want, atol=1e-5, rtol=0)


def test_box_list_matches_roi_tensor():
    gen = torch.Generator().manual_seed(3)
    features = torch.randn(3, 4, 8, 10, generator=gen, dtype=torch.float64)
    per_image = [torch.rand(n, 2, generator=gen, dtype=torch.float64) * 60 for n in (2, 0, 3)]
    sizes = [5 + 20 * torch.rand(len(b), 2, generator=gen, dtype=torch.float64) for b in per_image]
    per_image = [torch.cat([b, b + size], dim=1) for b, size in zip(per_image, sizes, strict=True)]
    rois = torch.cat(
        [torch.cat([torch.full((len(b), 1), float(i)), b], 1) for i, b in enumerate(per_image)]
    )
    # Shuffle the RoI rows: the output must follow the input order, not the image order.
    perm = torch.randperm(len(rois), generator=gen)
    from_list = roi_align(features, per_image, (3, 4), 0.125, 2)
    from_rois = roi_align(features, rois[perm], (3, 4), 0.125, 2)
    torch.testing.assert_close(from_rois, from_list[perm], atol=1e-12, rtol=0)
    want = naive_roi_align(features, rois[perm], (3, 4), 0.125, 2, True)
    torch.testing.assert_close(from_rois, want, atol=1e-5, rtol=0)


@pytest.mark.parametrize("aligned", [True, False], ids=["aligned", "legacy"])
@pytest.mark.parametrize("sampling_ratio", [2, 0], ids=["sr2", "adaptive"])
def test_constant_map_gives_the_constant(aligned, sampling_ratio):
    features = torch.full((1, 3, 15, 20), 2.5)
    boxes = torch.tensor([[0, 40.0, 30.0, 200.0, 180.0], [0, 100.0, 60.0, 104.0, 63.0]])
    out = roi_align(features, boxes, 7, 1 / 16, sampling_ratio, aligned)
    torch.testing.assert_close(out, torch.full((2, 3, 7, 7), 2.5))


@pytest.mark.parametrize("sampling_ratio", [1, 2, 0], ids=["sr1", "sr2", "adaptive"])
def test_linear_ramp_gives_bin_centres(sampling_ratio):
    """f(x, y) = x (channel 0) and = y (channel 1): bilinear sampling is exact on linear maps."""
    height, width, scale = 15, 20, 1 / 16
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=torch.float64),
        torch.arange(width, dtype=torch.float64),
        indexing="ij",
    )
    features = torch.stack([xs, ys])[None]
    x1, y1, x2, y2 = 37.0, 21.0, 251.0, 190.0
    out = roi_align(features, torch.tensor([[0, x1, y1, x2, y2]]), (5, 7), scale, sampling_ratio)
    centre_x = (x1 + (torch.arange(7, dtype=torch.float64) + 0.5) * (x2 - x1) / 7) * scale - 0.5
    centre_y = (y1 + (torch.arange(5, dtype=torch.float64) + 0.5) * (y2 - y1) / 5) * scale - 0.5
    torch.testing.assert_close(out[0, 0], centre_x.expand(5, 7).double(), atol=1e-12, rtol=0)
    torch.testing.assert_close(
        out[0, 1], centre_y[:, None].expand(5, 7).double(), atol=1e-12, rtol=0
    )


def test_float32_matches_float64_and_keeps_dtype():
    gen = torch.Generator().manual_seed(4)
    features = torch.randn(2, 5, 15, 20, generator=gen)
    rois = _random_rois(gen, 2, 320.0, 240.0)
    out32 = roi_align(features, rois.float(), (7, 7), 1 / 16, 0)
    out64 = roi_align(features.double(), rois, (7, 7), 1 / 16, 0)
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out32.double(), out64, atol=1e-5, rtol=0)


def test_int_output_size_and_empty_boxes():
    features = torch.randn(2, 3, 6, 6)
    boxes = torch.tensor([[1, 1.0, 1.0, 9.0, 9.0]])
    torch.testing.assert_close(
        roi_align(features, boxes, 4, 0.5), roi_align(features, boxes, (4, 4), 0.5)
    )
    assert roi_align(features, torch.zeros(0, 5), (3, 2), 0.5).shape == (0, 3, 3, 2)
    assert roi_align(features, [torch.zeros(0, 4)] * 2, 3, 0.5).shape == (0, 3, 3, 3)


def test_inference_mode():
    features = torch.randn(1, 112, 15, 20)
    boxes = torch.tensor([[0, 10.0, 20.0, 150.0, 200.0]] * 3)
    with torch.inference_mode():
        out = roi_align(features, boxes, 7, 1 / 16)
    assert out.shape == (3, 112, 7, 7)
    torch.testing.assert_close(out, roi_align(features, boxes, 7, 1 / 16))


@pytest.mark.parametrize("sampling_ratio", [2, 0], ids=["sr2", "adaptive"])
def test_gradients_flow_to_features_not_boxes(sampling_ratio):
    gen = torch.Generator().manual_seed(5)
    features = torch.randn(2, 2, 5, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    rois = _random_rois(gen, 2, 12.0, 10.0).requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda f: roi_align(f, rois, (2, 3), 0.5, sampling_ratio), (features,), fast_mode=True
    )
    out = roi_align(features, rois, (2, 3), 0.5, sampling_ratio)
    upstream = torch.randn(out.shape, generator=gen, dtype=torch.float64)
    (out * upstream).sum().backward()
    # RoIAlign is linear in the features, so <roi_align(f), g> = <f, d/df <roi_align(f), g>>.
    torch.testing.assert_close((out * upstream).sum(), (features * features.grad).sum())
    assert features.grad is not None and rois.grad is None


def _with_nan(shape: tuple[int, ...], where: tuple[int, ...]) -> torch.Tensor:
    features = torch.zeros(shape)
    features[where] = float("nan")
    return features


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"features": torch.zeros(2, 6, 6)}, r"4-D \(N, C, H, W\).*found 3-D"),
        ({"features": torch.zeros(1, 2, 6, 6, dtype=torch.int64)}, "floating-point"),
        ({"features": torch.zeros(1, 2, 0, 6)}, "non-empty H x W"),
        ({"features": _with_nan((2, 2, 6, 6), (1, 0, 3, 4))}, "finite.*image 1, channel 0"),
        ({"boxes": torch.zeros(3, 4)}, r"\(K, 5\).*found a tensor of shape \(3, 4\)"),
        ({"boxes": torch.zeros(5)}, r"\(K, 5\)"),
        ({"boxes": [torch.zeros(1, 4)]}, r"one \(Ki, 4\) tensor per image \(found 1 tensors for 2"),
        ({"boxes": [torch.zeros(1, 4), torch.zeros(1, 5)]}, r"boxes\[1\] must be a \(Ki, 4\)"),
        ({"boxes": "not boxes"}, "found str"),
        ({"boxes": torch.tensor([[0, 1.0, 1, 3, 3], [2, 1, 1, 3, 3]])}, r"box 1 has batch index 2"),
        ({"boxes": torch.tensor([[-1, 1.0, 1, 3, 3]])}, r"box 0 has batch index -1"),
        ({"boxes": torch.tensor([[0.5, 1.0, 1, 3, 3]])}, r"batch index 0.5.*integers in \[0, 2\)"),
        ({"boxes": torch.tensor([[0, 1.0, 1, 3, 3], [0, 1, float("nan"), 3, 3]])}, "NaN.*box 1"),
        ({"boxes": torch.tensor([[0, 1.0, 1, float("inf"), 3]])}, "finite"),
        ({"output_size": 0}, "output_size must be a positive int"),
        ({"output_size": (3, 3, 3)}, "output_size"),
        ({"spatial_scale": 0.0}, "spatial_scale must be a positive finite"),
        ({"spatial_scale": float("nan")}, "spatial_scale"),
        ({"sampling_ratio": 1.5}, "sampling_ratio must be an int"),
        ({"aligned": 1}, "aligned must be a bool"),
    ],
    ids=lambda v: next(iter(v)) if isinstance(v, dict) else None,
)
def test_invalid_inputs_raise(kwargs, match):
    args = {
        "features": torch.zeros(2, 2, 6, 6),
        "boxes": torch.tensor([[0, 1.0, 1.0, 5.0, 5.0]]),
        "output_size": (2, 2),
        "spatial_scale": 0.5,
        "sampling_ratio": 2,
        "aligned": True,
    } | kwargs
    with pytest.raises(ValueError, match=match):
        roi_align(**args)
