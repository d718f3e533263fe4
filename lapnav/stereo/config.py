"""Depth stage configuration (params/depth.yaml, node ``depth_node``).

Each field is declared once with its default, unit and documentation (lapnav.params.param); params/depth.yaml
is generated from it (``python -m lapnav_ros.params_doc``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ..params import group, grouped, param, validate

# OpenCV StereoSGBM modes accepted by sgbm_mode (lapnav.stereo.sgbm maps them to cv2.STEREO_SGBM_MODE_*)
SGBM_MODES = {
    "sgbm": "5 paths, one pass",
    "3way": "fast, 8 directions",
    "hh": "full two-pass, 8 paths, slow",
    "hh4": "full two-pass, 4 paths",
}


@dataclass
class ConfidenceConfig:
    """Confidence of the depth (lapnav.stereo.confidence)."""

    min_confidence: float = param(
        0.6,
        "depth and disparity are NaN where the published confidence "
        "(lapnav.stereo.confidence) is below this; 0 = keep every answer (what each level drops: "
        "docs/figures.md, bench_depth --flights)",
    )
    edge_jump: float = param(2.0, "neighbouring disparities differing by more than this mark a depth edge", unit="px")
    edge_band: float = param(8.0, "confidence scaled by min(1, distance to a depth edge / this), 0 = off", unit="px")
    dark_level: float = param(
        8.0,
        "confidence 0 where the 7x7 mean grey is below this (unlit, black: the matcher answers there "
        "confidently and wrongly)",
        unit="grey levels",
    )
    bright_level: float = param(
        250.0,
        "confidence 0 where the 7x7 mean grey is above this (saturated, specular); dark_level 0 and "
        "bright_level 255 turn the check off",
        unit="grey levels",
    )
    min_zncc: float = param(
        0.3,
        "answers whose 5x5 ZNCC at half resolution (left window against the right window at the answered "
        "disparity) is below this get confidence 0; -1 = off",
        range=(-1.0, 1.0),
    )

    def __post_init__(self):
        validate(self)


@dataclass
class SearchConfig:
    """Tracked disparity search window."""

    search_track: bool = param(
        True,
        "search each frame over the disparities the last frames saw (+ search_margin) instead of the whole "
        "[min_depth, max_depth] range; answers at a narrowed bound are left out (lapnav.stereo.search_window)",
    )
    search_margin: float = param(
        8.0, "the window extends this far beyond the last frame's confident answers", unit="px"
    )
    search_refresh: int = param(30, "every this-th frame searches the whole range; 0 = only when needed", unit="frames")
    search_edge_share: float = param(
        0.005,
        "share of the answers left out at a narrowed bound or by the photo-consistency check above which the "
        "frame is matched again over the whole range",
        range=(0.0, 1.0),
    )

    def __post_init__(self):
        validate(self)


@dataclass
class SgbmConfig:
    """Sgbm backend."""

    sgbm_block_size: int = param(5, "odd matching block size", unit="px")
    sgbm_p1: int = param(600, "OpenCV P1, penalty of a 1 px disparity step; 8*channels*block^2")
    sgbm_p2: int = param(2400, "OpenCV P2, penalty of larger steps; 32*channels*block^2")
    sgbm_uniqueness: int = param(5, "margin by which the best cost must beat the second best", unit="%")
    sgbm_speckle_window: int = param(100, "connected blobs smaller than this are removed as speckles", unit="px")
    sgbm_speckle_range: int = param(2, "disparity variation allowed inside one blob", unit="px")
    sgbm_lr_max_diff: int = param(1, "left-right consistency tolerance, -1 disables the check", unit="px")
    sgbm_fill_holes: bool = param(True, "fill holes edge-aware after the checks")
    sgbm_mode: Literal["sgbm", "3way", "hh", "hh4"] = param(
        "3way", "OpenCV SGBM mode: " + " | ".join(f"{k} ({v})" for k, v in SGBM_MODES.items())
    )
    sgbm_color: bool = param(True, "match on the three colour channels; false = on grey")
    sgbm_pad_left: bool = param(
        True,
        "pad left by the largest disparity so the left band of width d_max (which OpenCV leaves empty) gets matched",
    )
    sgbm_max_width: int = param(
        0, "wider images are matched downscaled to this width and the disparity upsampled (0 = never)", unit="px"
    )
    sgbm_smooth_range: float = param(
        2.0,
        "range sigma of the edge-preserving (bilateral, 5x5) smoothing of the "
        "final disparity, which evens out SGBM's sub-pixel staircase, 0 = off",
        unit="px",
    )
    sgbm_compiled: bool = param(
        True,
        "answer checks, confidence and row fill as compiled (numba) loops; false = "
        "the NumPy/OpenCV reference, same results to float rounding",
    )
    sgbm_debias: bool = param(
        True,
        'remove SGBM\'s sub-pixel "pixel locking" bias, calibrated per frame by a '
        "sampled Lucas-Kanade pass (lapnav.stereo.subpixel)",
    )
    debias_step: int = param(5, "Lucas-Kanade samples on every this-th row and column", unit="px")
    debias_window: int = param(7, "odd side of their matching window", unit="px")
    debias_refresh: int = param(
        1,
        "calibrate the bias curve on every this-th frame of a stream and correct the frames in between with the "
        "last one (1 = every frame)",
        unit="frames",
    )
    debias_field: float = param(
        1.0,
        "also subtract the error the Lucas-Kanade samples still see after the curve, smoothed over this many "
        "sample steps (lapnav.stereo.subpixel.residual_field: SGBM's low-frequency error on curved tissue, which "
        "fusion cannot average away); 0 = the curve only",
    )
    fill_max_jump: float = param(
        1.0,
        "a hole between two sides that differ by more than this is a depth edge and "
        "takes the farther (smaller-disparity) side; otherwise it is interpolated",
        unit="px",
    )
    fill_max_hole: int = param(0, "pixels farther than this from an answer stay NaN, 0 = fill all", unit="px")
    fill_confidence: float = param(
        0.5, "confidence of a filled pixel next to an answered one, in [0, 1] (decays with distance)"
    )
    fill_confidence_scale: float = param(8.0, "distance over which a filled pixel's confidence falls by 1/e", unit="px")

    def __post_init__(self):
        validate(self)


@dataclass
class RefineConfig:
    """Sgbm_refine backend."""

    refine_weights: str = param(
        "",
        'sgbm_refine weights; "" = the model shipped in lapnav/weights/ (trained on procedural scenes only; '
        "fine-tune on your own frames with lapnav train-depth --model sgbm_refine --mode unsupervised)",
    )

    def __post_init__(self):
        validate(self)


@dataclass
class HsmConfig:
    """Hsm backend."""

    hsm_weights: str = param("", 'checkpoint path; "" = the model shipped in lapnav/weights/')
    hsm_width: float = param(
        0.5,
        "width multiplier of a network built without weights; a loaded checkpoint keeps "
        "its own architecture (shipped model: 0.5; full HSM = 1.0, GPU)",
    )
    hsm_max_disparity: int = param(0, "largest disparity of the cost volume, 0 = from camera and min_depth", unit="px")
    hsm_input_scale: float = param(1.0, "images resized by this before the network, disparity rescaled back")

    def __post_init__(self):
        validate(self)


@dataclass
class DisConfig:
    """Dis backend (lapnav.stereo.dis)."""

    dis_prior: Literal["sgbm", "none"] = param(
        "sgbm",
        "sgbm | none; sgbm: the flow is checked against (and falls back to) the sgbm matcher run on the pair "
        "downscaled by dis_prior_scale, whose holes and depth edges it keeps; none: the flow alone, with its own "
        "confidence (dis_max_vertical, dis_max_range; use search_track: false with it)",
    )
    dis_prior_scale: int = param(2, "the prior is matched on the pair downscaled by this", range=(1, 8))
    dis_agree_tol: float = param(
        1.0,
        "the flow's disparity is kept where it lies within this of the prior's, the prior's answer elsewhere; 0 = "
        "no flow (the prior alone, refined: coarse-to-fine SGBM)",
        unit="px",
        range=(0.0, 64.0),
    )
    dis_edge_band: float = param(
        8.0,
        "confidence scaled by min(1, distance to a depth edge of the prior / this) (edge: neighbours differing "
        "by more than edge_jump), 0 = off",
        unit="px",
        range=(0.0, 64.0),
    )
    dis_preset: Literal["ultrafast", "fast", "medium"] = param(
        "fast", "ultrafast | fast | medium: the OpenCV DIS preset the dis_* flow settings below override"
    )
    dis_finest_scale: int = param(
        1, "finest pyramid level of the flow (0 = full resolution, 1 = half, ...)", range=(0, 6)
    )
    dis_patch_size: int = param(8, "side of the flow's matching patches", unit="px", range=(4, 64))
    dis_patch_stride: int = param(4, "distance between neighbouring patches", unit="px", range=(1, 64))
    dis_gd_iterations: int = param(8, "gradient-descent iterations per patch and level", range=(1, 256))
    dis_vr_iterations: int = param(
        0, "variational refinement iterations per level of the flow (0 = none)", range=(0, 100)
    )
    dis_refine_iterations: int = param(
        1, "dense 1-D Lucas-Kanade steps at full resolution after the flow (0 = none)", range=(0, 10)
    )
    dis_refine_window: int = param(7, "odd side of their box windows", unit="px", range=(3, 63))
    dis_refine_sigma: float = param(
        2.0, "Gaussian smoothing of their window sums, 0 = the boxes alone", unit="px", range=(0.0, 20.0)
    )
    dis_max_vertical: float = param(
        0.5,
        "dis_prior none: confidence 0.6 at this vertical flow (a rectified pair has none), 0 = no such factor",
        unit="px",
        range=(0.0, 16.0),
    )
    dis_max_range: float = param(
        3.0,
        "dis_prior none: confidence 0.6 at this disparity range over 7x7 px (a smoothed-over depth edge), "
        "0 = no such factor",
        unit="px",
        range=(0.0, 64.0),
    )

    def __post_init__(self):
        validate(self)  # ranges and the Literal choices
        if self.dis_refine_window % 2 == 0:
            raise ValueError(f"dis_refine_window must be odd, got {self.dis_refine_window}")


@dataclass
class TemporalConfig:
    """Temporal backend (lapnav.stereo.temporal)."""

    temporal_refresh: int = param(
        10,
        "every this-th frame of a stream is searched in full (the sgbm backend); 0 = only when needed",
        unit="frames",
        range=(0, 10000),
    )
    temporal_iterations: int = param(
        1,
        "Lucas-Kanade steps from the previous frame's disparity (each moves an answer at most 1 px)",
        range=(1, 10),
    )
    temporal_window: int = param(7, "odd side of their box windows", unit="px", range=(3, 63))
    temporal_sigma: float = param(
        2.0, "Gaussian smoothing of their window sums, 0 = the boxes alone", unit="px", range=(0.0, 20.0)
    )
    temporal_velocity: bool = param(
        True,
        "extrapolate the prior by the change between the last two frames' disparities (averaged over 15 px, "
        "at most temporal_band); false = the last frame's disparity as it was",
    )
    temporal_check_scale: int = param(
        2,
        "every frame is also matched by the sgbm matcher on the pair downscaled by this (a coarse full search: "
        "new surfaces, moved depth edges); where the prior differs from it by more than temporal_agree_tol the "
        "fit starts from the coarse answer; 0 or 1 = no coarse search",
        range=(0, 8),
    )
    temporal_agree_tol: float = param(
        0.75, "the prior is kept where it lies within this of the coarse search's answer", unit="px", range=(0.0, 64.0)
    )
    temporal_pick: bool = param(
        True,
        "where prior and coarse answer disagree, start from the one whose 5x5 grey SAD is smaller (the coarse "
        "search fattens depth edges by its block at half size); false = always the coarse answer",
    )
    temporal_coarse_holes: bool = param(
        False,
        "the coarse search's holes (its left-right, uniqueness and speckle checks failed there) are holes of the "
        "answer too, as the full search's are",
    )
    temporal_fail_coarse: bool = param(
        False, "a failed answer takes the coarse search's answer where it has one (instead of a hole)"
    )
    temporal_huber: float = param(
        1.0,
        "the fit weighs a pixel whose residual is further than this from its window's mean by this / its "
        "distance (Huber: a specular highlight, seen at different places by the two views, pulls less); 0 = "
        "plain least squares",
        unit="grey levels",
        range=(0.0, 255.0),
    )
    temporal_band: float = param(
        2.0, "an answer that moved further than this from its prior failed (a hole)", unit="px", range=(0.0, 64.0)
    )
    temporal_occlusion_tol: float = param(
        0.0,
        "an answer fails as occluded when its right-image column lies more than this beyond the match of a "
        "pixel to its right",
        unit="px",
        range=(-64.0, 64.0),
    )
    temporal_min_texture: float = param(
        0.25,
        "an answer whose fitting window has a smaller mean squared horizontal gradient is a hole (textureless: "
        "the fit cannot move it, so it would carry the prior over unchecked)",
        unit="grey levels^2",
        range=(0.0, 1000.0),
    )
    temporal_max_fail: float = param(
        0.05, "a frame where a larger share of the answers failed is searched in full instead", range=(0.0, 1.0)
    )

    def __post_init__(self):
        validate(self)
        if self.temporal_window % 2 == 0:
            raise ValueError(f"temporal_window must be odd, got {self.temporal_window}")


@grouped
@dataclass
class DepthConfig:
    backend: str = param(
        "sgbm",
        "disparity backend: sgbm (OpenCV, CPU) | dis (DIS optical flow checked against a half-size sgbm, "
        "lapnav.stereo.dis: less CPU) | temporal (the last frame's depth refined, checked against a half-size "
        "sgbm, a full sgbm search every temporal_refresh frames, lapnav.stereo.temporal: about half the CPU on "
        "a stream) | sgbm_refine (tuned sgbm + a small learned refinement, "
        "lapnav.stereo.refine) | hsm (learned network)",
    )
    device: str = param("cpu", "torch device of learned backends: cpu, cuda, cuda:0")
    min_depth: float = param(
        0.02, "nearest depth searched, sets the largest disparity f*B/min_depth", unit="m", live=True
    )
    max_depth: float = param(
        0.20, "farthest depth searched, sets the smallest disparity f*B/max_depth", unit="m", live=True
    )
    working_width: int = param(
        640,
        "pairs >= 2x this wide are matched decimated by k = width // this (1280 -> "
        "640), the result upsampled back (nearest), 0 = never",
        unit="px",
    )
    confidence: ConfidenceConfig = group(ConfidenceConfig, "confidence of the depth (lapnav.stereo.confidence)")
    search: SearchConfig = group(SearchConfig, "tracked disparity search window")
    sgbm: SgbmConfig = group(SgbmConfig, "sgbm backend")
    refine: RefineConfig = group(RefineConfig, "sgbm_refine backend")
    hsm: HsmConfig = group(HsmConfig, "hsm backend")
    dis: DisConfig = group(DisConfig, "dis backend")
    temporal: TemporalConfig = group(TemporalConfig, "temporal backend")

    def __post_init__(self):
        validate(self)  # every numeric parameter in its range (lapnav.params)
        if self.debias_step < 1 or self.debias_window < 3 or self.debias_window % 2 == 0:
            raise ValueError("need debias_step >= 1 and an odd debias_window >= 3")
        if self.debias_field < 0:
            raise ValueError(f"debias_field must be >= 0 sample steps (0 = off), got {self.debias_field}")
        if self.debias_refresh < 1:
            raise ValueError(f"debias_refresh must be >= 1 (1 = every frame), got {self.debias_refresh}")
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
        if self.sgbm_block_size < 1 or self.sgbm_block_size % 2 == 0:
            raise ValueError(f"sgbm_block_size must be odd and >= 1, got {self.sgbm_block_size}")
        if not 0 <= self.sgbm_p1 < self.sgbm_p2:
            raise ValueError(f"need 0 <= sgbm_p1 < sgbm_p2, got {self.sgbm_p1}, {self.sgbm_p2}")
