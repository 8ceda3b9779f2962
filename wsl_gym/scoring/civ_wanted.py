"""Stitched images one process wants, extracted on a core that another leaves idle.

SB3's vector envs step in lockstep: with CIV's cache cold, one worker's frame can need 20
new stitched images while the other's needs none, and the second waits for the first (a
full-action training run's two cores were 50-60% busy while its cache filled). So a
process extracting with one torch thread claims half of a frame's missing images
(:class:`~wsl_gym._io.Claim`) and posts the rest as wanted: ``<cache>/wanted/<key>.want``,
the JSON of the image's name (source image, pixel box, target image, pasted box, RoIs
kept), from which its key is made. Each process that runs CIV on that cache with one torch
thread keeps one helper thread (:func:`start_helper`): it takes a wanted image's claim,
stitches and extracts it with that process's extractor and saves its RoI file where the
poster looks for it. At one torch thread an image's features are the same bits in every
process and batch, so who extracts it changes nothing; a process on more threads (the
cores already its own, and other bits) neither posts nor helps.
"""

from __future__ import annotations

import atexit
import hashlib
import json
import os
import threading
import weakref
from collections.abc import Iterable
from pathlib import Path

import torch

from wsl_gym._io import atomic_write_bytes
from wsl_gym.cache import WANTED_DIR

__all__ = ["HELPERS", "WANTED_DIR", "helping", "image_key", "post", "start_helper",
           "withdraw"]

HELPERS = "WSL_GYM_CIV_HELPERS"
WANT_SUFFIX = ".want"
POLL_SECONDS = 0.01
"""How often an idle helper looks for wanted images (a listing of a near-empty folder)."""


def image_key(image: tuple) -> str:
    """The cache key of a stitched image named by ``image`` (source name, pixel box,
    target name, pasted box[, RoIs kept])."""
    return hashlib.sha256(repr(image).encode()).hexdigest()[:32]


def helping() -> bool:
    """Whether this process posts and helps: one torch thread, where helpers' bits are the
    poster's, unless ``$WSL_GYM_CIV_HELPERS`` is ``0`` (read when a process first extracts
    stitched images, and by the processes it starts)."""
    return torch.get_num_threads() == 1 and os.environ.get(HELPERS, "1") != "0"


def post(cache_dir: Path, images: dict[str, tuple]) -> set[str]:
    """Post ``images`` (key -> name) as wanted; returns the keys posted."""
    folder = cache_dir / WANTED_DIR
    folder.mkdir(exist_ok=True)
    for key, image in images.items():
        atomic_write_bytes(folder / f"{key}{WANT_SUFFIX}", json.dumps(image).encode())
    return set(images)


def withdraw(cache_dir: Path, keys: Iterable[str]) -> None:
    """Take back the wants of ``keys`` (those a helper took are gone already)."""
    for key in keys:
        (cache_dir / WANTED_DIR / f"{key}{WANT_SUFFIX}").unlink(missing_ok=True)


def read_want(path: Path) -> tuple | None:
    """The image a want names, as :func:`image_key` hashes it; None when the want is gone
    or is not one (its key does not match its name)."""
    try:
        source, box, target, pasted, *rois = json.loads(path.read_bytes())
        image = (source, tuple(int(v) for v in box), target, [float(v) for v in pasted],
                 *(int(n) for n in rois))
    except FileNotFoundError:
        return None
    except (ValueError, TypeError):
        path.unlink(missing_ok=True)
        return None
    if image_key(image) != path.name.removesuffix(WANT_SUFFIX):
        path.unlink(missing_ok=True)
        return None
    return image


class _Helper(threading.Thread):
    """Extracts the images wanted in ``cache_dir`` with ``validator``'s extractor; ends
    with the validator, or at :meth:`stop`. Started from a thread on one torch thread, it
    stays on one: a thread keeps the count it started with, whatever the process's main
    thread sets later (an evaluation raising it to the cores)."""

    def __init__(self, validator, cache_dir: Path) -> None:
        super().__init__(name=f"wsl-gym-civ-helper-{cache_dir.parent.parent.name}",
                         daemon=True)
        self._validator = weakref.ref(validator)
        self.folder = cache_dir / WANTED_DIR
        self._quit = threading.Event()
        self._failed: set[str] = set()  # left to their posters, whose errors name them

    def stop(self) -> None:
        self._quit.set()

    def run(self) -> None:
        if not helping():  # its count taken now, for good: not one, so it never helps
            return
        while not self._quit.is_set():
            validator = self._validator()
            if validator is None:
                return
            took = self._take_one(validator)
            del validator
            if not took:
                self._quit.wait(POLL_SECONDS)

    def _take_one(self, validator) -> bool:
        try:
            names = os.listdir(self.folder)
        except FileNotFoundError:
            return False
        for name in names:
            if self._quit.is_set():
                return False
            if name.endswith(WANT_SUFFIX) and name not in self._failed:
                try:
                    with _extracting:
                        if validator.extract_wanted(self.folder / name):
                            return True
                except Exception:  # noqa: BLE001 - the poster extracts it and reports
                    self._failed.add(name)
        return False


_helpers: dict[Path, _Helper] = {}
_helpers_lock = threading.Lock()
_extracting = threading.Lock()
"""Held by a helper while it extracts: a fork waits for it, so that no lock inside torch
is held in the child by a thread that does not exist there."""


def start_helper(validator) -> None:
    """Run this process's helper for ``validator``'s cache, unless one runs already (from a
    thread on one torch thread: :func:`helping`)."""
    cache_dir = validator.cache_dir.resolve()
    with _helpers_lock:
        helper = _helpers.get(cache_dir)
        if helper is None or not helper.is_alive():
            _helpers[cache_dir] = helper = _Helper(validator, cache_dir)
            helper.start()


def _stop_helpers() -> None:
    """At exit: let each helper finish the image it is on (its files written whole)."""
    with _helpers_lock:
        helpers = list(_helpers.values())
    for helper in helpers:
        helper.stop()
    for helper in helpers:
        helper.join(timeout=5)


def _forget_helpers() -> None:
    """In a forked child: the parent's helpers are not there (the claims they held are
    closed there by :mod:`wsl_gym._io`'s fork handler)."""
    global _helpers_lock, _extracting
    _helpers.clear()
    _helpers_lock, _extracting = threading.Lock(), threading.Lock()


atexit.register(_stop_helpers)
os.register_at_fork(before=lambda: _extracting.acquire(),
                    after_in_parent=lambda: _extracting.release(),
                    after_in_child=_forget_helpers)
