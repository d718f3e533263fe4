"""The in-process pipeline: the same core objects the nodes wrap (Rectifier -> DepthEstimator -> Fusion, then
Localizer on held-back frames), run frame by frame on arrays.

``lapnav run-bag`` feeds it from a bag; the live graph runs the same objects inside rectify_node, depth_node,
fusion_node and localization_node, so a number measured here is the number the graph produces.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .camera import StereoCamera
from .errors import InputError
from .frames import StereoFrame, as_rgb
from .params import param, validate
from .stereo.config import DepthConfig


@dataclass
class PipelineConfig:
    """params/pipeline.yaml, section ``lapnav_pipeline`` (used by ``lapnav run-bag``)."""

    map_fraction: float = param(
        0.7, "fraction of frames that build the map; the rest (spread evenly) are localization queries"
    )
    depth_source: Literal["stereo", "ground_truth"] = param(
        "stereo", '"stereo" = the depth stage; "ground_truth" = the bag\'s /ground_truth/depth'
    )
    instrument_mask: Literal["none", "ground_truth", "computed"] = param(
        "none",
        'pixels fusion, tracking and /localize ignore: "none"; "ground_truth" = the bag\'s '
        '/ground_truth/instrument_mask (the exact mask: the best a mask can do); "computed" = '
        "lapnav.instruments.InstrumentMasker on each rectified left image and its depth; the depth published "
        "there is NaN",
    )
    static_mask: str = param(
        "",
        "a fixed mask image (nonzero = ignore, the camera's size: console overlays, the scope's border) ignored "
        'like an instrument in every frame, with instrument_mask; "" = none',
    )
    detect_overlays: bool = param(
        False,
        "find a console's or recorder's on-screen overlays (text, boxes, bars drawn at the same pixels of both "
        "views: zero disparity, hard edges; lapnav.instruments.overlay) in every pair and ignore them like an "
        "instrument; --live passes it to depth_node",
    )
    max_frames: int = param(0, "use only the first N frames (0 = all)")
    rerun: bool = param(True, "write run.rrd (rerun recording of images, depth, camera path, map)")
    live_frame_timeout: float = param(
        20.0, "--live waits this long for a frame's depth (pose) before re-sending / moving on", unit="s"
    )

    def __post_init__(self):
        validate(self)  # every numeric parameter in its range (lapnav.params)
        if not 0.0 < self.map_fraction <= 1.0:
            raise InputError(f"map_fraction must be in (0, 1], got {self.map_fraction}")


def query_mask(n: int, map_fraction: float) -> np.ndarray:
    """Boolean (n,): True for held-back query frames, spread evenly through the sequence (the paper samples 70%
    of the images for the map and localizes the rest). The first frame always builds the map."""
    q = 1.0 - map_fraction
    i = np.arange(n)
    mask = np.floor((i + 1) * q + 1e-9) > np.floor(i * q + 1e-9)
    mask[0] = False
    return mask


@dataclass
class FrameOutput:
    index: int
    stamp: float
    left_rect: np.ndarray
    depth: np.ndarray | None  # metres, NaN invalid
    track: object | None  # lapnav.fusion.TrackResult
    ms: dict = field(default_factory=dict)  # rectify, depth, fusion
    confidence: np.ndarray | None = None  # the depth stage's [0, 1] confidence (None: ground-truth depth)
    mask: np.ndarray | None = None  # the pixels ignored (instruments, the static mask), None: none


class MappingPipeline:
    """Rectify -> depth -> fusion for one camera."""

    def __init__(
        self,
        camera: StereoCamera,
        depth_cfg: DepthConfig,
        fusion_cfg,
        depth_source: str = "stereo",
        rectify_cfg=None,
        instrument_mask: str = "none",
        static_mask: str = "",
        detect_overlays: bool = False,
    ):
        from .fusion import Fusion
        from .fusion.frame import read_mask
        from .stereo.depth import DepthEstimator
        from .stereo.rectify import Rectifier

        self.camera = camera
        self.rect_camera = camera.rectified_view()
        self.rectifier = Rectifier(rectify_cfg)
        self.depth_source = depth_source
        self.instrument_mask = instrument_mask
        self.masker = None
        if instrument_mask == "computed":
            from .instruments import InstrumentMasker

            self.masker = InstrumentMasker()
        self.static_mask = read_mask(static_mask) if static_mask else None
        self.overlays, self._overlay = None, None  # the detector, the latest frame's overlays
        if detect_overlays:
            from .instruments import OverlayDetector

            self.overlays = OverlayDetector()
        self.estimator = DepthEstimator(depth_cfg) if depth_source == "stereo" else None
        self.fusion = Fusion(fusion_cfg, self.rect_camera)

    def process(self, frame: StereoFrame) -> FrameOutput:
        ms = {}
        t0 = time.perf_counter()
        if frame.right is None and self.depth_source == "stereo":
            raise InputError(f"frame {frame.index}: no right image for stereo depth")
        right = frame.right if frame.right is not None else frame.left
        left_r, right_r, _ = self.rectifier.rectify(frame.left, right, self.camera)
        t1 = time.perf_counter()
        ms["rectify"] = (t1 - t0) * 1e3
        confidence = None
        if self.depth_source == "stereo":
            res = self.estimator.compute(left_r, right_r, self.rect_camera)
            depth, confidence = res.depth, res.confidence
        else:
            if frame.gt_depth is None:
                raise InputError(f"frame {frame.index}: depth_source=ground_truth but the frame has no GT depth")
            depth = frame.gt_depth.astype(np.float32)
        t2 = time.perf_counter()
        ms["depth"] = (t2 - t1) * 1e3
        rgb = as_rgb(left_r)
        computed = None
        if self.masker is not None:
            t3 = time.perf_counter()
            computed = self.masker.compute(rgb, depth, self.rect_camera, kind="depth").mask
            if self.depth_source == "stereo":  # no depth where the right view sees the tissue behind an instrument
                band = self.masker.occluded(as_rgb(right_r), res.disparity, computed)
                if band is not None:
                    depth = np.where(band, np.float32(np.nan), depth)
                    confidence = np.where(band, np.float32(0), confidence)
            ms["instrument_mask"] = (time.perf_counter() - t3) * 1e3
        mask = frame_mask(frame, self.instrument_mask, self.static_mask, computed)
        if self.overlays is not None:
            t3 = time.perf_counter()
            ov = self._overlay = self.overlays.update(left_r, right_r)
            mask = (ov if mask is None else mask | ov) if ov.any() else mask
            ms["overlay_mask"] = (time.perf_counter() - t3) * 1e3
        if mask is not None and mask.shape == depth.shape:
            depth = np.where(mask, np.float32(np.nan), depth)  # no depth is published on an instrument
        track = self.fusion.process(depth, rgb, frame.stamp, confidence=confidence, mask=mask)
        ms["fusion"] = (time.perf_counter() - t2) * 1e3
        ms["frame_total"] = (time.perf_counter() - t0) * 1e3
        return FrameOutput(frame.index, frame.stamp, left_r, depth, track, ms, confidence, mask)

    def mask_of(self, frame: StereoFrame, computed: np.ndarray | None = None) -> np.ndarray | None:
        """The frame's pixels to ignore (``instrument_mask``: the bag's or ``computed``; with ``static_mask``) at
        its size, None when none. A held-back query without its computed mask gets it computed from its image,
        and the overlays the mapping frames found (``detect_overlays``: they stay where they are)."""
        if self.masker is not None and computed is None:
            rgb = as_rgb(frame.left)
            computed = self.masker.compute(rgb).mask
        mask = frame_mask(frame, self.instrument_mask, self.static_mask, computed)
        ov = self._overlay
        if ov is not None and ov.any() and ov.shape == frame.left.shape[:2]:
            mask = ov if mask is None else mask | ov
        return mask


def frame_mask(frame: StereoFrame, instrument_mask: str, static: np.ndarray | None, computed=None) -> np.ndarray | None:
    """The pixels a frame's processing ignores: the bag's instrument mask (``instrument_mask`` "ground_truth") or
    the ``computed`` one ("computed"), and the fixed ``static`` mask (lapnav.fusion.frame.read_mask, binned to the
    frame's size); None when none."""
    mask = None
    if instrument_mask == "computed":
        mask = None if computed is None else np.asarray(computed, bool)
    elif instrument_mask != "none":
        if frame.gt_instrument_mask is None:
            raise InputError(
                f"frame {frame.index}: instrument_mask=ground_truth but the bag has no /ground_truth/instrument_mask"
            )
        mask = np.asarray(frame.gt_instrument_mask, bool)
    if static is not None:
        from .fusion.frame import mask_on_grid

        h, w = frame.left.shape[:2]
        try:
            s = mask_on_grid(static, (w, h))
        except ValueError as e:
            raise InputError(f"static_mask: {e}") from None
        if s is not None:
            mask = s if mask is None else mask | s
    return mask


def segment_maps(fusion, camera=None) -> dict:
    """{k: MapData} of the unmerged map segments other than 0 of ``fusion`` (lapnav.fusion.segments), each in its
    own frame ``map_<k>`` (``camera``: the input camera the maps record, as ``Fusion.to_map_data``)."""
    return {k: fusion.segment_map_data(k, camera) for k in fusion.segment_indices() if k != 0}


def read_segments(map_dir) -> tuple[dict, dict]:
    """The map segments a map directory holds (``MAP_DIR/segments/<k>/``, as ``write_segments`` wrote them):
    ({k: MapData}, {k: why it could not be read})."""
    from .errors import LapnavError
    from .localization.segments import segment_dirs
    from .mapdir import read_map

    maps, problems = {}, {}
    for k, d in segment_dirs(map_dir).items():
        try:
            maps[k] = read_map(d)
        except (LapnavError, OSError, ValueError) as e:
            problems[k] = str(e)
    return maps, problems


def write_segments(map_dir, segments: dict, loc_cfg=None, with_database: bool = True) -> list[int]:
    """Map segments ``{k: MapData}`` (``segment_maps``) as full map directories ``MAP_DIR/segments/<k>/``, each a
    map directory of its own (with its localization database), written with the map's atomic writer
    (lapnav.localization.database.publish_map). Call it after writing the map itself: that atomic swap replaces
    the whole directory, so a segment merged since is gone with it. Returns the segments written."""
    from pathlib import Path

    from .localization.database import publish_map

    map_dir = Path(map_dir)
    for k, m in sorted(segments.items()):
        (map_dir / "segments").mkdir(parents=True, exist_ok=True)
        publish_map(map_dir / "segments" / str(int(k)), m, loc_cfg, with_database=with_database)
    return sorted(int(k) for k in segments)
