"""Reading the colour images of dataset folders."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError


def read_rgb(path: Path, size: tuple[int, int], size_source: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file that must be ``size`` = (width, height) (as ``size_source`` says)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{path}: not a readable image")
    if (img.shape[1], img.shape[0]) != tuple(size):
        raise InputError(f"{path}: size {img.shape[1]}x{img.shape[0]} differs from {size_source} "
                         f"({size[0]}x{size[1]})")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
