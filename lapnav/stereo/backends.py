"""Disparity backends: the interface every matcher implements and the registry that picks one by name.

``sgbm`` (lapnav.stereo.sgbm) is always there; ``hsm``, ``sgbm_refine`` and ``dis`` register themselves when
lapnav.stereo.hsm / lapnav.stereo.refine / lapnav.stereo.dis are imported, which ``get_backend`` does on first
use (so torch is only loaded when it is asked for).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Protocol

import numpy as np

from ..errors import InputError
from .config import DepthConfig


class DisparityBackend(Protocol):
    """A stereo matcher on rectified images (RGB uint8 HxWx3 or mono8 HxW, equal sizes)."""

    def __init__(self, cfg: DepthConfig): ...

    def disparity(
        self, left_rect: np.ndarray, right_rect: np.ndarray, d_min: float, d_max: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """(disparity (H, W) float32 px, NaN = no answer; confidence (H, W) float32 in [0, 1]) for a search
        over [d_min, d_max] px (x_left - x_right)."""
        ...


Factory = Callable[[DepthConfig], DisparityBackend]
_REGISTRY: dict[str, Factory] = {}
# backends that register themselves when their module is imported
_LAZY = {
    "hsm": "lapnav.stereo.hsm",
    "sgbm_refine": "lapnav.stereo.refine",
    "dis": "lapnav.stereo.dis",
    "temporal": "lapnav.stereo.temporal",
}


def register_backend(name: str, factory: Factory) -> None:
    """Make ``factory(cfg) -> backend`` available as ``cfg.backend == name`` (a later call replaces it)."""
    _REGISTRY[name] = factory


def available_backends() -> list[str]:
    return sorted(set(_REGISTRY) | set(_LAZY))


def get_backend(cfg: DepthConfig) -> DisparityBackend:
    """A new backend instance for ``cfg.backend``; InputError for an unknown name or one that cannot load."""
    name = cfg.backend
    if name not in _REGISTRY and name in _LAZY:
        try:
            importlib.import_module(_LAZY[name])
        except Exception as e:  # noqa: BLE001 - any import failure (missing torch, weights, bug) is reported
            raise InputError(
                f"depth backend {name!r} is not available: importing {_LAZY[name]} failed ({type(e).__name__}: {e})"
            ) from None
        if name not in _REGISTRY:
            raise InputError(f"depth backend {name!r} is not available: {_LAZY[name]} did not register it")
    factory = _REGISTRY.get(name)
    if factory is None:
        raise InputError(f"unknown depth backend {name!r} (available: {', '.join(available_backends())})")
    return factory(cfg)


def _sgbm(cfg: DepthConfig):
    from .sgbm import SgbmBackend

    return SgbmBackend(cfg)


register_backend("sgbm", _sgbm)
