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
