"""A scenario in the VOC devkit layout: `load_voc`, `VocWriter` and `verify_checksums`.

Layout of a scenario directory ``ROOT``::

    ROOT/scenario.json               {"format": "wsl-gym-scenario", "version": 1, "name": ...,
                                      "class_names": [...], "metadata": {...}}
    ROOT/JPEGImages/<file>           images; the XML <filename> names the file
    ROOT/Annotations/<id>.xml        VOC XML, plus optional <sequence> and <frame_index>
    ROOT/ImageSets/Main/<split>.txt  one frame id per line, in order, for each of SPLITS
    ROOT/checksums.sha256            "<sha256>  <relative path>" per file (sha256sum format)

VOC XML coordinates are 1-based inclusive pixels; in memory boxes are 0-based
(``x_memory = x_xml - 1``), as in py-faster-rcnn.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import shutil
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np

from ..scenario import SPLITS, Frame, Scenario, ScenarioError
from ._common import (
    ExistingFiles,
    Issues,
    OnError,
    check_box,
    check_class_names,
    make_scenario,
    parse_float,
    parse_int,
    read_json_object,
)

FORMAT = "wsl-gym-scenario"
VERSION = 1
CHECKSUMS = "checksums.sha256"
IMAGE_EXTS = (".png", ".jpg", ".jpeg")
_ID_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
_CHECKSUM_LINE = re.compile(r"([0-9a-fA-F]{64}) [ *](.+)")


# --------------------------------------------------------------------------- reading


def load_voc(root: str | Path, on_error: OnError = "raise") -> Scenario:
    """Load a scenario directory in the VOC devkit layout (see the module docstring).

    With ``on_error="skip"`` a bad frame is left out and listed in ``Scenario.skipped``;
    errors about the whole scenario (scenario.json, a split file) always raise.
    """
    root = Path(root)
    issues = Issues(on_error)
    name, class_names, metadata = _read_header(root / "scenario.json", root.name)
    label_of = {c: i for i, c in enumerate(class_names)}
    images = _Images(root / "JPEGImages")
    annotation_dir = root / "Annotations"
    first_listed: dict[str, Path] = {}
    splits: dict[str, list[Frame]] = {}
    for split in SPLITS:
        list_path = root / "ImageSets" / "Main" / f"{split}.txt"
        frames = splits[split] = []
        for position, frame_id in enumerate(_read_ids(list_path)):
            if frame_id in first_listed:
                issues.report(list_path, ScenarioError(
                    f"{list_path}: frame id {frame_id!r} listed twice "
                    f"(first in {first_listed[frame_id]})"
                ))
                continue
            first_listed[frame_id] = list_path
            xml_path = annotation_dir / f"{frame_id}.xml"
            try:
                frames.append(_read_frame(xml_path, frame_id, position, label_of, images))
            except ScenarioError as error:
                issues.report(xml_path, error)
    return make_scenario(name, class_names, splits, metadata, root, issues, root)


def _read_header(path: Path, default_name: str) -> tuple[str, tuple[str, ...], dict]:
    """Name, class names and metadata from scenario.json."""
    header = read_json_object(path, "not found (is this a scenario directory?)")
    if header.get("format", FORMAT) != FORMAT:
        raise ScenarioError(f"{path}: format must be {FORMAT!r} (found {header['format']!r})")
    if header.get("version", VERSION) != VERSION:
        raise ScenarioError(f"{path}: unsupported version {header['version']!r} (expected 1)")
    if "class_names" not in header:
        raise ScenarioError(f"{path}: missing 'class_names'")
    class_names = check_class_names(header["class_names"], f"{path}: class_names")
    name = header.get("name", default_name)
    metadata = header.get("metadata", {})
    if not isinstance(name, str) or not isinstance(metadata, dict):
        raise ScenarioError(f"{path}: 'name' must be a string and 'metadata' an object")
    return name, class_names, metadata


def _read_ids(path: Path) -> list[str]:
    """The frame ids of a split file, one per non-empty line."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ScenarioError(f"{path}: cannot read split file ({error.strerror})") from None
    return [line.strip() for line in text.splitlines() if line.strip()]


def _read_frame(
    path: Path, frame_id: str, position: int, label_of: Mapping[str, int], images: _Images
) -> Frame:
    """One `Frame` from its VOC XML file."""
    try:
        annotation = ET.parse(path).getroot()
    except FileNotFoundError:
        raise ScenarioError(f"{path}: annotation file not found") from None
    except ET.ParseError as error:
        raise ScenarioError(f"{path}: malformed XML ({error})") from None
    except OSError as error:
        raise ScenarioError(f"{path}: cannot read ({error.strerror})") from None
    if annotation.tag != "annotation":
        raise ScenarioError(f"{path}: root element must be <annotation> (found <{annotation.tag}>)")
    width = parse_int(_text(annotation, "size/width", path), f"{path}: size/width", 1)
    height = parse_int(_text(annotation, "size/height", path), f"{path}: size/height", 1)
    image_path = images.find(annotation.findtext("filename"), frame_id, path)
    sequence = annotation.findtext("sequence", "default").strip() or "default"
    index_text = annotation.findtext("frame_index")
    index = position if index_text is None else parse_int(index_text, f"{path}: frame_index")
    boxes, labels, difficult = [], [], []
    for k, obj in enumerate(annotation.findall("object")):
        where = f"{path}: object {k}"
        name = _text(obj, "name", where)
        if name not in label_of:
            raise ScenarioError(f"{where}: unknown class {name!r} (known: {list(label_of)})")
        xyxy = [
            parse_float(_text(obj, f"bndbox/{c}", where), f"{where}: bndbox/{c}") - 1.0
            for c in ("xmin", "ymin", "xmax", "ymax")
        ]
        boxes.append(check_box(xyxy, width, height, where))
        labels.append(label_of[name])
        difficult.append(parse_int(obj.findtext("difficult", "0"), f"{where}: difficult") != 0)
    return Frame(frame_id, image_path, width, height, boxes, labels, difficult, sequence, index)


def _text(element: ET.Element | None, tag: str, where: object) -> str:
    """The stripped text of a required descendant such as ``"size/width"``, or raise."""
    for part in tag.split("/"):  # find() of a plain tag is much faster than of a path
        element = None if element is None else element.find(part)
    text = None if element is None else element.text
    if text is None or not text.strip():
        raise ScenarioError(f"{where}: missing <{tag}>")
    return text.strip()


class _Images:
    """The files of ROOT/JPEGImages, listed once."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.files = ExistingFiles()

    def find(self, filename: str | None, frame_id: str, xml_path: Path) -> Path:
        """The image named by <filename> (else ``<id>.jpg|.png|.jpeg``); raise if absent."""
        filename = (filename or "").strip()
        candidates = [filename] if filename else [frame_id + ext for ext in IMAGE_EXTS]
        for candidate in candidates:
            path = self.folder / candidate
            if path in self.files:
                return path
        raise ScenarioError(f"{xml_path}: image file {self.folder / candidates[0]} not found")


# --------------------------------------------------------------------------- writing


class VocWriter:
    """Write a scenario in the VOC devkit layout atomically: all of it at ``root``, or nothing.

    Use as a context manager; frames go into a sibling temp folder which replaces ``root``
    on a clean exit and is deleted on an exception. An existing ``root`` is replaced only if
    it is empty or a scenario directory (has a scenario.json).
    """

    def __init__(
        self,
        root: str | Path,
        class_names: Sequence[str],
        *,
        name: str | None = None,
        metadata: Mapping[str, object] | None = None,
    ) -> None:
        self.root = Path(root)
        self.class_names = check_class_names(class_names, "VocWriter: class_names")
        self.name = self.root.name if name is None else name
        self.metadata = dict(metadata or {})
        try:
            json.dumps(self.metadata)
        except (TypeError, ValueError) as error:
            raise ValueError(f"VocWriter: metadata must be JSON-serialisable ({error})") from None
        self._tmp: Path | None = None
        self._used = False
        self._ids: dict[str, list[str]] = {s: [] for s in SPLITS}
        self._added: set[str] = set()
        self._digests: dict[str, str] = {}

    def __enter__(self) -> VocWriter:
        if self._used:
            raise RuntimeError("VocWriter: a writer can be used for one `with` block only")
        self._used = True
        _check_replaceable(self.root)
        self.root.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.root.parent / f".{self.root.name}.tmp-{secrets.token_hex(4)}"
        for sub in ("JPEGImages", "Annotations", "ImageSets/Main"):
            (self._tmp / sub).mkdir(parents=True)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        tmp = self._tmp
        if tmp is None:
            return
        try:
            if exc_type is None:
                self._commit(tmp)
        finally:
            self._tmp = None
            shutil.rmtree(tmp, ignore_errors=True)  # a no-op once committed

    def add(
        self,
        split: str,
        frame_id: str,
        image: np.ndarray,
        boxes: np.ndarray | Sequence[Sequence[float]],
        labels: np.ndarray | Sequence[int],
        difficult: np.ndarray | Sequence[bool] | None = None,
        *,
        sequence: str = "default",
        index: int | None = None,
        ext: str = ".png",
    ) -> None:
        """Add one frame: image (H, W, 3) uint8 RGB; boxes (M, 4) 0-based inclusive xyxy.

        labels: (M,) ints in 0..len(class_names)-1; difficult: (M,) bool (default all
        False); index defaults to the frame's position in its split. Coordinates are
        written rounded to 2 decimals.
        """
        if self._tmp is None:
            raise RuntimeError("VocWriter.add: use the writer inside a `with` block")
        where = f"VocWriter.add(split={split!r}, frame_id={frame_id!r})"
        if split not in SPLITS:
            raise ValueError(f"{where}: split must be one of {SPLITS}")
        if not isinstance(frame_id, str) or not _ID_RE.fullmatch(frame_id):
            raise ValueError(f"{where}: frame id must match {_ID_RE.pattern}")
        if frame_id in self._added:
            raise ValueError(f"{where}: frame id already added")
        if not isinstance(sequence, str) or not sequence.strip() or sequence != sequence.strip():
            raise ValueError(f"{where}: sequence must be a non-empty string (found {sequence!r})")
        if ext.lower() not in IMAGE_EXTS:
            raise ValueError(f"{where}: ext must be one of {IMAGE_EXTS} (found {ext!r})")
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3 or image.size == 0:
            raise ValueError(
                f"{where}: image must be a (H, W, 3) uint8 RGB array "
                f"(found shape {image.shape}, dtype {image.dtype})"
            )
        height, width = image.shape[:2]
        boxes_, labels_, difficult_ = self._check_objects(where, boxes, labels, difficult, image)
        bgr = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)
        ok, encoded = cv2.imencode(ext, bgr)
        if not ok:
            raise ValueError(f"{where}: cv2.imencode failed for {ext!r}")
        filename = frame_id + ext
        index = len(self._ids[split]) if index is None else index
        xml = _frame_xml(filename, width, height, sequence, int(index), boxes_,
                         [self.class_names[i] for i in labels_], difficult_)
        self._write(f"JPEGImages/{filename}", encoded.tobytes())
        self._write(f"Annotations/{frame_id}.xml", xml)
        self._ids[split].append(frame_id)
        self._added.add(frame_id)

    def _check_objects(
        self, where: str, boxes: object, labels: object, difficult: object, image: np.ndarray
    ) -> tuple[list[tuple[float, ...]], list[int], list[bool]]:
        """Validated boxes, labels and difficult flags of one frame."""
        boxes = np.asarray(boxes, dtype=np.float32)
        boxes = boxes.reshape(0, 4) if boxes.size == 0 else boxes
        labels = np.asarray(labels).reshape(-1)
        if difficult is None:
            difficult = np.zeros(len(labels), dtype=bool)
        difficult = np.asarray(difficult).reshape(-1)
        if boxes.ndim != 2 or boxes.shape[1] != 4:
            raise ValueError(f"{where}: boxes must have shape (M, 4) (found {boxes.shape})")
        if not (len(boxes) == len(labels) == len(difficult)):
            raise ValueError(
                f"{where}: boxes, labels and difficult must have the same length "
                f"(found {len(boxes)}, {len(labels)} and {len(difficult)})"
            )
        if labels.size and not np.issubdtype(labels.dtype, np.integer):
            raise ValueError(f"{where}: labels must be integers (found dtype {labels.dtype})")
        n = len(self.class_names)
        bad = [int(v) for v in labels if not 0 <= v < n]
        if bad:
            raise ValueError(f"{where}: label {bad[0]} outside 0..{n - 1}")
        height, width = image.shape[:2]
        checked = [check_box(b, width, height, f"{where}: object {k}") for k, b in enumerate(boxes)]
        return checked, [int(v) for v in labels], [bool(v) for v in difficult]

    def _write(self, relative: str, data: bytes) -> None:
        """Write a file into the temp folder and remember its sha256."""
        assert self._tmp is not None
        (self._tmp / relative).write_bytes(data)
        self._digests[relative] = hashlib.sha256(data).hexdigest()

    def _commit(self, tmp: Path) -> None:
        """Write split files, scenario.json and checksums, then move ``tmp`` to ``root``."""
        for split, ids in self._ids.items():
            self._write(f"ImageSets/Main/{split}.txt", "".join(i + "\n" for i in ids).encode())
        header = {"format": FORMAT, "version": VERSION, "name": self.name,
                  "class_names": list(self.class_names), "metadata": self.metadata}
        self._write("scenario.json", (json.dumps(header, sort_keys=True, indent=2) + "\n").encode())
        listing = "".join(f"{d}  {rel}\n" for rel, d in sorted(self._digests.items()))
        (tmp / CHECKSUMS).write_text(listing, encoding="utf-8")
        _replace_dir(tmp, self.root)


def _frame_xml(
    filename: str, width: int, height: int, sequence: str, index: int,
    boxes: Sequence[Sequence[float]], names: Sequence[str], difficult: Sequence[bool],
) -> bytes:
    """The VOC XML of one frame, boxes shifted to 1-based coordinates."""
    annotation = ET.Element("annotation")
    _sub(annotation, "folder", "JPEGImages")
    _sub(annotation, "filename", filename)
    size = _sub(annotation, "size")
    for tag, value in (("width", width), ("height", height), ("depth", 3)):
        _sub(size, tag, str(value))
    _sub(annotation, "sequence", sequence)
    _sub(annotation, "frame_index", str(index))
    for box, name, diff in zip(boxes, names, difficult, strict=True):
        obj = _sub(annotation, "object")
        _sub(obj, "name", name)
        _sub(obj, "truncated", "0")
        _sub(obj, "difficult", str(int(diff)))
        bndbox = _sub(obj, "bndbox")
        for tag, value in zip(("xmin", "ymin", "xmax", "ymax"), box, strict=True):
            _sub(bndbox, tag, _format_coordinate(value + 1.0))
    ET.indent(annotation)
    return (ET.tostring(annotation, encoding="unicode") + "\n").encode()


def _sub(parent: ET.Element, tag: str, text: str | None = None) -> ET.Element:
    """Append a child element with optional text."""
    child = ET.SubElement(parent, tag)
    child.text = text
    return child


def _format_coordinate(value: float) -> str:
    """An integer if integral after rounding to 2 decimals, else up to 2 decimals."""
    rounded = round(value, 2)
    return str(int(rounded)) if rounded.is_integer() else f"{rounded:.2f}".rstrip("0")


def _check_replaceable(root: Path) -> None:
    """Raise unless ``root`` is absent, empty, or a scenario directory."""
    if not root.exists():
        return
    if not root.is_dir() or (any(root.iterdir()) and not (root / "scenario.json").is_file()):
        raise FileExistsError(
            f"{root} exists and is not a scenario directory (no scenario.json); not replacing it"
        )


def _replace_dir(new: Path, root: Path) -> None:
    """Move ``new`` to ``root``; an existing ``root`` is moved aside, then deleted."""
    _check_replaceable(root)
    if not root.exists():
        os.rename(new, root)
        return
    old = root.parent / f".{root.name}.old-{secrets.token_hex(4)}"
    os.rename(root, old)
    try:
        os.rename(new, root)
    except BaseException:
        os.rename(old, root)
        raise
    shutil.rmtree(old, ignore_errors=True)


# --------------------------------------------------------------------------- checking


def verify_checksums(root: str | Path) -> list[str]:
    """Relative paths listed in ``root/checksums.sha256`` that are missing or altered."""
    root = Path(root)
    listing = root / CHECKSUMS
    try:
        lines = listing.read_text(encoding="utf-8").splitlines()
    except OSError as error:
        raise ScenarioError(f"{listing}: cannot read checksums ({error.strerror})") from None
    bad = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        match = _CHECKSUM_LINE.fullmatch(line)
        if match is None or Path(match[2]).is_absolute() or ".." in Path(match[2]).parts:
            raise ScenarioError(f"{listing}: line {n}: expected '<sha256>  <relative path>'")
        expected, relative = match[1].lower(), match[2]
        try:
            with open(root / relative, "rb") as f:
                actual = hashlib.file_digest(f, "sha256").hexdigest()
        except OSError:
            actual = None
        if actual != expected:
            bad.append(relative)
    return bad
