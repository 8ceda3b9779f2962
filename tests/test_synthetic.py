"""The synthetic world: determinism, round trips, the domain shift and disjoint classes."""

from __future__ import annotations

import filecmp
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from wsl_gym.data import SPLITS, load_scenario
from wsl_gym.data.inspect import contact_sheet, format_stats, split_stats
from wsl_gym.data.synthetic import PRESETS, get_preset, is_intact, make_scenario, world_classes
from wsl_gym.data.synthetic.objects import Light, Pose, make_classes, render_object


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def test_tiny_is_within_its_limits(tiny):
    sizes = {s: len(tiny.splits[s]) for s in SPLITS}
    assert sizes == {"labeled": 60, "stream": 60, "val": 20, "test": 20}
    assert len(tiny.class_names) == 4


def test_same_seed_gives_byte_identical_files(tiny_dir, tmp_path):
    again = make_scenario("tiny", tmp_path / "again", seed=0, n_jobs=1, progress=False)
    assert _files(again) == _files(tiny_dir)
    match, mismatch, errors = filecmp.cmpfiles(tiny_dir, again, _files(tiny_dir), shallow=False)
    assert mismatch == [] and errors == []


def test_another_seed_gives_other_frames_of_the_same_objects(tiny_dir, tmp_path):
    other = make_scenario("tiny", tmp_path / "other", seed=1, progress=False)
    a, b = load_scenario(tiny_dir), load_scenario(other)
    assert a.class_names == b.class_names
    assert (
        json.loads((tiny_dir / "scenario.json").read_text())["metadata"]["classes"]
        == json.loads((other / "scenario.json").read_text())["metadata"]["classes"]
    )
    assert not filecmp.cmp(a.stream[0].image_path, b.stream[0].image_path, shallow=False)


def test_intact_scenario_is_reused_and_a_changed_one_rebuilt(tiny_dir, tmp_path):
    root = tmp_path / "tiny"
    shutil.copytree(tiny_dir, root)
    config = get_preset("tiny")
    assert is_intact(root, config, 0)
    assert not is_intact(root, config, 1)
    image = next((root / "JPEGImages").iterdir())
    image.write_bytes(b"corrupt")
    assert not is_intact(root, config, 0)
    make_scenario("tiny", root, seed=0, progress=False)
    assert is_intact(root, config, 0)
    assert filecmp.cmp(image, tiny_dir / "JPEGImages" / image.name, shallow=False)


def test_boxes_lie_inside_their_images_and_stream_is_time_ordered(tiny):
    for split in SPLITS:
        for f in tiny.splits[split]:
            assert f.width == 160 and f.height == 120
            if len(f.boxes):
                assert (f.boxes[:, :2] >= 0).all() and (f.boxes[:, 2] <= f.width - 1).all()
                assert (f.boxes[:, 3] <= f.height - 1).all()
                assert (f.boxes[:, 2:] >= f.boxes[:, :2]).all()
    by_sequence: dict[str, list[int]] = {}
    for f in tiny.stream:
        by_sequence.setdefault(f.sequence, []).append(f.index)
    assert all(ix == list(range(len(ix))) for ix in by_sequence.values())


def test_boxes_are_the_visible_pixels_of_the_object():
    """A rendered sprite's box equals the tight box of its opaque pixels."""
    from wsl_gym.data.synthetic.scenes import annotate, composite

    cls = make_classes(1, np.random.default_rng(3))[0]
    rgb, alpha = render_object(cls, 40, Pose(yaw=0.7, pitch=0.3, roll=0.4), Light())
    canvas = np.zeros((100, 120, 3), np.float32)
    ids = np.zeros((100, 120), np.int16)
    composite(canvas, ids, rgb, alpha, 30, 20, 1)
    boxes, labels, difficult = annotate(ids, {1: 5}, {1: float((alpha > 0.5).sum())})
    ys, xs = np.nonzero(alpha > 0.5)
    expected = [30 + xs.min(), 20 + ys.min(), 30 + xs.max(), 20 + ys.max()]
    np.testing.assert_array_equal(boxes[0], expected)
    assert labels.tolist() == [5] and difficult.tolist() == [False]


def test_handheld_objects_are_larger_than_table_top_ones(tiny):
    stats = split_stats(tiny)
    assert stats["labeled"]["boxes_per_image"] == 1.0
    assert stats["stream"]["boxes_per_image"] > 1.5
    assert stats["labeled"]["mean_box_side"] > 1.4 * stats["stream"]["mean_box_side"]
    assert "labeled" in format_stats(tiny, stats)


def test_shift_parameter_moves_the_table_top_scale(tmp_path):
    near = get_preset("tiny", shift=0.0).table_domain()
    far = get_preset("tiny", shift=1.0).table_domain()
    assert (
        near[0] == get_preset("tiny").handheld_size and far[0] == get_preset("tiny").tabletop_size
    )
    assert near[1] < far[1]
    with pytest.raises(ValueError, match="shift"):
        get_preset("tiny", shift=1.5)
    with pytest.raises(ValueError, match="nonsense"):
        get_preset("tiny", nonsense=1)
    with pytest.raises(ValueError, match="unknown preset"):
        get_preset("huge")


def test_dwell_spread_changes_only_the_stream_layouts_lengths(tiny_dir, tmp_path):
    """The robot lingers: unequal layout lengths, same total, same tables; other splits and
    the default world's record (so older scenarios stay intact) unchanged."""
    root = make_scenario(get_preset("tiny", dwell_spread=1.0), tmp_path / "dwell", seed=0,
                         progress=False)
    base, dwell = load_scenario(tiny_dir), load_scenario(root)

    def layouts(s):
        seqs = [f.sequence for f in s.stream]
        return {q: (seqs.count(q), {int(c) for f in s.stream if f.sequence == q
                                    for c in f.labels}) for q in dict.fromkeys(seqs)}

    a, b = layouts(base), layouts(dwell)
    assert list(a) == list(b) and len(dwell.stream) == len(base.stream)
    assert len({n for n, _ in b.values()}) > 1 and all(n >= 2 for n, _ in b.values())
    classes = [set(a[q][1]) >= set(b[q][1]) for q in a]  # short takes may lose objects
    assert all(classes)
    for split in ("labeled", "val", "test"):
        assert [f.frame_id for f in getattr(base, split)] == [
            f.frame_id for f in getattr(dwell, split)]
        assert filecmp.cmp(getattr(base, split)[0].image_path,
                           getattr(dwell, split)[0].image_path, shallow=False)
    assert "dwell_spread" not in json.loads((tiny_dir / "scenario.json").read_text())[
        "metadata"]["generator"]["config"]
    with pytest.raises(ValueError, match="dwell_spread"):
        get_preset("tiny", dwell_spread=-1.0)


def test_pretraining_classes_are_disjoint_from_the_targets():
    targets, _ = world_classes(PRESETS["large-shift"])
    pretrain, _ = world_classes(PRESETS["pretrain"])
    assert {c.name for c in targets}.isdisjoint(c.name for c in pretrain)
    target_looks = {(c.shape, c.primary, c.secondary, c.pattern) for c in targets}
    assert target_looks.isdisjoint((c.shape, c.primary, c.secondary, c.pattern) for c in pretrain)


def test_some_classes_are_near_copies_of_others():
    classes, _ = world_classes(PRESETS["large-shift"])
    looks = [(c.shape, round(c.width, 6), c.frequency) for c in classes]
    assert len(set(looks)) < len(looks)


def test_contact_sheet_shows_every_split(tiny):
    sheet = contact_sheet(tiny, per_split=3, cell_width=80)
    assert sheet.dtype == np.uint8 and sheet.ndim == 3
    assert sheet.shape[0] >= 4 * 60


def _shrunk(name: str):
    """The preset with every part cut to one sequence of two frames (same code paths)."""
    from dataclasses import replace

    from wsl_gym.data.synthetic.presets import HandheldPart, SplitSpec

    config = get_preset(name)
    splits = {}
    for split, spec in config.splits.items():
        parts = tuple(
            replace(p, sequences_per_class=1, frames=2) if isinstance(p, HandheldPart)
            else replace(p, layouts=2, frames=2)
            for p in spec.parts
        )
        splits[split] = SplitSpec(parts, spec.shuffle)
    return replace(config, splits=splits, n_classes=min(config.n_classes, 5))


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_round_trips_through_disk(name, tmp_path):
    from wsl_gym.data.images import read_image
    from wsl_gym.data.synthetic.generate import _plan, _render

    config = _shrunk(name)
    root = make_scenario(config, tmp_path / name, seed=3, n_jobs=1, progress=False)
    scenario = load_scenario(root)
    assert scenario.class_names == tuple(c.name for c in world_classes(config)[0])
    expected = [f for job in _plan(config, 3) for f in _render((config, job))]
    loaded = [f for s in SPLITS for f in scenario.splits[s]]
    assert len(loaded) == len(expected)
    for got, want in zip(loaded, expected, strict=True):
        np.testing.assert_array_equal(got.boxes, want.boxes)
        np.testing.assert_array_equal(got.labels, want.labels)
        np.testing.assert_array_equal(got.difficult, want.difficult)
        image = read_image(got.image_path)
        assert image.shape == want.image.shape
        assert np.abs(image.astype(int) - want.image).mean() < 6  # JPEG of a noisy image
