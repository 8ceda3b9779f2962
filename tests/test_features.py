"""The extractor (backbone + shipped RPN + RoIAlign) and the resumable feature cache."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from wsl_gym.data import load_scenario
from wsl_gym.data.images import ImageError, read_image
from wsl_gym.features import cache as cache_module
from wsl_gym.features.cache import CacheError, load_features, prepare_features
from wsl_gym.features.extractor import ExtractorConfig, FeatureExtractor
from wsl_gym.features.rpn import top_k_order
from wsl_gym.features.rpn_training import proposal_recall


@pytest.fixture(scope="module")
def extractor() -> FeatureExtractor:
    torch.set_num_threads(2)
    return FeatureExtractor()


@pytest.mark.parametrize("k", [1, 7, 50, 99, 100, 150])
def test_top_k_order_is_the_stable_sorts_prefix(k):
    rng = np.random.default_rng(k)
    for values in (rng.normal(size=100), rng.integers(0, 5, 100).astype(np.float32),
                   np.zeros(100), np.r_[rng.normal(size=99), np.nan]):
        np.testing.assert_array_equal(top_k_order(values, k),
                                      np.argsort(-values, kind="stable")[:k])


def test_extract_gives_300_sorted_proposals_inside_the_image(extractor, tiny):
    frame = tiny.test[0]
    image = read_image(frame.image_path)
    (r,) = extractor.extract([image], [frame.boxes])
    assert r.boxes.shape == (300, 4) and r.objectness.shape == (300,)
    assert r.roi_features.shape == (300, extractor.feature_dim)
    assert r.roi_features.dtype == np.float32
    assert r.extra_features.shape == (len(frame.boxes), extractor.feature_dim)
    assert r.image_feature.shape == (320,)
    assert (np.diff(r.objectness) <= 0).all()
    assert (r.boxes[:, :2] >= 0).all() and (r.boxes[:, 2] <= frame.width - 1 + 1e-3).all()
    assert (r.boxes[:, 3] <= frame.height - 1 + 1e-3).all()


def test_extra_box_features_equal_proposal_features(extractor, tiny):
    image = read_image(tiny.stream[3].image_path)
    (first,) = extractor.extract([image])
    (again,) = extractor.extract([image], [first.boxes[[0, 7, 42]]])
    np.testing.assert_allclose(again.extra_features, first.roi_features[[0, 7, 42]], atol=1e-4)
    np.testing.assert_array_equal(again.boxes, first.boxes)


def test_batching_does_not_change_features(extractor, tiny):
    images = [read_image(f.image_path) for f in tiny.val[:3]]
    together = extractor.extract(images)
    alone = [extractor.extract([im])[0] for im in images]
    for a, b in zip(together, alone, strict=True):
        np.testing.assert_allclose(a.roi_features, b.roi_features, atol=1e-3)
        np.testing.assert_allclose(a.boxes, b.boxes, atol=1e-2)


def test_any_image_size_works_in_memory(extractor):
    image = np.random.default_rng(0).integers(0, 255, (77, 103, 3), dtype=np.uint8)
    (r,) = extractor.extract(image, [np.array([[5, 5, 40, 60]])])
    assert len(r.boxes) > 0 and (r.boxes[:, 2] <= 102 + 1e-3).all()
    assert r.extra_features.shape == (1, extractor.feature_dim)


@pytest.mark.parametrize(("image", "message"), [
    (np.zeros((10, 10, 3), np.float32), "image 0: expected uint8"),
    (np.zeros((10, 10), np.uint8), "image 0"),
    (np.zeros((0, 10, 3), np.uint8), "image 0"),
])
def test_bad_in_memory_images_are_named(extractor, image, message):
    with pytest.raises(ValueError, match=message):
        extractor.extract([image])


def test_rpn_recalls_unseen_target_objects(extractor, tiny):
    """The RPN never saw the target classes; it must still propose boxes on them."""
    recall = proposal_recall(extractor, tiny.test)
    assert recall["recall@0.5"] >= 0.85, recall


@pytest.fixture
def tiny_copy(tiny_dir, tmp_path):
    root = tmp_path / "tiny"
    shutil.copytree(tiny_dir, root, ignore=shutil.ignore_patterns("features"))
    return root


def test_cache_round_trip(extractor, tiny_features):
    scenario, _ = tiny_features  # prepared by prepare_features with the default extractor
    feats = load_features(scenario, extractor.fingerprint())
    for split, f in feats.items():
        frames = scenario.splits[split]
        assert len(f) == len(frames)
        assert f.gt_offsets[-1] == sum(len(fr.boxes) for fr in frames)
    boxes, obj, x = feats["val"].proposals(2)
    (direct,) = extractor.extract([read_image(scenario.val[2].image_path)], [scenario.val[2].boxes])
    np.testing.assert_allclose(boxes, direct.boxes, atol=1e-4)
    np.testing.assert_allclose(x, direct.roi_features, atol=2e-2, rtol=2e-3)  # float16
    np.testing.assert_allclose(feats["val"].gt(2), direct.extra_features, atol=2e-2, rtol=2e-3)


def test_interrupted_prepare_resumes_to_the_same_result(extractor, tiny_copy, tmp_path,
                                                        monkeypatch):
    scenario = load_scenario(tiny_copy)
    reference_root = tmp_path / "reference"
    shutil.copytree(tiny_copy, reference_root)
    reference = load_scenario(reference_root)
    prepare_features(reference, extractor, splits=("val",), progress=False)

    real, calls = cache_module._chunk_arrays, []

    def interrupting(*args, **kwargs):
        if len(calls) == 1:
            raise KeyboardInterrupt
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(cache_module, "_chunk_arrays", interrupting)
    with pytest.raises(KeyboardInterrupt):
        prepare_features(scenario, extractor, splits=("val",), progress=False)
    assert len(list((tiny_copy / "features" / "chunks" / "val").glob("*.npz"))) == 1
    monkeypatch.setattr(cache_module, "_chunk_arrays", real)
    prepare_features(scenario, extractor, splits=("val",), progress=False)
    for name in cache_module.ARRAYS:
        a = np.load(tiny_copy / "features" / f"val.{name}.npy")
        b = np.load(reference_root / "features" / f"val.{name}.npy")
        np.testing.assert_array_equal(a, b, err_msg=name)


def test_bad_image_is_named_and_earlier_batches_are_kept(extractor, tiny_copy):
    scenario = load_scenario(tiny_copy)
    bad = scenario.val[12].image_path  # in the second batch of 8
    good = bad.read_bytes()
    bad.write_bytes(good[: len(good) // 2])
    with pytest.raises(ImageError, match=bad.name):
        prepare_features(scenario, extractor, splits=("val",), progress=False)
    kept = list((tiny_copy / "features" / "chunks" / "val").glob("*.npz"))
    assert [p.name[:5] for p in kept] == ["00000"]
    bad.write_bytes(good)
    prepare_features(scenario, extractor, splits=("val",), progress=False)
    assert (tiny_copy / "features" / "val.roi_features.npy").exists()


def test_stale_or_missing_cache_is_refused(tiny_copy, tiny_features, tmp_path):
    with pytest.raises(CacheError, match="wsl-gym prepare"):
        load_features(load_scenario(tiny_copy))
    prepared = tmp_path / "prepared"  # a copy of the session's, features included
    shutil.copytree(tiny_features[0].root, prepared,
                    ignore=shutil.ignore_patterns("civ", "seed-detector-*"))
    scenario = load_scenario(prepared)
    load_features(scenario)
    other = FeatureExtractor(ExtractorConfig(roi_maps=(("stride16", 2),)))
    with pytest.raises(CacheError, match="another extractor"):
        load_features(scenario, other.fingerprint())
    image = scenario.test[0].image_path
    image.write_bytes(image.read_bytes() + b"\x00")
    with pytest.raises(CacheError, match="stale"):
        load_features(scenario)
