"""The optional torchvision Mask R-CNN extractor, on a randomly initialised model (no COCO
weights offline). Skipped as a whole where torchvision is not installed."""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

torchvision = pytest.importorskip(
    "torchvision", reason="torchvision absent: the optional [maskrcnn] extra is not installed")

from PIL import Image  # noqa: E402

from wsl_gym.data.scenario import SPLITS, Frame, Scenario  # noqa: E402
from wsl_gym.features.cache import load_features, prepare_features  # noqa: E402
from wsl_gym.features.maskrcnn import MaskRCNNConfig, MaskRCNNExtractor  # noqa: E402

H, W = 120, 160


def _random_state_dict(seed: int) -> dict[str, torch.Tensor]:
    """A torchvision maskrcnn_resnet50_fpn state_dict with random weights and batch-norm
    statistics (seeded here only: the global RNG is restored afterwards)."""
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        model = torchvision.models.detection.maskrcnn_resnet50_fpn(
            weights=None, weights_backbone=None)
        state = model.state_dict()
        for key, value in state.items():
            if key.endswith("running_var"):
                state[key] = 0.5 + torch.rand_like(value)
            elif key.endswith("running_mean"):
                state[key] = 0.1 * torch.randn_like(value)
        return state


@pytest.fixture(scope="module")
def weights_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("maskrcnn") / "random_maskrcnn.pth"
    torch.save(_random_state_dict(0), path)
    return path


@pytest.fixture(scope="module")
def config(weights_file: Path) -> MaskRCNNConfig:
    # min_size = the test images' height: they run at their own size (fast on a CPU)
    return MaskRCNNConfig(weights_path=str(weights_file), min_size=H, max_size=W,
                          num_proposals=100, bn_eps=1e-5)


@pytest.fixture(scope="module")
def extractor(config: MaskRCNNConfig) -> MaskRCNNExtractor:
    torch.set_num_threads(2)
    return MaskRCNNExtractor(config)


def _images(n: int, seed: int = 0, shape: tuple[int, int] = (H, W)) -> list[np.ndarray]:
    """Noise backgrounds with a few flat rectangles."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        im = rng.integers(0, 256, (*shape, 3), dtype=np.uint8)
        for _ in range(3):
            x, y = rng.integers(0, shape[1] - 30), rng.integers(0, shape[0] - 30)
            im[y:y + rng.integers(10, 30), x:x + rng.integers(10, 30)] = rng.integers(0, 256, 3)
        out.append(im)
    return out


def test_shapes_ranges_and_order(extractor):
    images = _images(2)
    extra = [np.array([[10, 20, 60, 90], [0, 0, W - 1, H - 1]]), None]
    results = extractor.extract(images, extra)
    assert len(results) == 2 and extractor.feature_dim == 1024
    for r, e in zip(results, (2, 0), strict=True):
        p = len(r.boxes)
        assert 0 < p <= extractor.num_proposals == 100
        assert r.boxes.shape == (p, 4) and r.boxes.dtype == np.float32
        assert r.objectness.shape == (p,) and r.objectness.dtype == np.float32
        assert r.roi_features.shape == (p, 1024) and r.roi_features.dtype == np.float32
        assert r.image_feature.shape == (256,) and r.image_feature.dtype == np.float32
        assert r.extra_features.shape == (e, 1024) and r.extra_features.dtype == np.float32
        assert ((r.objectness >= 0) & (r.objectness <= 1)).all()
        assert (np.diff(r.objectness) <= 0).all()
        assert (r.boxes[:, :2] >= 0).all()
        assert (r.boxes[:, 2] <= W - 1 + 1e-3).all() and (r.boxes[:, 3] <= H - 1 + 1e-3).all()
        assert (r.boxes[:, 2:] + 1 >= r.boxes[:, :2]).all()  # positive inclusive width
        assert np.isfinite(r.roi_features).all() and np.isfinite(r.image_feature).all()


def test_matches_torchvisions_own_rpn_and_box_head(extractor):
    """Proposals, scores and features equal those of torchvision's RegionProposalNetwork
    and box head run as in MaskRCNN.forward (here on a resized image: 2x upscaling)."""
    cfg = replace(extractor.config, min_size=2 * H, max_size=2 * W)
    big = MaskRCNNExtractor(cfg)
    (image,) = _images(1, seed=3)
    (r,) = big.extract([image])
    model = big.model
    with torch.inference_mode():
        image_list, _ = model.transform([torch.tensor(image).permute(2, 0, 1) / 255.0])
        maps = model.backbone(image_list.tensors)
        (boxes,), _ = model.rpn(image_list, maps)
        feats = model.roi_heads.box_head(
            model.roi_heads.box_roi_pool(maps, [boxes], image_list.image_sizes))
    assert image_list.image_sizes == [(2 * H, 2 * W)]
    expected = boxes.numpy() / 2.0 - np.array([0, 0, 1, 1])  # continuous -> inclusive
    np.testing.assert_allclose(r.boxes, expected, atol=1e-3)
    np.testing.assert_allclose(r.roi_features, feats.numpy(), rtol=1e-4, atol=1e-4)


def test_extra_box_features_equal_proposal_features(extractor):
    (image,) = _images(1, seed=1)
    (first,) = extractor.extract(image)
    pick = [0, 7, len(first.boxes) - 1]
    (again,) = extractor.extract([image], [first.boxes[pick]])
    np.testing.assert_array_equal(again.boxes, first.boxes)
    np.testing.assert_allclose(again.extra_features, first.roi_features[pick],
                               rtol=1e-5, atol=1e-5)


def test_batching_does_not_change_features(extractor):
    images = _images(3, seed=2)
    together = extractor.extract(images)
    alone = [extractor.extract([im])[0] for im in images]
    for a, b in zip(together, alone, strict=True):
        # batched convolutions round differently (boxes move by ~0.01 px), so features are
        # compared at 1e-3 of their largest magnitude
        np.testing.assert_allclose(a.boxes, b.boxes, atol=5e-2)
        scale = np.abs(b.roi_features).max()
        np.testing.assert_allclose(a.roi_features, b.roi_features, atol=1e-3 * scale)
        np.testing.assert_allclose(a.image_feature, b.image_feature,
                                   atol=1e-3 * np.abs(b.image_feature).max())


def test_other_image_sizes_and_c5_image_feature(config):
    ex = MaskRCNNExtractor(replace(config, image_map="c5"))
    odd = _images(1, seed=4, shape=(77, 103))[0]
    r_odd, r = ex.extract([odd, _images(1)[0]], [np.array([[5, 5, 40, 60]]), None])
    assert r_odd.image_feature.shape == r.image_feature.shape == (2048,)
    assert ex.image_feature_dim == 2048
    assert len(r_odd.boxes) > 0 and (r_odd.boxes[:, 2] <= 102 + 1e-3).all()
    assert r_odd.extra_features.shape == (1, 1024)


def test_fingerprint_follows_the_weights_bytes_not_the_path(extractor, config, tmp_path):
    fp = extractor.fingerprint()
    assert json.loads(json.dumps(fp)) == fp  # the cache compares it after a JSON round trip
    assert "weights_path" not in fp["config"] and fp["config"]["num_proposals"] == 100
    moved = tmp_path / "moved.pth"
    shutil.copyfile(config.weights_path, moved)
    assert MaskRCNNExtractor(replace(config, weights_path=str(moved))).fingerprint() == fp
    other = tmp_path / "other.pth"
    state = torch.load(config.weights_path, weights_only=True)
    state["rpn.head.conv.0.0.bias"] += 0.01
    torch.save(state, other)
    changed = MaskRCNNExtractor(replace(config, weights_path=str(other))).fingerprint()
    assert changed["weights_sha256"] != fp["weights_sha256"]
    assert MaskRCNNExtractor(replace(config, num_proposals=50)).fingerprint() != fp


def test_missing_or_wrong_weights_file(config, tmp_path):
    missing = tmp_path / "nowhere" / "maskrcnn.pth"
    with pytest.raises(FileNotFoundError, match="weights file not found: .*nowhere"):
        MaskRCNNExtractor(replace(config, weights_path=str(missing)))
    wrong = tmp_path / "wrong.pth"
    torch.save({"backbone.body.conv1.weight": torch.zeros(1)}, wrong)
    with pytest.raises(ValueError, match="wrong.pth: not a maskrcnn_resnet50_fpn state_dict"):
        MaskRCNNExtractor(replace(config, weights_path=str(wrong)))
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="garbage.pth: cannot read"):
        MaskRCNNExtractor(replace(config, weights_path=str(garbage)))


def test_training_checkpoint_is_accepted(extractor, tmp_path):
    path = tmp_path / "checkpoint.pth"
    torch.save({"model": torch.load(extractor.config.weights_path, weights_only=True),
                "epoch": 3}, path)
    ex = MaskRCNNExtractor(replace(extractor.config, weights_path=str(path)))
    (image,) = _images(1, seed=5)
    np.testing.assert_array_equal(ex.extract(image)[0].roi_features,
                                  extractor.extract(image)[0].roi_features)


def test_bad_inputs_name_the_image(extractor):
    good, bad = _images(1)[0], np.zeros((H, W, 3), np.float32)
    with pytest.raises(ValueError, match=r"image 1: expected uint8 RGB .*float32"):
        extractor.extract([good, bad])
    with pytest.raises(ValueError, match="image 0: expected uint8 RGB .* found list"):
        extractor.extract([[1, 2, 3]])
    with pytest.raises(ValueError, match=r"extra_boxes\[0\]: expected finite \(E, 4\)"):
        extractor.extract([good], [np.array([1.0, 2.0, 3.0])])
    with pytest.raises(ValueError, match="one entry per image"):
        extractor.extract([good, good], [None])
    with pytest.raises(ValueError, match="image_map must be one of"):
        MaskRCNNConfig(weights_path="x", image_map="p6")
    with pytest.raises(ValueError, match="max_size must be >= min_size"):
        MaskRCNNConfig(weights_path="x", min_size=800, max_size=600)


def test_missing_torchvision_says_which_extra_to_install(config, monkeypatch):
    monkeypatch.setitem(sys.modules, "torchvision", None)  # makes `import torchvision` fail
    with pytest.raises(ImportError, match=r"pip install 'wsl-gym\[maskrcnn\]'"):
        MaskRCNNExtractor(config)


def test_prepare_features_caches_maskrcnn_features(extractor, tmp_path):
    """The feature cache takes the extractor as it is: prepare, load, reuse."""
    images = _images(4, seed=6)
    splits = {}
    for k, split in enumerate(SPLITS):
        path = tmp_path / f"{split}.png"
        Image.fromarray(images[k]).save(path)
        splits[split] = (Frame(f"{split}-0", path, W, H, np.array([[10, 10, 50, 40]]),
                               np.array([0]), np.array([False])),)
    scenario = Scenario("mini", ("thing",), splits, root=tmp_path)
    prepare_features(scenario, extractor, progress=False)
    cached = load_features(scenario, extractor.fingerprint())
    r = extractor.extract([images[1]], [scenario.stream[0].boxes])[0]
    boxes, objectness, feats = cached["stream"].proposals(0)
    np.testing.assert_allclose(boxes, r.boxes, atol=1e-3)
    np.testing.assert_allclose(objectness, r.objectness, atol=1e-5)
    np.testing.assert_allclose(feats, r.roi_features, rtol=2e-3, atol=2e-3)  # float16
    np.testing.assert_allclose(cached["stream"].gt(0), r.extra_features, rtol=2e-3, atol=2e-3)
    assert cached["stream"].image_features.shape == (1, 256)

    class NoExtract(MaskRCNNExtractor):
        def extract(self, *args, **kwargs):
            raise AssertionError("the cache should have been reused")

    again = NoExtract(extractor.config)
    prepare_features(scenario, again, progress=False)  # same fingerprint: nothing recomputed
    load_features(scenario, again.fingerprint())
