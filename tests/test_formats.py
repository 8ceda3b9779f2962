"""Tests of the scenario formats: VOC reader/writer, COCO and YCB-Video readers."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from wsl_gym.data.formats import VocWriter, load_coco, load_voc, load_ycb, verify_checksums
from wsl_gym.data.scenario import SPLITS, Frame, ScenarioError

CLASSES = ("mug", "book", "ball")
W, H = 32, 24


def _image(seed: int, width: int = W, height: int = H) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


# --------------------------------------------------------------------------- VOC


# (split, frame_id, boxes, labels, difficult, sequence, index)
VOC_FRAMES = [
    ("labeled", "labeled_00000", [[0, 0, W - 1, H - 1], [2.5, 3, 10.25, 12]], [0, 2],
     [False, True], "hand_003", 17),
    ("labeled", "labeled_00001", [], [], [], "hand_003", 18),
    ("stream", "stream_00000", [[5, 6, 5, 6]], [1], [False], "s0", 0),
    ("stream", "stream_00001", [[1, 2, 30, 20]], [1], [False], "s0", 1),
    ("val", "val_00000", [[3, 3, 8, 9]], [0], [False], "v", 4),
    ("test", "test_00000", [[4, 4, 9, 9], [0, 0, 1, 1]], [2, 0], [False, False], "t", 0),
]


def _write_voc(root: Path, ext: str = ".png") -> None:
    with VocWriter(root, CLASSES, name="tiny", metadata={"b": 1, "a": [1, 2]}) as w:
        for k, (split, fid, boxes, labels, difficult, seq, idx) in enumerate(VOC_FRAMES):
            w.add(split, fid, _image(k), boxes, labels, difficult, sequence=seq, index=idx,
                  ext=ext)


@pytest.fixture
def voc_root(tmp_path: Path) -> Path:
    root = tmp_path / "scenario"
    _write_voc(root)
    return root


def test_voc_round_trip(voc_root: Path) -> None:
    scenario = load_voc(voc_root)
    assert scenario.name == "tiny"
    assert scenario.class_names == CLASSES
    assert scenario.metadata == {"a": [1, 2], "b": 1}
    assert scenario.root == voc_root
    assert scenario.skipped == ()
    for split in SPLITS:
        expected = [
            Frame(fid, voc_root / "JPEGImages" / f"{fid}.png", W, H, boxes, labels, difficult,
                  seq, idx)
            for s, fid, boxes, labels, difficult, seq, idx in VOC_FRAMES
            if s == split
        ]
        assert list(scenario.splits[split]) == expected, split
    image = cv2.imread(str(scenario.labeled[0].image_path))[..., ::-1]
    np.testing.assert_array_equal(image, _image(0))


def test_voc_jpeg_images(tmp_path: Path) -> None:
    _write_voc(tmp_path / "s", ext=".jpg")
    frame = load_voc(tmp_path / "s").stream[0]
    assert frame.image_path.name == "stream_00000.jpg" and frame.image_path.is_file()


def test_voc_xml_is_one_based(voc_root: Path) -> None:
    xml = (voc_root / "Annotations" / "labeled_00000.xml").read_text()
    assert "<filename>labeled_00000.png</filename>" in xml
    assert "<xmin>1</xmin>" in xml and f"<xmax>{W}</xmax>" in xml and f"<ymax>{H}</ymax>" in xml
    assert "<xmin>3.5</xmin>" in xml and "<xmax>11.25</xmax>" in xml
    assert "<sequence>hand_003</sequence>" in xml and "<frame_index>17</frame_index>" in xml
    assert (voc_root / "ImageSets/Main/stream.txt").read_text() == "stream_00000\nstream_00001\n"
    header = (voc_root / "scenario.json").read_text()
    assert header.endswith("}\n")
    assert json.loads(header) == {"format": "wsl-gym-scenario", "version": 1, "name": "tiny",
                                  "class_names": list(CLASSES), "metadata": {"a": [1, 2], "b": 1}}


def test_voc_defaults_without_sequence_and_index(voc_root: Path) -> None:
    xml_path = voc_root / "Annotations" / "stream_00001.xml"
    xml = re.sub(r"\s*<(sequence|frame_index)>[^<]*</\1>", "", xml_path.read_text())
    xml_path.write_text(xml)
    frame = load_voc(voc_root).stream[1]
    assert (frame.sequence, frame.index) == ("default", 1)


def test_voc_write_is_byte_identical(tmp_path: Path) -> None:
    _write_voc(tmp_path / "a")
    _write_voc(tmp_path / "b")
    assert _files(tmp_path / "a") == _files(tmp_path / "b")


def test_verify_checksums(voc_root: Path) -> None:
    assert verify_checksums(voc_root) == []
    listed = (voc_root / "checksums.sha256").read_text().splitlines()
    assert len(listed) == len(_files(voc_root)) - 1
    assert all(re.fullmatch(r"[0-9a-f]{64}  \S+", line) for line in listed)
    xml = voc_root / "Annotations" / "val_00000.xml"
    xml.write_text(xml.read_text().replace("<xmin>4</xmin>", "<xmin>5</xmin>"))
    (voc_root / "JPEGImages" / "test_00000.png").unlink()
    assert verify_checksums(voc_root) == ["Annotations/val_00000.xml", "JPEGImages/test_00000.png"]
    (voc_root / "checksums.sha256").unlink()
    with pytest.raises(ScenarioError, match="checksums.sha256"):
        verify_checksums(voc_root)


def test_writer_exception_leaves_root_untouched(voc_root: Path) -> None:
    before = _files(voc_root)
    with pytest.raises(RuntimeError, match="boom"):
        with VocWriter(voc_root, ["other"]) as w:
            w.add("labeled", "x", _image(9), [[0, 0, 3, 3]], [0])
            raise RuntimeError("boom")
    assert _files(voc_root) == before
    assert [p.name for p in voc_root.parent.iterdir()] == ["scenario"]


def test_writer_replaces_existing_scenario(voc_root: Path) -> None:
    with VocWriter(voc_root, ["other"], name="new") as w:
        w.add("val", "only", _image(5), [[1, 1, 4, 4]], [0])
    scenario = load_voc(voc_root)
    assert scenario.class_names == ("other",) and [f.frame_id for f in scenario.val] == ["only"]
    assert scenario.labeled == () and verify_checksums(voc_root) == []
    assert [p.name for p in voc_root.parent.iterdir()] == ["scenario"]


def test_writer_refuses_to_replace_other_directory(tmp_path: Path) -> None:
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "precious.txt").write_text("keep")
    with pytest.raises(FileExistsError, match="not a scenario directory"):
        with VocWriter(tmp_path / "home", CLASSES):
            pass
    assert (tmp_path / "home" / "precious.txt").read_text() == "keep"


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"split": "train"}, "split must be one of"),
        ({"frame_id": "stream_00000"}, "already added"),
        ({"frame_id": "a/b"}, "frame id must match"),
        ({"image": np.zeros((H, W), np.uint8)}, r"\(H, W, 3\) uint8"),
        ({"image": np.zeros((H, W, 3), np.float32)}, r"\(H, W, 3\) uint8"),
        ({"boxes": [[0, 0, W, 5]]}, "outside the 32x24 image"),
        ({"boxes": [[5, 5, 4, 8]]}, "degenerate"),
        ({"boxes": [[np.nan, 0, 3, 3]]}, "not finite"),
        ({"labels": [3]}, "label 3 outside 0..2"),
        ({"labels": [0, 1]}, "same length"),
        ({"ext": ".bmp"}, "ext must be one of"),
    ],
    ids=lambda v: v if isinstance(v, str) else None,
)
def test_writer_rejects_bad_input(tmp_path: Path, kwargs: dict, match: str) -> None:
    args = {"split": "stream", "frame_id": "f", "image": _image(0), "boxes": [[0, 0, 3, 3]],
            "labels": [0]} | kwargs
    with pytest.raises(ValueError, match=match):
        with VocWriter(tmp_path / "s", CLASSES) as w:
            w.add("stream", "stream_00000", _image(1), [], [])
            w.add(**args)
    assert not any(tmp_path.iterdir())


def _edit(relative: str, old: str, new: str) -> Callable[[Path], None]:
    def edit(root: Path) -> None:
        path = root / relative
        text = path.read_text()
        assert old in text, (old, relative)
        path.write_text(text.replace(old, new, 1))

    return edit


def _remove(relative: str) -> Callable[[Path], None]:
    return lambda root: (root / relative).unlink()


XML0 = "Annotations/labeled_00000.xml"  # objects: mug (1, 1, 32, 24), ball (3.5, 4, 11.25, 13)
BAD_VOC = {
    "no scenario.json": (_remove("scenario.json"), "scenario.json"),
    "malformed json": (_edit("scenario.json", "{", "{,"), "scenario.json"),
    "no class_names": (_edit("scenario.json", '"class_names"', '"classes"'), "scenario.json"),
    "no split file": (_remove("ImageSets/Main/val.txt"), "val.txt"),
    "xml absent": (_remove("Annotations/stream_00001.xml"), "stream_00001.xml"),
    "truncated xml": (_edit(XML0, "</annotation>", ""), "labeled_00000.xml"),
    "no size": (_edit(XML0, "<width>32</width>", ""), "labeled_00000.xml.*size/width"),
    "no name": (_edit(XML0, "<name>ball</name>", ""), "labeled_00000.xml: object 1.*name"),
    "no coord": (_edit(XML0, "<ymax>13</ymax>", ""), "labeled_00000.xml: object 1.*ymax"),
    "non-numeric": (_edit(XML0, "<ymax>13</ymax>", "<ymax>x</ymax>"),
                    "labeled_00000.xml: object 1.*number"),
    "unknown class": (_edit(XML0, "<name>ball</name>", "<name>cat</name>"),
                      "labeled_00000.xml: object 1: unknown class 'cat'"),
    "degenerate": (_edit(XML0, "<xmax>11.25</xmax>", "<xmax>2</xmax>"),
                   "labeled_00000.xml: object 1.*degenerate"),
    "nan": (_edit(XML0, "<ymin>4</ymin>", "<ymin>nan</ymin>"), "labeled_00000.xml.*not finite"),
    "x1 < 0": (_edit(XML0, "<xmin>1</xmin>", "<xmin>0</xmin>"), "labeled_00000.xml.*outside"),
    "x2 > W-1": (_edit(XML0, "<xmax>32</xmax>", "<xmax>33</xmax>"),
                 "labeled_00000.xml: object 0.*outside"),
    "y2 > H-1": (_edit(XML0, "<ymax>24</ymax>", "<ymax>24.5</ymax>"), "labeled_00000.xml.*outside"),
    "no image": (_remove("JPEGImages/stream_00000.png"), "stream_00000.png"),
    "listed twice": (_edit("ImageSets/Main/test.txt", "test_00000\n", "test_00000\nval_00000\n"),
                     "test.txt: frame id 'val_00000' listed twice"),
}


@pytest.mark.parametrize(("mutate", "match"), BAD_VOC.values(), ids=BAD_VOC.keys())
def test_load_voc_rejects_bad_input(voc_root: Path, mutate: Callable, match: str) -> None:
    mutate(voc_root)
    with pytest.raises(ScenarioError, match=match):
        load_voc(voc_root)


def test_load_voc_skips_bad_frames(voc_root: Path) -> None:
    BAD_VOC["truncated xml"][0](voc_root)
    BAD_VOC["no image"][0](voc_root)
    BAD_VOC["listed twice"][0](voc_root)
    with pytest.warns(UserWarning, match="skipped 3 bad input"):
        scenario = load_voc(voc_root, on_error="skip")
    assert [f.frame_id for f in scenario.labeled] == ["labeled_00001"]
    assert [f.frame_id for f in scenario.stream] == ["stream_00001"]
    assert [f.frame_id for f in scenario.test] == ["test_00000"]
    files = [Path(file).name for file, _ in scenario.skipped]
    assert files == ["labeled_00000.xml", "stream_00000.xml", "test.txt"]
    assert "stream_00000.png" in scenario.skipped[1][1]


@pytest.mark.parametrize("name", ["no scenario.json", "no split file"])
def test_load_voc_skip_still_raises_for_scenario_errors(voc_root: Path, name: str) -> None:
    mutate, match = BAD_VOC[name]
    mutate(voc_root)
    with pytest.raises(ScenarioError, match=match):
        load_voc(voc_root, on_error="skip")


def test_load_voc_rejects_bad_on_error(voc_root: Path) -> None:
    with pytest.raises(ValueError, match="on_error"):
        load_voc(voc_root, on_error="ignore")  # type: ignore[arg-type]


# --------------------------------------------------------------------------- COCO


def _coco(tmp_path: Path) -> tuple[dict[str, Path], Path]:
    """Two splits of COCO files over five small images; categories listed out of order."""
    image_dir = tmp_path / "images"
    image_dir.mkdir()
    for k in range(5):
        cv2.imwrite(str(image_dir / f"img{k}.jpg"), _image(k))
    categories = [{"id": 7, "name": "ball"}, {"id": 2, "name": "mug"}]
    stream = {
        "images": [
            {"id": 11, "file_name": "img1.jpg", "width": W, "height": H, "video_id": 3,
             "frame_id": 5},
            {"id": 10, "file_name": "img0.jpg", "width": W, "height": H, "video_id": 3,
             "frame_id": 4},
        ],
        "annotations": [
            {"id": 1, "image_id": 10, "category_id": 7, "bbox": [2, 3, 10, 5], "iscrowd": 0},
            {"id": 2, "image_id": 10, "category_id": 2, "bbox": [0, 0, W, H], "iscrowd": 1},
            {"id": 3, "image_id": 11, "category_id": 2, "bbox": [1.5, 2, 4.5, 3]},
        ],
        "categories": categories,
    }
    test = {
        "images": [{"id": 3, "file_name": "img3.jpg", "width": W, "height": H},
                   {"id": 1, "file_name": "img2.jpg", "width": W, "height": H}],
        "annotations": [{"id": 9, "image_id": 3, "category_id": 7, "bbox": [4, 4, 2, 2]}],
        "categories": categories[::-1],
    }
    paths = {"stream": tmp_path / "stream.json", "test": tmp_path / "test.json"}
    for split, data in (("stream", stream), ("test", test)):
        paths[split].write_text(json.dumps(data))
    return paths, image_dir


def test_load_coco_maps_boxes_labels_and_order(tmp_path: Path) -> None:
    paths, image_dir = _coco(tmp_path)
    scenario = load_coco(paths, image_dir, name="c")
    assert scenario.name == "c" and scenario.class_names == ("mug", "ball")
    assert scenario.labeled == () and scenario.val == ()
    assert list(scenario.stream) == [
        Frame("img0", image_dir / "img0.jpg", W, H, [[2, 3, 11, 7], [0, 0, W - 1, H - 1]],
              [1, 0], [False, True], "3", 4),
        Frame("img1", image_dir / "img1.jpg", W, H, [[1.5, 2, 5, 4]], [0], [False], "3", 5),
    ]
    assert list(scenario.test) == [
        Frame("img2", image_dir / "img2.jpg", W, H, [], [], [], "default", 0),
        Frame("img3", image_dir / "img3.jpg", W, H, [[4, 4, 5, 5]], [1], [False], "default", 1),
    ]


def _coco_edit(edit: Callable[[dict], None]) -> Callable[[Path], None]:
    def mutate(path: Path) -> None:
        data = json.loads(path.read_text())
        edit(data)
        path.write_text(json.dumps(data))

    return mutate


def _set_bbox(bbox: list[float]) -> Callable[[Path], None]:
    return _coco_edit(lambda d: d["annotations"][0].update(bbox=bbox))


BAD_COCO = {
    "malformed json": (lambda p: p.write_text('{"images": ['), "stream.json.*JSON"),
    "no image file": (lambda p: (p.parent / "images" / "img1.jpg").unlink(), "img1.jpg"),
    "unknown category": (_coco_edit(lambda d: d["annotations"][0].update(category_id=5)),
                         "stream.json: image 10 .*annotation 0: unknown category_id 5"),
    "outside": (_set_bbox([25, 3, 8, 5]), "stream.json.*annotation 0.*outside"),
    "zero width": (_set_bbox([2, 3, 0, 5]), "stream.json.*annotation 0.*non-positive"),
    "image absent": (_coco_edit(lambda d: d["annotations"][2].update(image_id=99)),
                     "stream.json: annotation 2: image_id 99"),
    "categories differ": (_coco_edit(lambda d: d["categories"][0].update(name="cat")),
                          "test.json: categories differ from those of .*stream.json"),
}


@pytest.mark.parametrize(("mutate", "match"), BAD_COCO.values(), ids=BAD_COCO.keys())
def test_load_coco_rejects_bad_input(tmp_path: Path, mutate: Callable, match: str) -> None:
    paths, image_dir = _coco(tmp_path)
    mutate(paths["stream"])
    with pytest.raises(ScenarioError, match=match):
        load_coco(paths, image_dir)


def test_load_coco_skips_bad_images(tmp_path: Path) -> None:
    paths, image_dir = _coco(tmp_path)
    BAD_COCO["unknown category"][0](paths["stream"])
    with pytest.warns(UserWarning, match="skipped 1 bad input"):
        scenario = load_coco(paths, image_dir, on_error="skip")
    assert [f.frame_id for f in scenario.stream] == ["img1"]
    assert scenario.skipped[0][0] == str(paths["stream"])


def test_load_coco_rejects_unknown_split(tmp_path: Path) -> None:
    paths, image_dir = _coco(tmp_path)
    with pytest.raises(ValueError, match="train"):
        load_coco({"train": paths["stream"]}, image_dir)


# --------------------------------------------------------------------------- YCB


def _ycb(root: Path, boxes: dict[str, str], classes: list[str] | None = None) -> Path:
    """A YCB-Video tree with one frame per ``"NNNN/XXXXXX"`` key and its box file text."""
    for k, (frame, text) in enumerate(sorted(boxes.items())):
        folder = root / "data" / frame.split("/")[0]
        folder.mkdir(parents=True, exist_ok=True)
        stem = frame.split("/")[1]
        cv2.imwrite(str(folder / f"{stem}-color.png"), _image(k))
        (folder / f"{stem}-box.txt").write_text(text)
    if classes is not None:
        (root / "classes.txt").write_text("".join(c + "\n" for c in classes))
    return root


YCB_BOXES = {
    "0000/000001": "002_can 1 2 10.5 12\n003_box 0 0 31 23\n",
    "0000/000002": "002_can 2 2 11 12\n",
    "0000/000003": "004_jar -0.5 3 32 23.8\n",
    "0001/000010": "003_box 5 5 9 9\n",
}


def test_load_ycb_maps_boxes_sequences_and_indices(tmp_path: Path) -> None:
    root = _ycb(tmp_path / "ycb", YCB_BOXES)
    scenario = load_ycb(root, {"stream": ["0000"], "test": ["0001/000010"]})
    assert scenario.class_names == ("002_can", "003_box", "004_jar")
    data = root / "data"
    assert list(scenario.stream) == [
        Frame("0000/000001", data / "0000/000001-color.png", W, H,
              [[1, 2, 10.5, 12], [0, 0, 31, 23]], [0, 1], [False, False], "0000", 1),
        Frame("0000/000002", data / "0000/000002-color.png", W, H, [[2, 2, 11, 12]], [0],
              [False], "0000", 2),
        Frame("0000/000003", data / "0000/000003-color.png", W, H, [[0, 3, W - 1, H - 1]], [2],
              [False], "0000", 3),  # clipped by at most CLIP_TOLERANCE
    ]
    assert list(scenario.test) == [
        Frame("0001/000010", data / "0001/000010-color.png", W, H, [[5, 5, 9, 9]], [1], [False],
              "0001", 10)
    ]


def test_load_ycb_class_names_step_and_ignored_classes(tmp_path: Path) -> None:
    root = _ycb(tmp_path / "ycb", YCB_BOXES, classes=["003_box", "002_can", "004_jar"])
    scenario = load_ycb(root, {"stream": ["0000"]}, frame_step=2)
    assert scenario.class_names == ("003_box", "002_can", "004_jar")
    assert [f.frame_id for f in scenario.stream] == ["0000/000001", "0000/000003"]
    assert scenario.stream[0].labels.tolist() == [1, 0]
    scenario = load_ycb(root, {"val": ["0000/000001"]}, class_names=["003_box"],
                        ignore_unknown_classes=True)
    assert scenario.val[0].labels.tolist() == [0]
    np.testing.assert_array_equal(scenario.val[0].boxes, [[0, 0, 31, 23]])
    with pytest.raises(ScenarioError, match="000001-box.txt: line 1: unknown class '002_can'"):
        load_ycb(root, {"val": ["0000/000001"]}, class_names=["003_box"])


def test_load_ycb_without_data_folder(tmp_path: Path) -> None:
    _ycb(tmp_path, {"0005/000000": "a 1 1 3 3\n"})
    root = tmp_path / "data"  # the sequence folders lie directly under this root
    frame = load_ycb(root, {"labeled": ["0005"]}).labeled[0]
    assert (frame.frame_id, frame.sequence, frame.index) == ("0005/000000", "0005", 0)
    assert frame.image_path == root / "0005" / "000000-color.png"


BAD_YCB = {
    "no box file": (_remove("data/0000/000002-box.txt"), "000002-box.txt"),
    "bad line": (_edit("data/0000/000002-box.txt", "002_can 2 2 11 12", "002_can 2 2 11"),
                 "000002-box.txt: line 1"),
    "non-numeric": (_edit("data/0000/000002-box.txt", "11 12", "11 x"),
                    "000002-box.txt: line 1.*number"),
    "degenerate": (_edit("data/0000/000002-box.txt", "2 2 11 12", "12 2 11 12"),
                   "000002-box.txt: line 1.*degenerate"),
    "outside by > 1 px": (_edit("data/0000/000002-box.txt", "11 12", "11 25.5"),
                          "000002-box.txt: line 1.*outside"),
    "no image": (_remove("data/0001/000010-color.png"), "000010-color.png"),
}


@pytest.mark.parametrize(("mutate", "match"), BAD_YCB.values(), ids=BAD_YCB.keys())
def test_load_ycb_rejects_bad_input(tmp_path: Path, mutate: Callable, match: str) -> None:
    root = _ycb(tmp_path, YCB_BOXES)
    mutate(root)
    with pytest.raises(ScenarioError, match=match):
        load_ycb(root, {"stream": ["0000"], "test": ["0001/000010"]})


def test_load_ycb_rejects_frame_listed_twice(tmp_path: Path) -> None:
    root = _ycb(tmp_path, YCB_BOXES)
    with pytest.raises(ScenarioError, match="000002-color.png: frame '0000/000002' listed twice"):
        load_ycb(root, {"stream": ["0000"], "test": ["0000/000002"]})


def test_load_ycb_skips_bad_frames_but_not_missing_sequences(tmp_path: Path) -> None:
    root = _ycb(tmp_path, YCB_BOXES)
    BAD_YCB["degenerate"][0](root)
    with pytest.warns(UserWarning, match="skipped 1 bad input"):
        scenario = load_ycb(root, {"stream": ["0000"]}, on_error="skip")
    assert [f.index for f in scenario.stream] == [1, 3]
    assert scenario.skipped[0][0].endswith("000002-color.png")
    with pytest.raises(ScenarioError, match="0007: sequence folder not found"):
        load_ycb(root, {"stream": ["0007"]}, on_error="skip")
