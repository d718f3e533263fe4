"""The torch device a ``device`` parameter names (cpu, cuda, cuda:0), checked once when a learned stage loads."""

from __future__ import annotations

import torch

from .errors import InputError


def torch_device(device: str) -> torch.device:
    """``torch.device(device)``; InputError for a name torch does not know, or for CUDA where it is absent."""
    try:
        dev = torch.device(device)
    except RuntimeError as e:
        raise InputError(f"bad torch device {device!r} ({e})") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {device!r} requested but CUDA is not available")
    return dev
