"""Which torch device a command runs on: the one place that turns ``--device`` into a device."""

from __future__ import annotations

import torch

from ..data_schemas.errors import InputError


def resolve_device(device: str = "auto") -> torch.device:
    """``"auto"`` -> CUDA when torch sees a GPU, else the CPU; ``"cpu"``, ``"cuda"``, ``"cuda:1"`` as given.

    Raises :class:`InputError` (naming ``--device``) when CUDA is asked for and torch sees no GPU.
    """
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device", f"{device!r} was asked for but torch sees no CUDA GPU")
    try:
        return torch.device(device)
    except RuntimeError as exc:
        raise InputError("--device", f"{device!r} is not a torch device (use auto, cpu or cuda)") from exc
