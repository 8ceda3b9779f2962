"""numpy's BLAS on one thread: the package's large products run in torch, whose thread
count (``torch.set_num_threads``) is the one knob.

With both numpy's OpenBLAS and torch's OpenMP on 2 threads, each pool's threads spin after
its calls while the other's run: on this 2-core machine adding one queried frame and
retraining took 105 ms, against 20 ms with OpenBLAS on one thread (and its small per-frame
products run faster alone, 0.14 ms). Called once when ``wsl_gym`` is imported; a user who
wants numpy's BLAS threads back can raise them with ``threadpoolctl`` afterwards.
"""

from __future__ import annotations

from threadpoolctl import ThreadpoolController

__all__ = ["single_threaded_numpy_blas"]


def single_threaded_numpy_blas() -> None:
    """Limit the OpenBLAS that numpy (and scipy) loaded to one thread."""
    ThreadpoolController().select(internal_api="openblas").limit(limits=1)
