"""Depth stage configuration (params/depth.yaml, node ``depth_node``)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class DepthConfig:
    backend: str = "sgbm"            # "sgbm" | "hsm"
    device: str = "cpu"              # torch device for learned backends ("cpu", "cuda", "cuda:0")
    min_depth: float = 0.02          # m: nearest depth searched (sets the largest disparity, f*B/min_depth)
    max_depth: float = 0.20          # m: farthest depth searched (sets the smallest disparity)
    working_width: int = 640         # px: pairs >= 2x this wide are matched decimated by k = width // this
                                     # (1280 -> 640), the result upsampled back (nearest); 0 = never
    # --- published confidence and depth (lapnav.stereo.confidence) ---
    min_confidence: float = 0.6      # depth (and disparity) is left out (NaN) where the confidence is below this
                                     # (0 = publish every answer); 0.6 leaves out every filled pixel, the inner
                                     # depth-edge band and most of the left band (measured: bench_depth --flights, README)
    edge_jump: float = 2.0           # px: neighbouring disparities differing by more than this mark a depth edge
    edge_band: float = 8.0           # px: confidence scaled by min(1, distance to a depth edge / this) (0 = off)
    dark_level: float = 8.0          # grey levels: pixels whose 7x7 mean is below this (unlit, black) get confidence 0
    bright_level: float = 250.0      # grey levels: pixels whose 7x7 mean is above this (saturated, specular) get
                                     # confidence 0 (dark_level 0 and bright_level 255 turn the check off)
    min_zncc: float = 0.3            # answers whose 5x5 ZNCC (at half resolution) between the left window and the right
                                     # window at the answered disparity is below this get confidence 0 (-1 = off)
    # --- tracked disparity search window (lapnav.stereo.search_window) ---
    search_track: bool = True        # search each frame over the disparities the last frames saw (+ margin) instead
                                     # of the whole range of [min_depth, max_depth]; answers at a narrowed bound are
                                     # left out, and too many of them make the next frame search the whole range
    search_margin: float = 8.0       # px: the window extends this far beyond the last frame's confident answers
    search_refresh: int = 30         # frames: every this-th frame searches the whole range (0 = only when needed)
    search_edge_share: float = 0.005  # share of the answers at a narrowed bound or below min_zncc above which the
                                      # next frame searches the whole range
    # --- sgbm ---
    sgbm_block_size: int = 5
    sgbm_p1: int = 600               # per-channel-independent smoothness penalties (OpenCV P1, P2)
    sgbm_p2: int = 2400
    sgbm_uniqueness: int = 5
    sgbm_speckle_window: int = 100
    sgbm_speckle_range: int = 2
    sgbm_lr_max_diff: int = 1        # left-right consistency check, px (-1 disables)
    sgbm_fill_holes: bool = True     # edge-aware hole filling after the checks
    sgbm_mode: str = "3way"          # OpenCV SGBM mode: "sgbm" (5 paths), "3way" (fast 8-direction), "hh" (8 paths, slow)
    sgbm_color: bool = True          # match on the three colour channels (False: on grey)
    sgbm_pad_left: bool = True       # pad the images on the left by the largest disparity so the left band of
                                     # width d_max (which OpenCV leaves empty) is matched too
    sgbm_max_width: int = 0          # px: wider images are matched at this width and the disparity upsampled (0 = never)
    sgbm_smooth_range: float = 2.0   # px: range sigma of an edge-preserving (bilateral, 5x5) smoothing of the final
                                     # disparity, which evens out SGBM's sub-pixel staircase (0 = off)
    sgbm_compiled: bool = True       # post-processing (answer checks, confidence, row fill) as compiled (numba)
                                     # loops; False = the NumPy/OpenCV reference, same results to float rounding
    sgbm_debias: bool = True         # remove SGBM's sub-pixel "pixel locking" bias, calibrated on each frame by a
                                     # sampled Lucas-Kanade pass (lapnav.stereo.subpixel)
    debias_step: int = 5             # px: the Lucas-Kanade samples lie on every this-th row and column
    debias_window: int = 7           # px: odd side of their matching window
    fill_max_jump: float = 1.0       # px: a hole between two sides that differ by more than this is a depth edge
                                     # and takes the farther (smaller-disparity) side; otherwise it is interpolated
    fill_max_hole: int = 0           # px: holes whose nearest answer is farther than this stay NaN (0 = fill all)
    fill_confidence: float = 0.5     # confidence of a filled pixel next to an answered one (decays with distance)
    fill_confidence_scale: float = 8.0   # px: distance over which a filled pixel's confidence falls by 1/e
    # --- hsm ---
    hsm_weights: str = ""            # checkpoint path; "" = the model shipped in lapnav/weights/
    hsm_width: float = 0.5           # width of a network built without weights; a checkpoint carries its own
                                     # architecture (shipped: 0.5; train --width 1.0 for the full HSM on a GPU)
    hsm_max_disparity: int = 0       # 0 = derived from the camera and min_depth
    hsm_input_scale: float = 1.0     # images resized by this before the network (disparity rescaled back)

    def __post_init__(self):
        if self.debias_step < 1 or self.debias_window < 3 or self.debias_window % 2 == 0:
            raise ValueError("need debias_step >= 1 and an odd debias_window >= 3")
        if not 0 <= self.min_confidence <= 1:
            raise ValueError(f"min_confidence must lie in [0, 1], got {self.min_confidence}")
        if self.edge_jump <= 0 or self.edge_band < 0:
            raise ValueError(f"need edge_jump > 0 and edge_band >= 0, got {self.edge_jump}, {self.edge_band}")
        if not 0 <= self.dark_level <= self.bright_level <= 255:
            raise ValueError(f"need 0 <= dark_level <= bright_level <= 255, got {self.dark_level}, {self.bright_level}")
        if not -1 <= self.min_zncc <= 1:
            raise ValueError(f"min_zncc must lie in [-1, 1], got {self.min_zncc}")
        if self.search_margin < 0 or self.search_refresh < 0 or not 0 <= self.search_edge_share <= 1:
            raise ValueError("need search_margin >= 0, search_refresh >= 0 and search_edge_share in [0, 1]")
        if not 0 < self.min_depth < self.max_depth:
            raise ValueError(f"need 0 < min_depth < max_depth, got {self.min_depth}, {self.max_depth}")
        if self.working_width < 0:
            raise ValueError(f"working_width must be >= 0 px (0 = never decimate), got {self.working_width}")
        if self.sgbm_mode not in SGBM_MODES:
            raise ValueError(f"sgbm_mode must be one of {', '.join(SGBM_MODES)}, got {self.sgbm_mode!r}")
        if self.sgbm_block_size < 1 or self.sgbm_block_size % 2 == 0:
            raise ValueError(f"sgbm_block_size must be odd and >= 1, got {self.sgbm_block_size}")
        if not 0 <= self.sgbm_p1 < self.sgbm_p2:
            raise ValueError(f"need 0 <= sgbm_p1 < sgbm_p2, got {self.sgbm_p1}, {self.sgbm_p2}")


SGBM_MODES = ("sgbm", "3way", "hh", "hh4")
