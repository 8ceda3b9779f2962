"""Ray for the benchmark's ``ray`` engine and the sweeps (the ``[distributed]`` extra).

One place imports it (with the install hint when it is missing) and starts or joins a
cluster, so both say the same thing and leave a Ray they did not start as it was.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType

INSTALL_HINT = "pip install 'wsl-gym[distributed]'"


def import_ray(purpose: str) -> ModuleType:
    """The ``ray`` module; an ImportError (``name="ray"``) naming ``purpose`` and the
    install command when it is missing."""
    try:
        import ray
    except ImportError as error:
        raise ImportError(f"{purpose} needs Ray: {INSTALL_HINT}", name="ray") from error
    return ray


@contextmanager
def ray_session(purpose: str, address: str | None = None) -> Iterator[ModuleType]:
    """Ray, initialised for the ``with`` block unless it already is: ``address`` None
    starts a local Ray (or joins the one ``ray start`` started on this machine, Ray's own
    rule), ``"auto"`` joins this node's cluster, ``"ray://host:10001"`` a remote one.
    Shut down at the end only if this call started it."""
    ray = import_ray(purpose)
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()
