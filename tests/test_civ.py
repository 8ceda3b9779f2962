"""CIV: the paste rule, known objects pass, background fails, caching changes nothing."""

from __future__ import annotations

import copy
import json
import os
import pickle
import shutil
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from reference import civ_reference

from wsl_gym._io import Claim, InUse
from wsl_gym.cache import WANTED_DIR
from wsl_gym.data.boxes import box_iou
from wsl_gym.detector import DetectorConfig, MinibootstrapConfig
from wsl_gym.detector.bank import Detections
from wsl_gym.detector.protocol import seed_detector
from wsl_gym.features.extractor import FeatureExtractor
from wsl_gym.scoring import CIVConfig, CrossImageValidator, civ_wanted, paste
from wsl_gym.scoring.civ import _RowsStore
from wsl_gym.scoring.civ_store import OLD_MAGICS, RowsStore, _checksum, quantise_rows


@pytest.mark.parametrize(("size", "expected"), [(50, 50), (90, 60), (10, 60)])
def test_paste_resizes_outside_0_2_to_0_6(size, expected):
    target = np.zeros((100, 200, 3), np.uint8)
    crop = np.full((size, size // 2 or 1, 3), 255, np.uint8)
    out, box = paste(target, crop, np.random.default_rng(0))
    h = box[3] - box[1] + 1
    assert h == expected
    x1, y1, x2, y2 = box.astype(int)
    assert (out[y1:y2 + 1, x1:x2 + 1] == 255).all()
    assert out.sum() == 255 * 3 * (y2 - y1 + 1) * (x2 - x1 + 1)
    assert 0 <= x1 and x2 < 200 and 0 <= y1 and y2 < 100


@pytest.fixture(scope="module")
def setting(tiny_features):
    scenario, feats = tiny_features
    config = DetectorConfig(n_centers=300, minibootstrap=MinibootstrapConfig(500, 4),
                            refine_dims=64)
    det = seed_detector(scenario, feats, config)
    return scenario, feats, det, FeatureExtractor()


def _one(box, label):
    return Detections(np.asarray([box], float), np.array([1.0]), np.array([label]),
                      np.array([0]))


def _known_object(scenario, feats, det):
    """The labeled frame whose box the seed scores highest (from its cached feature)."""
    def score(i):
        frame = scenario.labeled[i]
        return det.score_rows(det.basis_.phi(feats.gt(i)))[0, frame.labels[0]]

    best = max(range(len(scenario.labeled)), key=score)
    return best, scenario.labeled[best]


def test_a_well_known_object_passes_and_background_fails(setting):
    """At the paper's 0.5 the seed's scores rarely survive a new context here (the box is
    re-found, IoU > 0.5, but scores fall from ~1.0 to ~0.1-0.3: see the README), so the
    mechanism is tested at a threshold of 0: re-found known objects pass, background not."""
    scenario, feats, det, extractor = setting
    civ = CrossImageValidator(extractor, scenario.labeled, CIVConfig(threshold=0.0))
    i, frame = _known_object(scenario, feats["labeled"], det)
    known = civ.validate(det, i, frame, _one(frame.boxes[0], frame.labels[0]))
    assert known.passed and known.successes[0] >= 3 and known.score > 0.0
    stream = scenario.stream[0]
    corner = np.array([0, 0, 24, 24], float)
    assert box_iou(corner[None], stream.boxes).max(initial=0) == 0
    background = civ.validate(det, 0, stream, _one(corner, 0))
    assert not background.passed and background.successes[0] < 3


def test_same_seed_same_result_with_and_without_the_cache(setting, tmp_path):
    scenario, _, det, extractor = setting
    frame = scenario.stream[1]
    dets = _one(frame.boxes[0], frame.labels[0])
    fresh = CrossImageValidator(extractor, scenario.labeled, CIVConfig(seed=4))
    cached = CrossImageValidator(extractor, scenario.labeled, CIVConfig(seed=4), tmp_path)
    a, b = fresh.validate(det, 1, frame, dets), cached.validate(det, 1, frame, dets)
    reread = CrossImageValidator(extractor, scenario.labeled, CIVConfig(seed=4), tmp_path)
    c = reread.validate(det, 1, frame, dets)
    assert reread.extractions == 0 and cached.extractions == 5
    for other in (b, c):
        np.testing.assert_array_equal(a.successes, other.successes)
        np.testing.assert_allclose(a.consistency, other.consistency)
    assert fresh.validate(det, 1, frame, dets).score == a.score
    assert fresh.extractions == 5  # the second call was answered from memory
    # with no memory the disk cache answers, the same verdicts and consistencies
    forgetful = CrossImageValidator(extractor, scenario.labeled, CIVConfig(seed=4), tmp_path)
    forgetful.memory_bytes = 0
    for _ in range(2):
        d = forgetful.validate(det, 1, frame, dets)
        np.testing.assert_array_equal(a.successes, d.successes)
        np.testing.assert_allclose(a.consistency, d.consistency)
    assert forgetful.extractions == 0 and len(forgetful._rows) == 0
    # the plan names the stitched images without touching pixels: the cache's own files
    checked, trials = CrossImageValidator(extractor, scenario.labeled, CIVConfig(seed=4)
                                          ).plan(1, frame, dets)
    assert checked.tolist() == [0] and len(trials) == 5
    assert {f"{t.key}.npys" for t in trials} == {p.name for p in tmp_path.iterdir()}


def test_keys_name_images_from_the_scenario_folder_however_it_is_reached(
        setting, tmp_path, monkeypatch):
    """The scenario reached by a relative path, a symlink or from a moved copy names the
    same stitched images: its CIV cache serves it (keys once held the paths as spelled)."""
    scenario, _, det, extractor = setting
    root = scenario.root
    frame = scenario.stream[1]
    dets = _one(frame.boxes[0], frame.labels[0])

    def keys(labeled, frame, **kwargs):
        civ = CrossImageValidator(extractor, labeled, CIVConfig(seed=4), **kwargs)
        return [t.key for t in civ.plan(1, frame, dets)[1]]

    def under(base, f):
        return replace(f, image_path=base / f.image_path.relative_to(root))

    expected = keys(scenario.labeled, frame, root=root)
    (tmp_path / "link").symlink_to(root)
    moved = tmp_path / "moved"
    shutil.copytree(root / "JPEGImages", moved / "JPEGImages")
    monkeypatch.chdir(root.parent)
    relative = Path(root.name)
    for base, named in ((tmp_path / "link", tmp_path / "link"), (moved, moved),
                        (relative, relative)):
        labeled = [under(base, f) for f in scenario.labeled]
        assert keys(labeled, under(base, frame), root=named) == expected
    # without a root, the resolved absolute paths: a relative spelling is the same image
    assert keys([under(relative, f) for f in scenario.labeled],
                under(relative, frame)) == keys(scenario.labeled, frame)


@pytest.mark.parametrize("kind", ["float32", "int16"])
def test_kernel_rows_kept_on_disk_give_the_same_bits_and_serve_only_their_basis(
        setting, tmp_path, monkeypatch, kind):
    """The exact store (``float32``) gives the bits of rows computed in memory; the
    quantised one (``int16``) the same verdicts here, its scores within 1e-3."""
    scenario, _, det, extractor = setting
    frame = scenario.stream[1]
    dets = _one(frame.boxes[0], frame.labels[0])
    config = CIVConfig(seed=4, rows=kind)
    a = CrossImageValidator(extractor, scenario.labeled, config, tmp_path).validate(
        det, 1, frame, dets)
    keeping = CrossImageValidator(extractor, scenario.labeled, config, tmp_path,
                                  rows_on_disk=True)
    kept = keeping.validate(det, 1, frame, dets)
    if kind == "float32":
        np.testing.assert_array_equal(kept.consistency, a.consistency)
    else:
        np.testing.assert_array_equal(kept.successes, a.successes)
        np.testing.assert_allclose(kept.consistency, a.consistency, atol=1e-3)
    basis = det.basis_
    store = keeping.store(det)
    assert store.path == tmp_path / f"rows-{basis.fingerprint}-{kind}" and len(store) == 5
    assert pickle.loads(pickle.dumps(basis)).fingerprint == basis.fingerprint

    def no_rows(*args, **kwargs):
        raise AssertionError("rows computed although they were on disk")

    monkeypatch.setattr(basis, "scoring_rows", no_rows)
    reader = CrossImageValidator(extractor, scenario.labeled, config, tmp_path,
                                 rows_on_disk=True)
    for detector in (det, det.copy()):  # a copy of the seed shares its basis and its rows
        c = reader.validate(detector, 1, frame, dets)
        np.testing.assert_array_equal(c.successes, kept.successes)
        np.testing.assert_array_equal(c.consistency, kept.consistency)
    assert reader.extractions == 0
    moved = copy.copy(basis)
    moved.__dict__.pop("fingerprint")
    moved.centers = basis.centers + np.float32(1e-3)  # other centres: other rows
    assert moved.fingerprint != basis.fingerprint
    with pytest.raises(ValueError, match="cache_dir"):
        CrossImageValidator(extractor, scenario.labeled, config, rows_on_disk=True)
    with pytest.raises(ValueError, match="rows"):
        CIVConfig(rows="float16")


def test_a_damaged_cache_file_is_named_not_read_as_rows(setting, tmp_path):
    """A cache file cut short or overwritten is an error naming it, never scores from
    partial arrays."""
    scenario, _, det, extractor = setting
    frame, config = scenario.stream[1], CIVConfig(seed=4)
    dets = _one(frame.boxes[0], frame.labels[0])
    CrossImageValidator(extractor, scenario.labeled, config, tmp_path).validate(det, 1, frame, dets)
    _, trials = CrossImageValidator(extractor, scenario.labeled, config).plan(1, frame, dets)
    damaged = tmp_path / f"{trials[2].key}.npys"
    damaged.write_bytes(damaged.read_bytes()[:-100])
    with pytest.raises(ValueError, match=damaged.name):
        CrossImageValidator(extractor, scenario.labeled, config, tmp_path).validate(
            det, 1, frame, dets)


def test_processes_sharing_a_cache_extract_each_stitched_image_once(setting, tmp_path):
    """An image another holder has claimed is not extracted again: it is loaded once the
    holder has written it; an image whose claimer died (its claim file left, unlocked) is
    extracted here. The verdicts are those of a validator alone, and no claim file stays."""
    scenario, _, det, extractor = setting
    frame, config = scenario.stream[1], CIVConfig(seed=4)
    dets = _one(frame.boxes[0], frame.labels[0])
    alone = CrossImageValidator(extractor, scenario.labeled, config, tmp_path / "alone")
    expected = alone.validate(det, 1, frame, dets)
    _, trials = alone.plan(1, frame, dets)
    shared = tmp_path / "shared"
    other = Claim.take(shared / f"{trials[0].key}.claim")  # being extracted elsewhere
    assert other is not None and Claim.take(other.path) is None
    (shared / f"{trials[1].key}.claim").touch()  # its claimer died before writing it
    spy = CountingExtractor(extractor)
    civ = CrossImageValidator(spy, scenario.labeled, config, shared)
    result = {}
    worker = threading.Thread(target=lambda: result.update(r=civ.validate(det, 1, frame, dets)))
    worker.start()
    others = [shared / f"{t.key}.npys" for t in trials[1:]]
    deadline = time.monotonic() + 300
    while not all(p.exists() for p in others) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)  # the worker now waits for the claimed image
    assert worker.is_alive()
    tmp = shared / "written-elsewhere.tmp"
    shutil.copy(tmp_path / "alone" / f"{trials[0].key}.npys", tmp)
    os.replace(tmp, shared / f"{trials[0].key}.npys")
    other.release(done=True)
    worker.join(timeout=300)
    assert civ.extractions == 5 and spy.images == 4  # 5 missing here, 4 extracted here
    np.testing.assert_array_equal(result["r"].successes, expected.successes)
    np.testing.assert_array_equal(result["r"].consistency, expected.consistency)
    assert sorted(p.name for p in shared.iterdir()) == sorted(f"{t.key}.npys" for t in trials)


class CountingExtractor:
    """The extractor, counting the images it extracts (``slow``: seconds a call of the main
    thread waits first, so that a helper thread takes the images left to it)."""

    def __init__(self, inner: FeatureExtractor, slow: float = 0.0) -> None:
        self.inner, self.slow, self.images = inner, slow, 0

    def extract(self, images, *args, **kwargs):
        if threading.current_thread() is threading.main_thread():
            time.sleep(self.slow)
        self.images += len(images)
        return self.inner.extract(images, *args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.inner, name)


@pytest.fixture
def one_torch_thread(torch_threads):
    """This process on one torch thread, where CIV posts wanted images and helps."""
    torch_threads(1)


def test_images_posted_as_wanted_are_extracted_by_a_helper_bit_for_bit(
        setting, tmp_path, one_torch_thread):
    """On one torch thread, a validator extracts half of a frame's missing images and posts
    the rest as wanted; the helper thread (here this process's own) extracts those: the
    files are those of a validator alone, bit for bit, the verdicts its verdicts, and no
    want or claim is left."""
    scenario, _, det, extractor = setting
    frame, config = scenario.stream[1], CIVConfig(seed=4)
    dets = _one(frame.boxes[0], frame.labels[0])
    alone = CrossImageValidator(extractor, scenario.labeled, config, tmp_path / "alone")
    expected = alone.validate(det, 1, frame, dets)
    spy = CountingExtractor(extractor, slow=1.0)
    civ = CrossImageValidator(spy, scenario.labeled, config, tmp_path / "shared")
    result = civ.validate(det, 1, frame, dets)
    assert civ.extractions == 5 and spy.images == 5 and civ.helped >= 2
    np.testing.assert_array_equal(result.successes, expected.successes)
    np.testing.assert_array_equal(result.consistency, expected.consistency)
    for path in (tmp_path / "alone").glob("*.npys"):
        assert (tmp_path / "shared" / path.name).read_bytes() == path.read_bytes()
    assert not list((tmp_path / "shared" / WANTED_DIR).iterdir())
    assert not list((tmp_path / "shared").glob("*.claim"))
    pid = os.fork()  # beside a running helper: the fork waits for any image it extracts
    if pid == 0:
        os._exit(0 if not civ_wanted._helpers else 1)  # a child starts with no helper
    assert os.waitpid(pid, 0)[1] == 0


def test_helpers_are_off_with_more_torch_threads_or_the_switch(one_torch_thread, monkeypatch):
    assert civ_wanted.helping()
    monkeypatch.setenv(civ_wanted.HELPERS, "0")
    assert not civ_wanted.helping()
    monkeypatch.delenv(civ_wanted.HELPERS)
    torch.set_num_threads(2)
    assert not civ_wanted.helping()


def test_a_want_that_is_not_one_is_dropped_unextracted(setting, tmp_path):
    """A want whose JSON does not parse, or whose image is not the one its name's key
    hashes, is deleted and nothing is extracted; a posted one is extracted once."""
    scenario, _, det, extractor = setting
    frame = scenario.stream[1]
    spy = CountingExtractor(extractor)
    civ = CrossImageValidator(spy, scenario.labeled, CIVConfig(seed=4), tmp_path)
    _, trials = civ.plan(1, frame, _one(frame.boxes[0], frame.labels[0]))
    civ_wanted.post(tmp_path, {t.key: t.image for t in trials[:2]})
    wanted = tmp_path / WANTED_DIR
    (wanted / f"{trials[0].key}.want").write_text("{not json")
    (wanted / f"{trials[1].key}.want").write_text(json.dumps(trials[2].image))
    civ_wanted.post(tmp_path, {trials[3].key: trials[3].image})
    assert [civ.extract_wanted(wanted / f"{t.key}.want") for t in trials[:4]] == [
        False, False, False, True]
    assert spy.images == 1 and civ.helped == 1 and not list(wanted.iterdir())
    assert civ.extract_wanted(wanted / f"{trials[3].key}.want") is False  # gone: done


def test_batched_trials_match_the_one_at_a_time_reference(setting, tmp_path):
    """Planned trials, batched extraction and the caches give the straightforward path's
    verdicts: the seed's confident detections on stream frames (threshold -0.2)."""
    scenario, feats, det, extractor = setting
    stream = det.bank(feats["stream"], scenario.stream)
    civ = CrossImageValidator(extractor, scenario.labeled,
                              CIVConfig(threshold=-0.2, max_detections=2, trials=3,
                                        min_successes=2), tmp_path)
    checked = 0
    for i in range(0, len(stream), 3):
        d = det.predict(stream, i)
        frame = scenario.stream[i]
        result = civ.validate(det, i, frame, d)
        successes, consistency = civ_reference(civ, det, i, frame, d)
        np.testing.assert_array_equal(result.successes, successes)
        np.testing.assert_allclose(result.consistency, consistency, atol=1e-4)
        checked += len(successes)
    assert checked >= 15


@pytest.mark.parametrize("rows_on_disk", [False, True])
def test_the_first_proposals_setting_scores_only_those_rois_in_files_of_its_own(
        setting, tmp_path, rows_on_disk):
    """``CIVConfig(proposals=N)``: the straightforward path over each stitched image's first
    N RoIs (by objectness), cached apart from the exact path's files and rows."""
    scenario, feats, det, extractor = setting
    stream = det.bank(feats["stream"], scenario.stream)
    config = CIVConfig(threshold=-0.2, max_detections=2, trials=3, min_successes=2,
                       proposals=20)
    civ = CrossImageValidator(extractor, scenario.labeled, config, tmp_path, rows_on_disk)
    exact = CrossImageValidator(extractor, scenario.labeled,
                                replace(config, proposals=None), tmp_path)
    for i in (0, 4):
        d, frame = det.predict(stream, i), scenario.stream[i]
        result = civ.validate(det, i, frame, d)
        successes, consistency = civ_reference(civ, det, i, frame, d)
        np.testing.assert_array_equal(result.successes, successes)
        np.testing.assert_allclose(result.consistency, consistency, atol=1e-4)
        _, trials = civ.plan(i, frame, d)
        _, exact_trials = exact.plan(i, frame, d)
        assert {t.key for t in trials}.isdisjoint(t.key for t in exact_trials)
        for t in trials:
            boxes, roi_features = civ._load(t.key)
            assert len(boxes) == len(roi_features) == 20
    assert civ.extractions > 0
    if rows_on_disk:
        store = civ.store(det)
        assert store.path.name.endswith("-float32-p20") and len(store) == civ.extractions
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="proposals"):
            CIVConfig(proposals=bad)


def test_only_confident_detections_are_checked(setting):
    scenario, _, det, extractor = setting
    civ = CrossImageValidator(extractor, scenario.labeled)
    frame = scenario.stream[2]
    low = Detections(frame.boxes[:1].astype(float), np.array([0.2]), frame.labels[:1],
                     np.array([0]))
    result = civ.validate(det, 2, frame, low)
    assert len(result.detections) == 0 and not result.passed and result.score == 0.0
    assert civ.extractions == 0


def test_the_memory_store_drops_the_oldest_past_its_byte_bound():
    store = _RowsStore(limit=1000)
    sizes = [300, 400, 200, 500, 100]
    for k, n in enumerate(sizes):
        store.put(f"k{k}", (np.zeros(n, np.uint8),))
        kept = [j for j in range(k + 1) if f"k{j}" in store]
        # brute force: the newest entries whose sizes fit in the bound
        expected = []
        for j in range(k, -1, -1):
            if sum(sizes[i] for i in expected) + sizes[j] > 1000:
                break
            expected.insert(0, j)
        assert kept == expected and store.nbytes == sum(sizes[j] for j in kept) <= 1000
    store.put("k4", (np.zeros(50, np.uint8),))  # a replaced entry is counted once
    assert store.nbytes == sizes[2] + sizes[3] + 50 and len(store) == 3


def _store_arrays(k: int, P: int = 7, M: int = 16, r: int = 5):
    rng = np.random.default_rng(k)
    n = P - k % 3
    q, scale = quantise_rows(rng.normal(size=(n, M)).astype(np.float32))
    return (rng.random((n, 4)).astype(np.float32), q, scale,
            rng.random((n, r)).astype(np.float16))


def _key(k: int) -> str:
    return f"{k:032x}"


def _write_keys(path, keys):
    store = RowsStore(path, "int16", 7, 16, 5, capacity=10**9)
    for k in keys:
        store.put(_key(k), *_store_arrays(k))


def _check(store, k):
    got = store.get(_key(k))
    assert got is not None, k
    arrays, token = got
    for name, expected in zip(("boxes", "rows", "scale", "refine"), _store_arrays(k),
                              strict=True):
        np.testing.assert_array_equal(arrays[name], expected)
    assert store.valid(token)


def test_rows_store_two_processes_writing_at_once_and_a_reader_while_they_append(tmp_path):
    """Two processes write 200 images each into one store, half of them the same keys,
    while a reader here indexes and reads what is there: every image it finds is whole,
    and afterwards each of the 300 keys is in one slot with its own arrays."""
    import multiprocessing as mp

    path = tmp_path / "rows-x-int16"
    RowsStore(path, "int16", 7, 16, 5, capacity=10**9)
    ctx = mp.get_context("fork")
    writers = [ctx.Process(target=_write_keys, args=(path, list(range(lo, lo + 200))))
               for lo in (0, 100)]
    for w in writers:
        w.start()
    reader = RowsStore(path, "int16", 7, 16, 5, capacity=10**9)
    seen = set()
    while any(w.is_alive() for w in writers) or len(seen) < 300:
        reader.refresh()
        for k in range(300):
            if k not in seen and _key(k) in reader:
                _check(reader, k)
                seen.add(k)
        if not any(w.is_alive() for w in writers):
            reader.refresh()
            assert all(_key(k) in reader for k in range(300))
    for w in writers:
        w.join()
        assert w.exitcode == 0
    again = RowsStore(path, "int16", 7, 16, 5, capacity=10**9)
    assert len(again) == 300
    for k in range(300):
        _check(again, k)
    slots = (again.file.stat().st_size - 4096) // again.slot_bytes
    assert slots >= 300 and slots < 300 + 2 * 32


def test_rows_store_threads_writing_at_once(tmp_path):
    path = tmp_path / "rows-t-int16"
    workers = [threading.Thread(target=_write_keys, args=(path, list(range(lo, lo + 60))))
               for lo in (0, 30)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    store = RowsStore(path, "int16", 7, 16, 5, capacity=10**9)
    assert len(store) == 90
    for k in range(90):
        _check(store, k)


def test_rows_store_keeps_the_most_recently_used_within_its_bound(tmp_path):
    store = RowsStore(tmp_path / "s", "int16", 7, 16, 5, capacity=0)  # MIN_SLOTS slots
    from wsl_gym.scoring.civ_store import MIN_SLOTS

    for k in range(MIN_SLOTS):
        store.put(_key(k), *_store_arrays(k))
    _check(store, 0)  # used: the last to go
    for k in range(MIN_SLOTS, MIN_SLOTS + 10):
        store.put(_key(k), *_store_arrays(k))
    assert store.file.stat().st_size == 4096 + MIN_SLOTS * store.slot_bytes
    assert _key(0) in store and len(store) == MIN_SLOTS
    assert all(_key(k) not in store for k in range(1, 11))
    for k in [0, *range(11, MIN_SLOTS + 10)]:
        _check(store, k)


def test_rows_store_evicts_as_a_brute_force_lru_does(tmp_path, monkeypatch):
    """Random reads and writes into a full store keep exactly the keys an LRU of its
    slots keeps (strictly increasing clock: no ties)."""
    from collections import OrderedDict

    from wsl_gym.scoring import civ_store
    from wsl_gym.scoring.civ_store import MIN_SLOTS

    clock = iter(range(1, 10**6))
    monkeypatch.setattr(civ_store.time, "time", lambda: float(next(clock)))
    store = RowsStore(tmp_path / "s", "int16", 7, 16, 5, capacity=0)  # MIN_SLOTS slots
    lru: OrderedDict[int, None] = OrderedDict()
    rng = np.random.default_rng(0)
    for _ in range(600):
        k = int(rng.integers(150))
        if k in lru and rng.random() < 0.5:
            assert store.get(_key(k)) is not None
            lru.move_to_end(k)
        elif k not in lru:
            store.put(_key(k), *_store_arrays(k))
            lru[k] = None
            if len(lru) > MIN_SLOTS:
                lru.popitem(last=False)
        assert {key for key in range(150) if _key(key) in store} == set(lru)
    for k in lru:
        _check(store, k)


def test_rows_store_learns_others_writes_from_its_journal(tmp_path, monkeypatch):
    """A second handle indexes another's writes by the slots its journal names (no read
    of every slot header) and reads them all when more were written than it holds; a
    store whose header has no counts yet is counted once."""
    from wsl_gym.scoring import civ_store

    path = tmp_path / "rows-j-int16"
    writer = RowsStore(path, "int16", 7, 16, 5, capacity=10**9)
    reader = RowsStore(path, "int16", 7, 16, 5, capacity=10**9)
    for k in range(5):
        writer.put(_key(k), *_store_arrays(k))
    full_reads = []
    real = RowsStore._refresh
    monkeypatch.setattr(RowsStore, "_refresh", lambda self, full=False: (
        full_reads.append(full), real(self, full))[1])
    reader.refresh()
    assert not any(full_reads) and len(reader) == 5
    for k in range(5):
        _check(reader, k)
    for k in range(5, 5 + civ_store.JOURNAL + 1):  # more than the journal holds
        writer.put(_key(k), *_store_arrays(k % 7))
    reader.refresh()
    assert any(full_reads) and len(reader) == 6 + civ_store.JOURNAL
    monkeypatch.undo()
    with open(writer.file, "r+b") as f:  # as written before the header counted slots
        f.seek(civ_store._TALLY)
        f.write(bytes(civ_store.FILE_HEADER - civ_store._TALLY))
    old = RowsStore(path, "int16", 7, 16, 5, capacity=10**9)
    old.put(_key(10**6), *_store_arrays(0))
    again = RowsStore(path, "int16", 7, 16, 5, capacity=10**9)
    assert len(again) == 7 + civ_store.JOURNAL
    _check(again, 0)


def test_a_truncated_or_damaged_rows_store_is_named_not_trusted(tmp_path):
    path = tmp_path / "rows-d-int16"
    _write_keys(path, range(3))
    store = RowsStore(path, "int16", 7, 16, 5, capacity=10**9)
    slot = store._index[_key(1).encode()]
    with open(store.file, "r+b") as f:  # a flipped byte in slot 1's rows
        f.seek(4096 + slot * store.slot_bytes + 64 + 7 * 4 * 4 + 10)
        byte = f.read(1)
        f.seek(-1, 1)
        f.write(bytes([byte[0] ^ 0xFF]))
    damaged = RowsStore(path, "int16", 7, 16, 5, capacity=10**9)
    with pytest.warns(RuntimeWarning, match="slots.*damaged"):
        assert damaged.get(_key(1)) is None
    _check(damaged, 0)
    damaged.put(_key(1), *_store_arrays(1))  # made again
    _check(damaged, 1)
    with open(store.file, "r+b") as f:
        f.truncate(store.file.stat().st_size - 100)
    with pytest.raises(ValueError, match=f"{store.file}.*truncated"):
        RowsStore(path, "int16", 7, 16, 5, capacity=10**9)
    store.file.write_bytes(b"not a store")
    with pytest.raises(ValueError, match=f"{store.file}.*damaged"):
        RowsStore(path, "int16", 7, 16, 5, capacity=10**9)
    with pytest.raises(ValueError, match="layout"):
        _write_keys(tmp_path / "other", [0])
        RowsStore(tmp_path / "other", "int16", 7, 17, 5, capacity=10**9)


def test_the_slot_checksum_changes_with_any_changed_or_moved_word():
    words = np.random.default_rng(0).integers(0, 2**63, size=1003, dtype=np.uint64)
    base = _checksum(words)
    rng = np.random.default_rng(1)
    for _ in range(200):
        changed = words.copy()
        i = int(rng.integers(len(words)))
        changed[i] ^= np.uint64(1) << np.uint64(rng.integers(64))
        assert _checksum(changed) != base
        moved = words.copy()
        j = min(len(words) - 1, i + int(rng.choice([1, 2, 3, 4, 8, 37])))
        moved[[i, j]] = moved[[j, i]]
        assert i == j or _checksum(moved) != base
    assert _checksum(words.copy()) == base


def test_a_store_of_an_older_format_is_refused_naming_how_to_free_it(tmp_path):
    path = tmp_path / "rows-d-int16"
    _write_keys(path, range(2))
    file = path / "slots"
    data = bytearray(file.read_bytes())
    data[:len(OLD_MAGICS[0])] = OLD_MAGICS[0]
    file.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=f"{file}.*older.*wsl-gym cache clear --civ"):
        RowsStore(path, "int16", 7, 16, 5, capacity=10**9)


def test_a_full_disk_is_an_error_naming_the_store_and_its_bound(tmp_path, monkeypatch):
    import errno

    store = RowsStore(tmp_path / "s", "int16", 7, 16, 5, capacity=10**9)

    def full(*args):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", full)
    with pytest.raises(OSError, match="rows store .*slots.*bound.*WSL_GYM_CIV_CACHE_GB"):
        store.put(_key(0), *_store_arrays(0))
    assert store.file.stat().st_size == 4096 and len(RowsStore(
        tmp_path / "s", "int16", 7, 16, 5, capacity=10**9)) == 0


def test_the_features_files_are_pruned_to_what_the_rows_stores_leave_of_the_bound(
        setting, tmp_path, monkeypatch):
    scenario, _, det, extractor = setting
    monkeypatch.setenv("WSL_GYM_CIV_CACHE_GB", "0.000004")  # 4 kB
    civ = CrossImageValidator(extractor, scenario.labeled, CIVConfig(seed=4), tmp_path)
    for k in range(12):
        (tmp_path / f"{k:032x}.npys").write_bytes(b"x" * 300)
        os.utime(tmp_path / f"{k:032x}.npys", (k, k))
    assert civ.prune_features() == 12 * 300  # no store: the whole bound, 4 kB, is theirs
    assert len(list(tmp_path.glob("*.npys"))) == 12
    (tmp_path / "rows-a").mkdir()
    (tmp_path / "rows-a" / "slots").write_bytes(b"x" * 3000)  # leaves them 1 kB
    assert civ.prune_features() <= 900
    assert sorted(p.name for p in tmp_path.glob("*.npys")) == [f"{k:032x}.npys"
                                                             for k in (9, 10, 11)]
    (tmp_path / "rows-b").mkdir()
    (tmp_path / "rows-b" / "slots").write_bytes(b"x" * 3000)  # over it: 1 - ROWS_SHARE
    assert civ.prune_features() <= 0.9 * 400
    assert [p.name for p in tmp_path.glob("*.npys")] == [f"{11:032x}.npys"]
    monkeypatch.setenv("WSL_GYM_CIV_CACHE_GB", "x")
    with pytest.raises(ValueError, match="WSL_GYM_CIV_CACHE_GB"):
        CrossImageValidator(extractor, scenario.labeled)


def test_the_civ_bound_is_what_the_seed_caches_leave_of_the_one_bound(setting, tmp_path,
                                                                     monkeypatch):
    scenario, _, det, extractor = setting
    features = tmp_path / "features"
    (features / "civ").mkdir(parents=True)
    (features / "seed-detector-0123456789abcdef.stream.kernel.npy").write_bytes(b"x" * 3000)
    (features / "seed-detector-0123456789abcdef.pkl").write_bytes(b"x" * 1000)
    (features / "seed-detector-0123456789abcdef.stream.lock").touch()
    (features / "stream.roi_features.npy").write_bytes(b"x" * 5000)  # prepared: not a seed
    monkeypatch.setenv("WSL_GYM_CACHE_GB", "0.00001")  # 10 kB in all
    monkeypatch.setenv("WSL_GYM_CIV_CACHE_GB", "0.000008")
    idle = CrossImageValidator(extractor, scenario.labeled, CIVConfig(), features / "civ")
    assert idle.bound == 8000  # an idle seed is the evictor's, not a share of the bound
    in_use = InUse.hold(features / "seed-detector-0123456789abcdef.inuse")  # as a live env
    civ = CrossImageValidator(extractor, scenario.labeled, CIVConfig(), features / "civ")
    assert civ.bound == 10_000 - 4000
    monkeypatch.setenv("WSL_GYM_CIV_CACHE_GB", "0.000002")  # its own bound is lower
    assert CrossImageValidator(extractor, scenario.labeled, CIVConfig(),
                               features / "civ").bound == 2000
    monkeypatch.setenv("WSL_GYM_CACHE_GB", "0.000003")  # the seeds take it all
    assert CrossImageValidator(extractor, scenario.labeled, CIVConfig(),
                               features / "civ").bound == 0
    in_use.release()
