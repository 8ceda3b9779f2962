"""A scenario from COCO-JSON files, one per split: `load_coco`.

Each file holds the standard ``images``, ``annotations`` (``bbox`` = ``[x, y, w, h]`` in
continuous COCO coordinates) and ``categories``. A bbox becomes the 0-based inclusive box
``(x, y, x + w - 1, y + h - 1)``; ``iscrowd = 1`` marks it difficult. Optional image fields
``video_id``/``sequence`` and ``frame_id``/``frame_index`` give the sequence and index.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path, PurePosixPath

from ..scenario import SPLITS, Frame, Scenario, ScenarioError
from ._common import (
    ExistingFiles,
    Issues,
    OnError,
    check_box,
    check_class_names,
    check_split_keys,
    make_scenario,
    parse_float,
    parse_int,
    read_json_object,
)


def load_coco(
    annotation_files: Mapping[str, str | Path],
    image_dir: str | Path,
    on_error: OnError = "raise",
    name: str | None = None,
) -> Scenario:
    """Load a scenario from one COCO-JSON file per split; ``file_name``s are under ``image_dir``.

    A split missing from ``annotation_files`` is empty. Frames of a split are ordered by
    image id; frame ids are the ``file_name``s without extension. With ``on_error="skip"``
    bad images (and annotations of absent images) are left out and listed in
    ``Scenario.skipped``; errors about a whole file always raise.
    """
    check_split_keys(annotation_files, "load_coco: annotation_files")
    if not annotation_files:
        raise ValueError("load_coco: annotation_files is empty")
    image_dir = Path(image_dir)
    issues = Issues(on_error)
    files = ExistingFiles()
    reference: tuple[Path, list[tuple[int, str]]] | None = None
    first_split: dict[str, str] = {}
    splits: dict[str, list[Frame]] = {}
    for split in SPLITS:
        if split not in annotation_files:
            continue
        path = Path(annotation_files[split])
        data = _read_json(path)
        categories = _categories(data, path)
        if reference is None:
            reference = (path, categories)
        elif categories != reference[1]:
            raise ScenarioError(f"{path}: categories differ from those of {reference[0]}")
        label_of = {cid: i for i, (cid, _) in enumerate(categories)}
        frames = splits[split] = []
        for frame in _read_frames(data, path, image_dir, label_of, files, issues):
            if frame.frame_id in first_split:
                issues.report(path, ScenarioError(
                    f"{path}: image {frame.frame_id!r} is also in split "
                    f"{first_split[frame.frame_id]!r}"
                ))
                continue
            first_split[frame.frame_id] = split
            frames.append(frame)
    assert reference is not None
    class_names = [n for _, n in reference[1]]
    metadata = {
        "source_format": "coco",
        "annotation_files": {s: str(p) for s, p in annotation_files.items()},
        "image_dir": str(image_dir),
    }
    name = image_dir.name if name is None else name
    return make_scenario(name, class_names, splits, metadata, None, issues, reference[0])


def _read_json(path: Path) -> dict:
    """The top-level object of a COCO file."""
    data = read_json_object(path, "annotation file not found")
    for key in ("images", "annotations", "categories"):
        if not isinstance(data.get(key, []), list):
            raise ScenarioError(f"{path}: {key!r} must be a list")
    return data


def _categories(data: dict, path: Path) -> list[tuple[int, str]]:
    """``(id, name)`` of each category, sorted by id."""
    if not data.get("categories"):
        raise ScenarioError(f"{path}: missing or empty 'categories'")
    pairs = []
    for k, category in enumerate(data["categories"]):
        if not isinstance(category, dict) or "id" not in category or "name" not in category:
            raise ScenarioError(f"{path}: category {k} must be an object with 'id' and 'name'")
        pairs.append((parse_int(category["id"], f"{path}: category {k}: id"), category["name"]))
    pairs.sort()
    ids = [i for i, _ in pairs]
    if len(set(ids)) != len(ids):
        raise ScenarioError(f"{path}: duplicate category ids")
    check_class_names([n for _, n in pairs], f"{path}: categories")
    return pairs


def _read_frames(
    data: dict,
    path: Path,
    image_dir: Path,
    label_of: Mapping[int, int],
    files: ExistingFiles,
    issues: Issues,
) -> list[Frame]:
    """The frames of one COCO file, ordered by image id."""
    images: dict[int, dict] = {}
    for k, image in enumerate(data.get("images", [])):
        try:
            if not isinstance(image, dict) or "id" not in image:
                raise ScenarioError(f"{path}: image {k} must be an object with an 'id'")
            image_id = parse_int(image["id"], f"{path}: image {k}: id")
            if image_id in images:
                raise ScenarioError(f"{path}: image id {image_id} appears twice")
            images[image_id] = image
        except ScenarioError as error:
            issues.report(path, error)
    annotations: dict[int, list[tuple[int, dict]]] = {i: [] for i in images}
    for k, annotation in enumerate(data.get("annotations", [])):
        image_id = annotation.get("image_id") if isinstance(annotation, dict) else None
        if not _is_int(image_id) or image_id not in annotations:
            issues.report(path, ScenarioError(
                f"{path}: annotation {k}: image_id {image_id!r} is not among the images"
            ))
            continue
        annotations[image_id].append((k, annotation))
    frames = []
    for position, image_id in enumerate(sorted(images)):
        try:
            frames.append(_frame(images[image_id], annotations[image_id], path, image_dir,
                                 label_of, files, position))
        except ScenarioError as error:
            issues.report(path, error)
    return frames


def _frame(
    image: dict,
    annotations: list[tuple[int, dict]],
    path: Path,
    image_dir: Path,
    label_of: Mapping[int, int],
    files: ExistingFiles,
    position: int,
) -> Frame:
    """One `Frame` from a COCO image and its annotations."""
    where = f"{path}: image {image['id']}"
    file_name = image.get("file_name")
    if not isinstance(file_name, str) or not file_name:
        raise ScenarioError(f"{where}: missing 'file_name'")
    where = f"{path}: image {image['id']} ({file_name})"
    width = parse_int(image.get("width"), f"{where}: width", 1)
    height = parse_int(image.get("height"), f"{where}: height", 1)
    image_path = image_dir / file_name
    if image_path not in files:
        raise ScenarioError(f"{where}: image file {image_path} not found")
    sequence = image.get("video_id", image.get("sequence"))
    sequence = "default" if sequence is None else str(sequence)
    index = image.get("frame_id", image.get("frame_index"))
    index = position if index is None else parse_int(index, f"{where}: frame_id")
    boxes, labels, difficult = [], [], []
    for k, annotation in annotations:
        at = f"{where}: annotation {k}"
        category = annotation.get("category_id")
        if not _is_int(category) or category not in label_of:
            raise ScenarioError(f"{at}: unknown category_id {category!r}")
        bbox = annotation.get("bbox")
        if not isinstance(bbox, list) or len(bbox) != 4:
            raise ScenarioError(f"{at}: bbox must be [x, y, w, h] (found {bbox!r})")
        x, y, w, h = (parse_float(v, f"{at}: bbox") for v in bbox)
        if not (w > 0 and h > 0):
            raise ScenarioError(f"{at}: bbox {bbox} has a non-positive width or height")
        boxes.append(check_box((x, y, x + w - 1, y + h - 1), width, height, at))
        labels.append(label_of[category])
        difficult.append(bool(annotation.get("iscrowd", 0)))
    frame_id = str(PurePosixPath(file_name).with_suffix(""))
    return Frame(frame_id, image_path, width, height, boxes, labels, difficult, sequence, index)


def _is_int(value: object) -> bool:
    """Whether ``value`` is an int (not a bool)."""
    return isinstance(value, int) and not isinstance(value, bool)
