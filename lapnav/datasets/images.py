"""Reading the image files of dataset folders: colour images (PNG, JPEG, ...) and PFM (Middlebury disparity).

The one reader of each format (the stereo evaluation, the training datasets and the importers use these).
OpenCV's own PFM reader (5.1) is not used: it divides the values by the file's |scale| (1/255 in Middlebury's
disp0GT.pfm, whose values are already pixels), so a Middlebury disparity would come out 255x too large.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError


def read_rgb(path: str | os.PathLike, size: tuple[int, int] | None = None, size_source: str = "") -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file; with ``size`` = (width, height) it must have that size (as
    ``size_source`` says)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{path}: not a readable image")
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise InputError(f"{path}: size {img.shape[1]}x{img.shape[0]} differs from {size_source} ({size[0]}x{size[1]})")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """A PFM image as float32, top row first: (H, W) for "Pf", (H, W, 3) for "PF". Values as stored (the scale
    line gives only the byte order); Middlebury marks unknown disparity with inf."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            kind = f.readline().strip()
            if kind not in (b"Pf", b"PF"):
                raise InputError(f"{path}: not a PFM file (header {kind[:8]!r})")
            w, h = (int(v) for v in f.readline().split())
            scale = float(f.readline())
            ch = 3 if kind == b"PF" else 1
            data = np.frombuffer(f.read(w * h * ch * 4), dtype="<f4" if scale < 0 else ">f4")
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: cannot read PFM ({e})") from None
    if data.size != w * h * ch:
        raise InputError(f"{path}: truncated PFM ({data.size} of {w * h * ch} values)")
    img = data.reshape(h, w, ch)[::-1].astype(np.float32)  # PFM rows run bottom to top
    return img[..., 0] if ch == 1 else img
