"""A frame as fusion uses it: on the working grid (a camera's frames, or an integer decimation of them), depth
outside [min_depth, max_depth] and pixels of zero confidence invalid, with its per-pixel new surfels (radial weight
x the depth stage's confidence), pyramid, colours and fine detail."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..frames import as_rgb
from ..working_resolution import grid_factor, resize_frame
from .image_quality import fine_detail
from .pyramid import intensity


@dataclass
class Frame:
    """One frame as fusion uses it (``Fusion.prepare_frame``), on the working grid."""

    rgb: np.ndarray  # (H,W,3) uint8
    new: object  # lapnav.fusion.surfel_init.SurfelMaps: the per-pixel new surfels
    levels: list  # the frame's pyramid (lapnav.fusion.pyramid)
    colors: torch.Tensor  # (3,H,W) float
    detail: float  # fine image detail (lapnav.fusion.image_quality), nan when not judged
    valid_fraction: float  # share of pixels with a depth in range
    mask: np.ndarray | None = None  # (H,W) bool: pixels ignored (instruments, overlays), None: none


def mask_on_grid(mask, size: tuple[int, int]) -> np.ndarray | None:
    """A mask of pixels to ignore (bool, or uint8 with 255 / nonzero = ignore) at ``size`` (W, H): as it is, or
    decimated by an integer factor, a grid pixel masked when any of its block is; None when it masks nothing.
    ValueError for a mask of another size."""
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.ndim == 3 and m.shape[2] == 1:
        m = m[..., 0]
    if m.ndim != 2 or not (np.issubdtype(m.dtype, np.integer) or m.dtype == bool):
        raise ValueError(f"mask of shape {m.shape} and type {m.dtype} is not a mono image")
    m = m != 0
    w, h = size
    if m.shape != (h, w):
        k = m.shape[1] // w if w else 0
        if k < 1 or m.shape != (h * k, w * k):
            raise ValueError(f"mask is {m.shape[1]}x{m.shape[0]}, the frame {w}x{h}")
        m = m.reshape(h, k, w, k).any(axis=(1, 3))
    return m if m.any() else None


def read_mask(path) -> np.ndarray:
    """A fixed mask image (png/jpg/...; nonzero = ignore: a console's overlays, a mask of the scope's border) as
    (H,W) bool, at the camera's size (mask_on_grid bins it for decimated frames). InputError when unreadable."""
    import cv2

    from ..errors import InputError

    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise InputError(f"{path}: not a readable mask image")
    return m != 0


class FrameBuilder:
    """Makes ``Frame``s for one camera (working grid ``width`` x ``height``, camera size ``input_size`` (H, W))."""

    def __init__(self, cfg, kernels, pyramid, conf0: torch.Tensor, width: int, height: int, input_size, device):
        self.cfg, self.kernels, self.pyr, self.conf0 = cfg, kernels, pyramid, conf0
        self.width, self.height, self.input_size, self.device = int(width), int(height), input_size, device

    def __call__(self, depth: np.ndarray, image: np.ndarray, confidence=None, mask=None) -> Frame:
        """The whole frame (``on_grid``, ``depth_in_range``, ``build``); ValueError (why) for unusable input."""
        depth, image, conf, mask = self.on_grid(depth, image, confidence, mask)
        d, frac = self.depth_in_range(depth)
        return self.build(d, image, conf, frac, mask)

    def depth_in_range(self, depth: np.ndarray) -> tuple[torch.Tensor, float]:
        """The depth as a tensor, NaN outside [min_depth, max_depth], and the share of pixels left."""
        cfg = self.cfg
        d = torch.as_tensor(np.ascontiguousarray(depth, dtype=np.float32), device=self.device)
        d = torch.where((d >= cfg.min_depth) & (d <= cfg.max_depth), d, torch.full_like(d, float("nan")))
        return d, float(torch.isfinite(d).float().mean())

    def build(self, d: torch.Tensor, image: np.ndarray, conf, frac: float, mask=None) -> Frame:
        """The frame from its in-range depth ``d`` and its image / confidence / mask on the grid (``on_grid``;
        the depth of masked pixels is NaN already)."""
        cfg = self.cfg
        rgb = as_rgb(image)
        new = self.kernels.surfel_maps(
            d, self.pyr.K[0], self.pyr.rays[0], self.conf0, cfg.surfels.max_depth_jump, cfg.surfels.min_normal_z,
            cfg.surfels.normal_radius, cfg.surfels.normal_smoothing,
        )  # fmt: skip
        if conf is not None:
            new.confidence = new.confidence * conf  # radial weight x depth confidence
        gray = intensity(rgb)
        levels = self.pyr.build(d, gray, new.vertex, new.normal, new.valid, mask=mask)
        colors = torch.as_tensor(rgb, device=self.device).permute(2, 0, 1).float().contiguous()
        detail = fine_detail(gray) if cfg.checks.min_detail_ratio > 0 else float("nan")
        return Frame(rgb, new, levels, colors, detail, frac, mask)

    def on_grid(self, depth, image, confidence, mask=None):
        """(depth, image, confidence tensor or None, mask or None) at the working grid's size, the depth NaN on
        masked pixels (``mask``: instruments, overlays: nonzero = ignore, at the frame's size or a multiple);
        ValueError for unusable input."""
        size = (self.height, self.width)
        grid = tuple(np.shape(depth)[:2])
        if (
            grid != size and np.shape(image)[:2] == grid and grid_factor(self.input_size[::-1], grid[::-1]) is not None
        ):  # the camera's frames, or an integer decimation of them (a stage upstream works at a smaller size)
            depth, image = resize_frame(depth, image, (self.width, self.height))
            if confidence is not None and np.shape(confidence)[:2] == grid:
                confidence = resize_frame(np.asarray(confidence, np.float32), None, (self.width, self.height))[0]
        conf = None
        if confidence is not None:
            c = np.asarray(confidence)
            if c.shape != size or not np.issubdtype(c.dtype, np.number):
                raise ValueError(
                    f"confidence of shape {c.shape} does not match the camera's {self.width}x{self.height}"
                )
            c = np.clip(np.nan_to_num(c.astype(np.float32), nan=0.0), 0.0, 1.0)
            if not np.all(c > 0):  # a pixel of zero confidence is no measurement
                depth = (
                    np.where(c > 0, np.asarray(depth, np.float32), np.float32(np.nan))
                    if np.shape(depth) == c.shape
                    else depth
                )
            conf = torch.as_tensor(c, device=self.device)
        depth, image = np.asarray(depth), np.asarray(image)
        if mask is not None:
            mask = mask_on_grid(mask, (self.width, self.height))
            if mask is not None and depth.shape == size:
                depth = np.where(mask, np.float32(np.nan), np.asarray(depth, np.float32))
        if depth.shape != size:
            got = f"{depth.shape[1]}x{depth.shape[0]}" if depth.ndim == 2 else f"of shape {depth.shape}"
            raise ValueError(f"depth is {got}, camera is {self.width}x{self.height}")
        if image.shape[:2] != size or image.dtype != np.uint8 or not (image.ndim == 2 or image.shape[2:] == (3,)):
            raise ValueError(f"image is not a uint8 RGB/mono image of the camera's size ({self.width}x{self.height})")
        return depth, image, conf, mask
