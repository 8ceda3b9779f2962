"""Render a `WorldConfig` into a scenario directory in the VOC layout.

Every sequence is rendered from its own generator, seeded by ``(seed, split, sequence)``,
so the output is byte-identical for a given preset and seed whatever the number of worker
processes. The directory is written atomically (`VocWriter`) and a second call with the
same preset and seed returns at once when the files are intact.
"""

from __future__ import annotations

import json
import multiprocessing
import sys
from concurrent.futures import ProcessPoolExecutor
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from wsl_gym._progress import progress_bar
from wsl_gym.data.formats.voc import VocWriter, verify_checksums
from wsl_gym.data.scenario import SPLITS
from wsl_gym.data.synthetic.objects import ObjectClass, make_classes
from wsl_gym.data.synthetic.presets import HandheldPart, TabletopPart, WorldConfig, get_preset
from wsl_gym.data.synthetic.scenes import RenderedFrame, handheld_sequence, tabletop_sequence

GENERATOR_VERSION = 1
_CLASS_STREAMS = {"target": 0, "distractor": 1, "pretrain": 2}


def world_classes(config: WorldConfig) -> tuple[list[ObjectClass], list[ObjectClass]]:
    """The labeled classes of ``config`` and the unlabeled distractor objects."""

    def draw(kind: str, n: int, prefix: str) -> list[ObjectClass]:
        rng = np.random.default_rng([config.class_seed, _CLASS_STREAMS[kind]])
        return make_classes(n, rng, prefix=prefix)

    prefix = "pre" if config.class_set == "pretrain" else "obj"
    return draw(config.class_set, config.n_classes, prefix), draw("distractor", 6, "clutter")


@dataclass(frozen=True)
class _Job:
    """One sequence to render."""

    split: str
    sequence: str
    part: HandheldPart | TabletopPart
    label: int  # the held class (handheld) or -1
    table: tuple[int, ...]  # classes on the table (table top)
    distractors: tuple[int, ...]
    cloth: str
    transformation: str
    key: tuple[int, ...]  # seeds the sequence's generator
    frames: int  # kept frames


def _dwell(part: TabletopPart, spread: float, rng: np.random.Generator) -> np.ndarray:
    """Kept frames of each layout of ``part``: ``part.frames`` each when ``spread`` is 0,
    else shares proportional to exp(spread·z) of the same total (at least 2 each)."""
    total = part.layouts * part.frames
    if spread == 0 or part.layouts < 2:
        return np.full(part.layouts, part.frames)
    w = np.exp(spread * rng.standard_normal(part.layouts))
    lengths = np.maximum(2, np.floor(total * w / w.sum())).astype(int)
    lengths[np.argmax(lengths)] += total - lengths.sum()  # the rounding, on the longest
    return lengths


def _plan(config: WorldConfig, seed: int) -> list[_Job]:
    """Every sequence of every split, in output order."""
    jobs: list[_Job] = []
    for split_index, split in enumerate(SPLITS):
        spec = config.splits[split]
        rng = np.random.default_rng([seed, split_index, 10_000])
        split_jobs: list[_Job] = []
        deck: list[int] = []
        for part_index, part in enumerate(spec.parts):
            if isinstance(part, HandheldPart):
                for label in range(config.n_classes):
                    for k in range(part.sequences_per_class):
                        tr = part.transformations[k % len(part.transformations)]
                        split_jobs.append(
                            _Job(
                                split,
                                f"{split}_hand_{label:02d}_{tr}_{k}",
                                part,
                                label,
                                (),
                                (),
                                "",
                                tr,
                                (seed, split_index, part_index, label, k),
                                part.frames,
                            )
                        )
                continue
            lengths = _dwell(part, config.dwell_spread if split == "stream" else 0.0,
                             np.random.default_rng([seed, split_index, part_index, 20_000]))
            for k in range(part.layouts):
                n = int(rng.integers(config.objects_per_table[0], config.objects_per_table[1] + 1))
                n = min(n, config.n_classes)
                table: list[int] = []
                while len(table) < n:  # a shuffled deck keeps the classes balanced
                    if not deck:
                        deck = list(rng.permutation(config.n_classes))
                    c = int(deck.pop())
                    if c not in table:
                        table.append(c)
                    elif len(set(deck) - set(table)) == 0:
                        deck = []
                lo, hi = config.distractors_per_table
                d = tuple(
                    int(x) for x in rng.choice(6, int(rng.integers(lo, hi + 1)), replace=False)
                )
                cloth = part.cloths[k % len(part.cloths)]
                split_jobs.append(
                    _Job(
                        split,
                        f"{split}_table_{cloth}_{k:03d}",
                        part,
                        -1,
                        tuple(table),
                        d,
                        cloth,
                        "",
                        (seed, split_index, part_index, 1000 + k),
                        int(lengths[k]),
                    )
                )
        if spec.shuffle:
            split_jobs = [split_jobs[i] for i in rng.permutation(len(split_jobs))]
        jobs.extend(split_jobs)
    return jobs


def _render(args: tuple[WorldConfig, _Job]) -> list[RenderedFrame]:
    """Render one planned sequence (runs in a worker process)."""
    config, job = args
    cv2.setNumThreads(1)
    classes, distractors = world_classes(config)
    rng = np.random.default_rng(list(job.key))
    part = job.part
    if isinstance(part, HandheldPart):
        return handheld_sequence(
            classes,
            job.label,
            job.transformation,
            job.frames,
            part.frame_step,
            config.width,
            config.height,
            config.handheld_size,
            config.handheld_light,
            rng,
            noise=config.noise,
        )
    size, pitch, light = config.table_domain()
    return tabletop_sequence(
        classes,
        list(job.table),
        [distractors[i] for i in job.distractors],
        job.cloth,
        job.frames,
        part.frame_step,
        config.width,
        config.height,
        size,
        pitch,
        light,
        rng,
        noise=config.noise,
    )


def _worker_context() -> multiprocessing.context.BaseContext:
    """Fork (works from any script) unless torch is loaded: forking a process whose
    OpenMP threads have run can deadlock the children, so then spawn (which needs the
    caller's script to have an ``if __name__ == "__main__"`` guard)."""
    return multiprocessing.get_context("spawn" if "torch" in sys.modules else "fork")


_LATER_FIELDS = {"dwell_spread": 0.0}
"""Config fields added after version 1, left out of the record at these defaults (so the
scenarios written before them stay intact)."""


def _generator_record(config: WorldConfig, seed: int) -> dict:
    """What identifies a generated scenario: version, preset, seed and the full config."""
    fields = {k: v for k, v in asdict(config).items()
              if k not in _LATER_FIELDS or v != _LATER_FIELDS[k]}
    return json.loads(
        json.dumps(
            {
                "version": GENERATOR_VERSION,
                "preset": config.name,
                "seed": seed,
                "config": fields,
            }
        )
    )


def is_intact(root: Path, config: WorldConfig, seed: int) -> bool:
    """True when ``root`` holds this exact config and seed and no file was changed."""
    meta = root / "scenario.json"
    if not meta.is_file():
        return False
    try:
        record = json.loads(meta.read_text())["metadata"]["generator"]
    except (ValueError, KeyError, TypeError):
        return False
    return record == _generator_record(config, seed) and not verify_checksums(root)


def make_scenario(
    preset: str | WorldConfig,
    out: str | Path,
    seed: int = 0,
    *,
    n_jobs: int = 2,
    force: bool = False,
    progress: bool = True,
) -> Path:
    """Render ``preset`` (a name or a `WorldConfig`) with ``seed`` into ``out``.

    Returns ``out``. Skips the work when ``out`` already holds the same intact scenario,
    unless ``force``. Uses ``n_jobs`` worker processes (1: in this process); once torch is
    loaded they are spawned, which re-imports the caller's ``__main__``, so code that may
    run from a script without an ``if __name__ == "__main__"`` guard passes ``n_jobs=1``.
    The output is byte-identical for every ``n_jobs``.
    """
    config = get_preset(preset) if isinstance(preset, str) else preset
    root = Path(out)
    if not force and is_intact(root, config, seed):
        return root
    classes, _ = world_classes(config)
    jobs = _plan(config, seed)
    n_frames = sum(job.part.frames for job in jobs)
    metadata = {
        "generator": _generator_record(config, seed),
        "domains": {split: _domain_of(config, split) for split in SPLITS},
        "classes": {c.name: {"shape": c.shape, "pattern": c.pattern} for c in classes},
    }
    counters = dict.fromkeys(SPLITS, 0)
    with ExitStack() as stack:
        w = stack.enter_context(
            VocWriter(root, [c.name for c in classes], name=config.name, metadata=metadata)
        )
        bar = stack.enter_context(
            progress_bar(total=n_frames, desc=f"make-scenario {config.name}", enabled=progress)
        )
        tasks = ((config, job) for job in jobs)
        if n_jobs <= 1:
            results = map(_render, tasks)
        else:
            pool = ProcessPoolExecutor(n_jobs, mp_context=_worker_context())
            results = stack.enter_context(pool).map(_render, tasks)
        for job, frames in zip(jobs, results, strict=True):
            for index, frame in enumerate(frames):
                counters[job.split] += 1
                w.add(
                    job.split,
                    f"{job.split}_{counters[job.split]:05d}",
                    frame.image,
                    frame.boxes,
                    frame.labels,
                    frame.difficult,
                    sequence=job.sequence,
                    index=index,
                    ext=".jpg",
                )
            bar.update(len(frames))
    return root


def _domain_of(config: WorldConfig, split: str) -> str:
    kinds = {
        "handheld" if isinstance(p, HandheldPart) else "tabletop"
        for p in config.splits[split].parts
    }
    return "+".join(sorted(kinds)) or "empty"
