"""Depth stage configuration (params/depth.yaml, node ``depth_node``)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class DepthConfig:
    backend: str = "sgbm"            # "sgbm" | "hsm"
    device: str = "cpu"              # torch device for learned backends ("cpu", "cuda", "cuda:0")
    min_depth: float = 0.02          # m: nearest depth searched (sets the largest disparity, f*B/min_depth)
    max_depth: float = 0.20          # m: farthest depth searched (sets the smallest disparity)
    # --- sgbm ---
    sgbm_block_size: int = 5
    sgbm_p1: int = 600               # per-channel-independent smoothness penalties (OpenCV P1, P2)
    sgbm_p2: int = 2400
    sgbm_uniqueness: int = 5
    sgbm_speckle_window: int = 100
    sgbm_speckle_range: int = 2
    sgbm_lr_max_diff: int = 1        # left-right consistency check, px (-1 disables)
    sgbm_fill_holes: bool = True     # edge-aware hole filling after the checks
    # --- hsm ---
    hsm_weights: str = ""            # checkpoint path; "" = the model shipped in lapnav/weights/
    hsm_width: float = 0.5           # channel width multiplier (1.0 = full HSM, GPU)
    hsm_max_disparity: int = 0       # 0 = derived from the camera and min_depth
    hsm_input_scale: float = 1.0     # images resized by this before the network (disparity rescaled back)
