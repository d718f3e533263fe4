"""One stereo frame as arrays (what bags, the simulator and importers produce and the pipeline consumes)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class StereoFrame:
    stamp: float  # seconds
    left: np.ndarray  # HxWx3 uint8 RGB (or HxW mono8)
    right: np.ndarray | None
    gt_pose: np.ndarray | None = None  # T_world_cam (left optical frame), 4x4, metres
    gt_depth: np.ndarray | None = None  # HxW float32 metres, NaN unknown, aligned with the rectified left image
    index: int = 0
    # instruments in the view (lapnav.sim with instruments, bags with /ground_truth/instrument_mask); None = none
    # known. Where an instrument is in front, gt_depth is its depth (what the camera sees) and tissue_depth the
    # tissue's behind it (None: the same as gt_depth)
    gt_instrument_mask: np.ndarray | None = None  # HxW bool, True = instrument, rectified left image
    tissue_depth: np.ndarray | None = None  # HxW float32 metres, NaN unknown: the tissue alone
    gt_instrument_mask_right: np.ndarray | None = None  # HxW bool, rectified right image (simulator only)
    # deforming tissue (lapnav.sim with breathing / heartbeat / pushes, bags with per-frame /ground_truth/points):
    # the tissue surface at this stamp, world frame (the simulator: the rest cloud's points in the same order)
    gt_surface: np.ndarray | None = None  # (N, 3) float32 metres


def as_rgb(image: np.ndarray) -> np.ndarray:
    """A frame image as (H, W, 3) RGB: mono8 repeated to three channels, RGB as it is (no copy), the first three
    channels of RGBA."""
    img = np.asarray(image)
    if img.ndim == 2:
        return np.repeat(img[..., None], 3, 2)
    return img if img.shape[2] == 3 else img[..., :3]
