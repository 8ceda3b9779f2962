"""The ``device`` setting: where the feature extractor and the detector's big products run."""

from __future__ import annotations

import torch


def checked_device(device: str | torch.device) -> torch.device:
    """``device`` as a :class:`torch.device`, refused with a clear message when torch cannot
    parse it or this machine cannot run on it (e.g. ``"cuda"`` with a CPU build of torch)."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"device must be a torch device such as 'cpu' or 'cuda' (found "
                         f"{device!r}): {err}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r}: torch.cuda.is_available() is False here (a CPU "
                         f"build of torch, or no GPU); use device='cpu'")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device {device!r}: only 'cpu' and 'cuda' devices are supported")
    return dev
