"""The frozen EfficientNet-Lite0 backbone, checked on real photographs shipped by packages.

Photos: scikit-image's wheel (cat, coffee, rocket, motorcycle; loaded from the installed files,
nothing fetched) and matplotlib's sample data (Grace Hopper). What each check catches was
measured by breaking the pipeline on purpose:
- top-5 of the photos: unnormalised 0..255 input; BatchNorm weights mapped to the other layer of
  a block or to the same layer of another block (same shapes, so strict loading cannot tell).
  It does NOT catch BGR input, ImageNet mean/std or x / 255 instead of (x - 127) / 128,
  symmetric instead of TF "SAME" padding, BatchNorm eps 1e-5, or two residual blocks of a stage
  swapped: the network is robust to all of these on these photos.
- reference logits (computed by efficientnet-lite-pytorch): each of the above, and a change of
  resize interpolation (each moves the logits by 0.3 to 2; the tolerance is 0.01).
- channel order: BGR, independently of the reference values."""

import hashlib
import re

import cv2
import matplotlib.cbook
import numpy as np
import pytest
import skimage.data
import torch

from wsl_gym.features import EfficientNetLite0, load_backbone
from wsl_gym.features import backbone as bbmod

# ImageNet classes a correct classifier puts in the top 5, and whether the first is top-1.
EXPECTED = {
    "chelsea": ({281: "tabby", 282: "tiger cat", 285: "Egyptian cat"}, True),
    "coffee": ({967: "espresso", 968: "cup"}, True),
    "rocket": ({657: "missile", 744: "projectile", 812: "space shuttle"}, False),
    "grace_hopper": ({652: "military uniform"}, True),
    "motorcycle": ({665: "moped", 670: "motor scooter"}, True),
}


def _load_photo(name: str) -> np.ndarray:
    if name == "grace_hopper":
        path = matplotlib.cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)
        return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    if name == "motorcycle":
        return skimage.data.stereo_motorcycle()[0]
    return getattr(skimage.data, name)()


@pytest.fixture(scope="module")
def bb() -> EfficientNetLite0:
    return load_backbone("efficientnet_lite0")


@pytest.fixture(scope="module")
def photos() -> dict[str, np.ndarray]:
    return {name: _load_photo(name) for name in EXPECTED}


def _hits(logits: np.ndarray | torch.Tensor, names: list[str]) -> list[str]:
    """Names of the photos whose top-5 holds one of their expected classes."""
    top5 = torch.as_tensor(logits).topk(5, dim=1).indices.tolist()
    return [n for n, top in zip(names, top5, strict=True) if set(top) & set(EXPECTED[n][0])]


@pytest.mark.parametrize("name", list(EXPECTED))
def test_real_photo_in_top5(bb, photos, name):
    image = photos[name]
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    logits = bb.classify(image)
    assert logits.shape == (1, 1000) and logits.dtype == np.float32
    expected, top1 = EXPECTED[name]
    top5 = np.argsort(-logits[0])[:5].tolist()
    assert set(top5) & set(expected), f"{name}: top-5 {top5}, expected one of {expected}"
    if top1:
        assert top5[0] in expected, f"{name}: top-1 {top5[0]}, expected one of {expected}"


def test_batch_equals_single_images(bb, photos):
    names = list(photos)
    batch = bb.classify([photos[n] for n in names])
    assert batch.shape == (len(names), 1000)
    for i, n in enumerate(names):
        np.testing.assert_allclose(batch[i], bb.classify(photos[n])[0], atol=1e-4)


def test_logits_match_reference_implementation(bb, photos):
    """Logits of efficientnet-lite-pytorch 0.1.0 (`from_name` + this weights file) on `coffee`."""
    reference = {
        967: 10.82,
        968: 7.45,
        925: 6.471,
        504: 6.437,
        809: 5.697,
        0: -0.292,
        500: 0.542,
        999: 1.916,
    }
    logits = bb.classify(photos["coffee"])[0]
    found = {i: round(float(logits[i]), 3) for i in reference}
    assert found == pytest.approx(reference, abs=1e-2)


def test_unnormalised_input_loses_the_classes(bb, photos):
    """Raw 0..255 values (normalisation forgotten) miss every photo; (x - 127) / 128 finds all."""
    names = list(photos)
    raw = [cv2.resize(photos[n], (224, 224), interpolation=cv2.INTER_AREA) for n in names]
    x = torch.from_numpy(np.stack(raw)).permute(0, 3, 1, 2).float()
    with torch.inference_mode():
        assert _hits(bb(x), names) == []
        assert _hits(bb((x - 127) / 128), names) == names


def test_channel_order_matters(bb, photos):
    """Top-5 survives BGR on these photos; the likelihood of the expected classes does not."""

    def mean_log_p(flip: bool) -> float:
        ims = [np.ascontiguousarray(photos[n][..., ::-1]) if flip else photos[n] for n in photos]
        p = torch.softmax(torch.from_numpy(bb.classify(ims)), dim=1)
        return float(
            np.mean([torch.log(p[i, list(EXPECTED[n][0])].sum()) for i, n in enumerate(photos)])
        )

    rgb, bgr = mean_log_p(False), mean_log_p(True)
    assert rgb > bgr + 0.2, f"mean log p(expected): RGB {rgb:.3f}, BGR {bgr:.3f}"


def _net_with_key_map(key_map) -> EfficientNetLite0:
    state = torch.load(bbmod._lite0_weights_path(), map_location="cpu", weights_only=True)
    original, bbmod._KEY_MAP = bbmod._KEY_MAP, key_map
    try:
        net = EfficientNetLite0()
        net.load_state_dict(bbmod.convert_state_dict(state), strict=True)
    finally:
        bbmod._KEY_MAP = original
    return net.freeze()


# Wrong mappings that strict loading cannot catch (the swapped tensors have the same shapes);
# block 0 has no expand conv, so swapping its BatchNorms too does fail strict loading.
@pytest.mark.parametrize(
    "extra_rules",
    [
        (
            (r"_blocks\.([1-9]\d*)\._bn0\.(.+)", r"blocks.\1.depthwise.bn.\2"),
            (r"_blocks\.([1-9]\d*)\._bn1\.(.+)", r"blocks.\1.expand.bn.\2"),
        ),
        (
            (r"_blocks\.6\._bn1\.(.+)", r"blocks.7.depthwise.bn.\1"),
            (r"_blocks\.7\._bn1\.(.+)", r"blocks.6.depthwise.bn.\1"),
        ),
    ],
    ids=["expand-and-depthwise-bn-swapped", "depthwise-bn-of-blocks-6-and-7-swapped"],
)
def test_wrong_key_mapping_loses_the_classes(photos, extra_rules):
    key_map = extra_rules + bbmod._KEY_MAP
    net = _net_with_key_map(key_map)
    names = list(photos)
    hits = _hits(net.classify([photos[n] for n in names]), names)
    assert len(hits) <= 1, f"expected classes still in the top-5 for {hits}"


def test_incomplete_key_mapping_fails_loudly():
    without_fc = tuple(r for r in bbmod._KEY_MAP if not r[0].startswith("_fc"))
    with pytest.raises(KeyError, match="unexpected key '_fc.weight'"):
        _net_with_key_map(without_fc)
    renamed_fc = without_fc + ((r"_fc\.(.+)", r"classifier.\1"),)
    with pytest.raises(RuntimeError, match="Missing key.*fc.weight"):
        _net_with_key_map(renamed_fc)


def test_feature_maps_strides_and_channels(bb, photos):
    image = cv2.resize(photos["chelsea"], (320, 240), interpolation=cv2.INTER_AREA)
    x = bb.preprocess([image, image[::-1].copy()])
    assert x.shape == (2, 3, 240, 320) and x.dtype == torch.float32
    maps = bb.feature_maps(x)
    assert {k: tuple(v.shape) for k, v in maps.items()} == {
        "stride2": (2, 16, 120, 160),
        "stride4": (2, 24, 60, 80),
        "stride8": (2, 40, 30, 40),
        "stride16": (2, 112, 15, 20),
        "stride32": (2, 320, 8, 10),
    }
    assert {k: v.shape[1] for k, v in maps.items()} == bb.FEATURE_CHANNELS
    assert all(torch.isfinite(v).all() and v.dtype == torch.float32 for v in maps.values())
    odd = bb.feature_maps(bb.preprocess(photos["chelsea"][:241, :333]))  # ceil(size / stride)
    assert tuple(odd["stride8"].shape[2:]) == (31, 42)
    assert tuple(odd["stride32"].shape[2:]) == (8, 11)


def test_frozen_and_hashed(bb):
    assert not any(p.requires_grad for p in bb.parameters())
    assert not bb.training
    bb.train()
    assert not bb.training and not any(m.training for m in bb.modules())
    with open(bbmod._lite0_weights_path(), "rb") as f:
        assert bb.weights_sha256 == hashlib.sha256(f.read()).hexdigest()
    assert re.fullmatch(r"[0-9a-f]{64}", bb.weights_sha256)


def test_feature_maps_can_feed_a_trained_head(bb):
    maps = bb.feature_maps(torch.zeros(1, 3, 64, 64))
    assert maps["stride16"].is_inference()
    head = torch.nn.Conv2d(112, 1, 1)
    head(maps["stride16"].clone()).sum().backward()
    assert head.weight.grad is not None


def test_respects_num_threads(photos):
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        load_backbone().classify(photos["coffee"])
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


_OK = np.zeros((8, 8, 3), np.uint8)


@pytest.mark.parametrize(
    ("image", "message"),
    [
        (np.zeros((8, 8, 3), np.float32), "image 1: expected dtype uint8, found float32"),
        (np.zeros((8, 8), np.uint8), r"image 1: expected shape \(H, W, 3\), found \(8, 8\)"),
        (np.zeros((8, 8, 4), np.uint8), r"image 1: expected 3 channels \(RGB\), found 4"),
        (np.zeros((0, 8, 3), np.uint8), "image 1: empty image"),
    ],
    ids=["dtype", "ndim", "channels", "empty"],
)
def test_bad_images_are_rejected(bb, image, message):
    with pytest.raises(ValueError, match=message):
        bb.classify([_OK, image])
    with pytest.raises(ValueError, match=message):
        bb.preprocess([_OK, image])


def test_bad_batches_are_rejected(bb):
    with pytest.raises(ValueError, match="no images given"):
        bb.classify([])
    with pytest.raises(ValueError, match=r"found an array of shape \(8, 8\)"):
        bb.classify(np.zeros((8, 8), np.uint8))
    with pytest.raises(TypeError, match="image 0: expected a numpy array, found list"):
        bb.classify([[[0, 0, 0]]])
    with pytest.raises(ValueError, match="images differ in size"):
        bb.preprocess([_OK, np.zeros((8, 9, 3), np.uint8)])
    with pytest.raises(ValueError, match=r"expected a tensor \(N, 3, H, W\), found \(3, 8, 8\)"):
        bb.feature_maps(torch.zeros(3, 8, 8))
    with pytest.raises(ValueError, match="expected a non-empty float tensor"):
        bb.feature_maps(torch.zeros(1, 3, 8, 8, dtype=torch.uint8))
    assert bb.classify(np.zeros((2, 8, 8, 3), np.uint8)).shape == (2, 1000)


def test_unknown_backbone_names_the_known_ones():
    with pytest.raises(ValueError, match="unknown backbone 'resnet50'; known: efficientnet_lite0"):
        load_backbone("resnet50")


def test_folded_batchnorm_is_the_same_map(bb, photos):
    """`freeze` folds each BatchNorm into its conv; the maps are the unfolded network's
    (eval mode, same weights) up to float32 rounding."""
    unfolded = load_backbone("efficientnet_lite0", fold_batchnorm=False)
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in unfolded.modules())
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in bb.modules())
    x = bb.preprocess([cv2.resize(photos["coffee"], (320, 240))], None)
    folded, reference = bb.feature_maps(x), unfolded.feature_maps(x)
    for name, ref in reference.items():
        scale = float(ref.abs().max())
        np.testing.assert_allclose(folded[name].numpy(), ref.numpy(), atol=1e-4 * scale,
                                   err_msg=name)


def test_load_backbone_reads_the_weights_once_and_hands_out_copies(monkeypatch):
    from wsl_gym.features import backbone as module

    calls = []

    def loader(fold_batchnorm):
        calls.append(fold_batchnorm)
        return EfficientNetLite0().freeze(fold_batchnorm)

    monkeypatch.setitem(module.BACKBONES, "counted", loader)
    first, second = load_backbone("counted"), load_backbone("counted")
    assert calls == [True]
    assert first is not second
    for a, b in zip(first.parameters(), second.parameters(), strict=True):
        assert a is not b and torch.equal(a, b)
    module._loaded_backbone.cache_clear()
