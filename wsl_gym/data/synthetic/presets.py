"""Configuration of the synthetic world and its named presets.

A `WorldConfig` says which objects exist, how each split is filmed and how far the
table-top domain is from the handheld one. Presets are named configs:

- ``tiny``: 4 classes at 160 x 120, 60 / 60 / 20 / 20 frames, for tests.
- ``large-shift`` (the default): handheld (all four viewpoint transformations) ->
  table top, like iCubWorld Transformations -> TABLE-TOP. Stream on a white cloth
  (WHITE), val and test on other layouts on a polka-dot cloth (POIS).
- ``small-shift``: labeled and stream both handheld, labeled with translations only,
  stream with 2D rotation, 3D rotation and scaling, val and test with all of them mixed
  (iCWT TRANSL -> 2D ROT / 3D ROT / SCALE, tested on MIX).
- ``pretrain``: scenes of 30 *pretraining* classes, disjoint from the target classes,
  in both domains on every cloth, for training the class-agnostic region proposals.

``shift`` in [0, 1] moves the table-top splits' object scale, camera elevation and
lighting from the handheld domain's values (0) to the table-top values (1); the table,
its clutter and the co-occurring objects change at every value. The default, 0.5, is
the paper's regime: a model trained on handheld frames is precise on the table top but
misses most objects. At 1.0 it barely transfers (see the README for the measurements).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from wsl_gym.data.scenario import SPLITS
from wsl_gym.data.synthetic.objects import Light


@dataclass(frozen=True)
class HandheldPart:
    """Handheld sequences: for each class, ``sequences_per_class`` sequences cycling
    through ``transformations``, each keeping ``frames`` frames, one every ``frame_step``."""

    sequences_per_class: int
    frames: int
    transformations: tuple[str, ...]
    frame_step: int = 1


@dataclass(frozen=True)
class TabletopPart:
    """Table-top sequences: ``layouts`` tables (cloths cycled from ``cloths``), each filmed
    for ``frames`` kept frames, one every ``frame_step``."""

    layouts: int
    frames: int
    cloths: tuple[str, ...]
    frame_step: int = 1


@dataclass(frozen=True)
class SplitSpec:
    """The parts a split is made of, in order; ``shuffle`` shuffles its sequences."""

    parts: tuple[HandheldPart | TabletopPart, ...]
    shuffle: bool = False


@dataclass(frozen=True)
class WorldConfig:
    """Everything that defines a synthetic scenario except the rendering seed.

    Sizes are object heights as fractions of the image height. ``class_seed`` fixes the
    objects themselves, so scenarios made with other seeds show the same objects in new
    scenes. ``class_set`` is ``"target"`` or ``"pretrain"`` (the RPN's disjoint classes).
    ``dwell_spread`` (σ >= 0) makes the robot linger: each table-top layout of the
    stream is filmed for a share of the part's frames proportional to exp(σ·z), z ~ N(0, 1)
    (same total; 0: every layout for ``frames``); the layouts themselves do not change.
    """

    name: str
    splits: dict[str, SplitSpec]
    width: int = 320
    height: int = 240
    n_classes: int = 12
    class_set: str = "target"
    class_seed: int = 0
    shift: float = 0.5
    handheld_size: tuple[float, float] = (0.15, 0.4)
    tabletop_size: tuple[float, float] = (0.12, 0.23)
    handheld_pitch: float = 0.12
    tabletop_pitch: float = 0.5
    objects_per_table: tuple[int, int] = (4, 7)
    distractors_per_table: tuple[int, int] = (0, 2)
    handheld_light: Light = field(
        default_factory=lambda: Light((-0.5, 0.5, 0.7), 0.4, (1.06, 1.0, 0.88))
    )
    tabletop_light: Light = field(
        default_factory=lambda: Light((0.25, 0.8, 0.55), 0.3, (0.93, 1.0, 1.1))
    )
    noise: float = 0.012
    dwell_spread: float = 0.0

    def __post_init__(self) -> None:
        if sorted(self.splits) != sorted(SPLITS):
            raise ValueError(
                f"config {self.name!r}: splits must be {SPLITS}, got {list(self.splits)}"
            )
        if not 0.0 <= self.shift <= 1.0:
            raise ValueError(f"config {self.name!r}: shift must be in [0, 1], got {self.shift}")
        if self.dwell_spread < 0:
            raise ValueError(f"config {self.name!r}: dwell_spread must be >= 0, got "
                             f"{self.dwell_spread}")
        if self.class_set not in ("target", "pretrain"):
            raise ValueError(f"config {self.name!r}: unknown class_set {self.class_set!r}")

    def table_domain(self) -> tuple[tuple[float, float], float, Light]:
        """Object size range, camera pitch and light of the table-top splits at ``shift``."""
        s = self.shift

        def lerp(a: float, b: float) -> float:
            return (1 - s) * a + s * b

        size = (
            lerp(self.handheld_size[0], self.tabletop_size[0]),
            lerp(self.handheld_size[1], self.tabletop_size[1]),
        )
        a, b = self.handheld_light, self.tabletop_light
        light = Light(
            tuple(lerp(x, y) for x, y in zip(a.direction, b.direction, strict=True)),
            lerp(a.ambient, b.ambient),
            tuple(lerp(x, y) for x, y in zip(a.tint, b.tint, strict=True)),
        )
        return size, lerp(self.handheld_pitch, self.tabletop_pitch), light


ALL_VIEWS = ("transl", "rot2d", "rot3d", "scale")
ALL_CLOTHS = ("white", "pois", "wood", "checked", "plain")

PRESETS: dict[str, WorldConfig] = {
    "tiny": WorldConfig(
        name="tiny",
        width=160,
        height=120,
        n_classes=4,
        objects_per_table=(2, 4),
        distractors_per_table=(0, 1),
        splits={
            "labeled": SplitSpec((HandheldPart(3, 5, ALL_VIEWS, frame_step=3),)),
            "stream": SplitSpec((TabletopPart(3, 20, ("white",)),)),
            "val": SplitSpec((TabletopPart(2, 10, ("pois",), frame_step=4),)),
            "test": SplitSpec((TabletopPart(2, 10, ("pois",), frame_step=4),)),
        },
    ),
    "large-shift": WorldConfig(
        name="large-shift",
        splits={
            "labeled": SplitSpec((HandheldPart(5, 25, ALL_VIEWS),)),
            "stream": SplitSpec((TabletopPart(15, 100, ("white",)),)),
            "val": SplitSpec((TabletopPart(10, 20, ("pois",), frame_step=5),)),
            "test": SplitSpec((TabletopPart(25, 20, ("pois",), frame_step=5),)),
        },
    ),
    "small-shift": WorldConfig(
        name="small-shift",
        splits={
            "labeled": SplitSpec((HandheldPart(5, 25, ("transl",)),)),
            "stream": SplitSpec((HandheldPart(3, 42, ("rot2d", "rot3d", "scale")),), shuffle=True),
            "val": SplitSpec((HandheldPart(1, 17, ("mix",), frame_step=3),)),
            "test": SplitSpec((HandheldPart(2, 21, ("mix",), frame_step=3),)),
        },
    ),
    "pretrain": WorldConfig(
        name="pretrain",
        shift=1.0,
        n_classes=30,
        class_set="pretrain",
        tabletop_size=(0.1, 0.35),
        objects_per_table=(2, 7),
        splits={
            "labeled": SplitSpec(
                (
                    HandheldPart(1, 10, ("mix",), frame_step=5),
                    TabletopPart(120, 6, ALL_CLOTHS, frame_step=10),
                )
            ),
            "stream": SplitSpec(()),
            "val": SplitSpec((TabletopPart(20, 5, ALL_CLOTHS, frame_step=10),)),
            "test": SplitSpec(()),
        },
    ),
}


def get_preset(name: str, **overrides: object) -> WorldConfig:
    """The named preset, with fields replaced by ``overrides`` (unknown names raise)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known presets: {sorted(PRESETS)}")
    fields = set(WorldConfig.__dataclass_fields__)
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown WorldConfig field(s) {unknown}; known: {sorted(fields)}")
    return replace(PRESETS[name], **overrides)
