"""The ROS-facing parameters: each node's own parameters (beside its stage config) and the one table of which
node reads which params file.

A node's params file ``params/<node without _node>.yaml`` holds its stage config (lapnav.*Config) and its node
config (below) in one ``ros__parameters`` section; both are generated from the dataclass fields
(``python -m lapnav_ros.params_doc``). The offline tools load the stage config from the same file with
:func:`load_stage_config`, which knows the node's own keys and skips them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from lapnav.config import load_config
from lapnav.params import param, validate
from lapnav.pipeline import PipelineConfig
from lapnav.stereo.config import DepthConfig
from lapnav.stereo.rectify import RectifyConfig

_DIAG = "between /diagnostics messages, 0 = off"


@dataclass
class StereoNodeConfig:
    """rectify_node and depth_node: pairing of the left and right messages."""

    sync_slop: float = param(0.0, "max stamp difference of a left/right pair, 0 = equal stamps", unit="s")
    sync_window: float = param(1.0, "a left (right) image waits this long (stamp time) for its partner", unit="s")
    diagnostics_period: float = param(1.0, _DIAG, unit="s")
    opencv_threads: int = param(1, "OpenCV worker threads of this process, 0 = OpenCV's default (one per core)")


@dataclass
class RectifyNodeConfig(StereoNodeConfig):
    """rectify_node: the pairing of StereoNodeConfig and the size it publishes at."""

    publish_width: int = param(
        640,
        "image_rect is published decimated by the integer k = floor(width / publish_width) (area average, "
        "lapnav.working_resolution) when the camera is at least twice as wide: a 1280x1024 camera gives 640x512, "
        "all that depth (working_width 640) and fusion (320) use, at a quarter of the bytes per frame; "
        "camera_info stays the camera's, and depth_node and fusion_node find k from the image size (as from "
        "CameraInfo binning); 0 = the camera's size",
        unit="px",
    )

    def __post_init__(self):
        validate(self)  # every numeric parameter in its range (lapnav.params)
        if self.publish_width < 0:
            raise ValueError(f"publish_width must be >= 0 (0 = the camera's size), got {self.publish_width}")


@dataclass
class DepthNodeConfig(StereoNodeConfig):
    """depth_node: the pairing of StereoNodeConfig, its threads and workers."""

    opencv_threads: int = param(
        2,
        "OpenCV worker threads of this process, 0 = OpenCV's default (one per core); depth is the graph's "
        "slowest stage, so it gets the second core (figures: docs/figures.md)",
    )
    workers: int = param(
        1,
        "pairs matched at once, each worker on the newest pair when it is free (more cores, a GPU backend); on 2 "
        "cores 2 workers gave more depth maps but fewer poses/s and more latency than 2 OpenCV threads",
        range=(1, 16),
    )
    instrument_mask_topic: str = param(
        "",
        "instrument mask source (sensor_msgs/Image mono8, nonzero = instrument, aligned with the rectified left "
        "image at its size or an integer multiple, the images' stamps; relative to the node's namespace), e.g. "
        "/ground_truth/instrument_mask replayed from a bag or a segmentation node's; each pair waits up to 0.5 s "
        "(after its depth is computed) for the mask of its stamp: masked pixels get NaN depth and confidence 0, "
        "and stereo/instrument_mask (mono8 255, the depth's header and size, a larger mask binned: a pixel is "
        "masked when any of its block is) is published with every such depth; a pair whose mask does not come "
        "(or is malformed) is published unmasked with no stereo/instrument_mask, counted as no_mask (invalid) on "
        '/diagnostics; "" = no mask source, nothing masked or published',
        section="instruments (CONTRACT 5)",
    )
    compute_instrument_mask: bool = param(
        False,
        "compute an instrument mask of every pair on the CPU (lapnav.instruments: colour, highlights, nearness, "
        "the picture's border; ~3-4 ms at 640x512), in union with instrument_mask_topic's and static_mask; the "
        "tissue beside an instrument that the right view sees only behind it then gets NaN depth, confidence 0 "
        "(lapnav.instruments.occlusion, ~6 ms more per depth map with the right image's mask)",
    )
    static_mask: str = param(
        "",
        "a fixed mask image file (nonzero = ignore, the camera's size: a console's overlays, the scope's border): "
        "like an instrument in every pair (NaN depth, confidence 0), in stereo/instrument_mask with the instrument "
        'mask; "" = none',
    )
    detect_overlays: bool = param(
        False,
        "find a console's or recorder's on-screen overlays (text, boxes, bars drawn at the same pixels of both "
        "views: zero disparity, hard edges; lapnav.instruments.overlay, ~1-2 ms per 640x512 pair) in every pair "
        "and mask them like an instrument, in union with the other masks",
    )
    nan_on_instruments: bool = param(
        True,
        "masked pixels (instrument_mask_topic, compute_instrument_mask, static_mask) get NaN depth and confidence "
        "0; false = their depth and confidence are published as measured and only stereo/instrument_mask flags "
        "them (fusion_node applies that mask either way; other consumers of stereo/depth must apply it)",
    )

    def __post_init__(self):
        validate(self)  # every numeric parameter in its range (lapnav.params)
        if not 1 <= self.workers <= 16:
            raise ValueError(f"workers must lie in [1, 16], got {self.workers}")


@dataclass
class FusionNodeConfig:
    map_dir: str = param("map", "directory /lapnav/save_map and autosave write (atomically)")
    autosave_period: float = param(30.0, "between autosaves of a changed map, 0 = off", unit="s")
    autosave_nice: int = param(
        19,
        "niceness added to the autosave writer's thread (Linux, per thread): it builds the localization database "
        "(~0.2-0.3 s of CPU per new keyframe), so where the CPU is short the tracking threads get it first and an "
        "autosave takes longer (a /lapnav/save_map or the final save that comes meanwhile waits for it); the "
        "thread that builds the /lapnav/surfels clouds gets it too; 0 = the node's priority",
        range=(0, 19),
    )
    pose_timeout: float = param(
        1.0,
        "/diagnostics: WARN when images arrive but no pose came for this long, ERROR after twice this, with the "
        "reason (no depth for N s, the tracker's reason); 0 = off",
        unit="s",
    )
    time_jump_reset: float = param(
        1.0,
        "a depth frame stamped this much before the last one (a replay started again, a restarted clock) resets "
        "the time-dependent state as tf2 does: the map is kept, the tracker relocalizes in it, poses start again "
        "from the new stamps; 0 = never (such frames are dropped as stale)",
        unit="s",
    )
    continue_map: bool = param(
        True,
        "a map already in map_dir (a restarted node) is continued: loaded, the camera relocalized in it, fused into; "
        "false, or a map of another camera: a new map, the old one copied to map_dir-previous-<time> before the "
        "first save. A save never replaces a larger map without keeping it (see map_shrink_kept)",
    )
    map_shrink_kept: float = param(
        0.02,
        "a save of this node's own map (continued or written by it, not reset since) smaller than the map on disk "
        "by more than this fraction keeps the one on disk first (map_dir-previous-<time>); a smaller shrink (the "
        "pruning of outliers between autosaves) replaces it. A map this node did not write, or wrote before a "
        "/lapnav/reset, is always kept",
        range=(0.0, 1.0),
    )
    surfels_period: float = param(2.0, "between /lapnav/surfels clouds (only while subscribed), 0 = off", unit="s")
    surfels_min_confidence: float = param(0.0, "publish only surfels at least this confident, 0 = all", live=True)
    sync_slop: float = param(0.0, "max stamp difference between depth and image, 0 = equal", unit="s")
    sync_window: float = param(2.0, "an image waits this long (stamp time) for its depth, however late", unit="s")
    track_images: bool = param(
        True,
        "pose every rectified image at once from the image alone (photometric alignment against the last fused "
        "frame, checked: lapnav.fusion.image_tracking) instead of waiting for its depth; its depth, when it comes, "
        "is fused (the path gets that pose); /lapnav/pose carries each stamp once, in stamp order; false = a pose "
        "only for frames with depth (run-bag --live lock-step: every frame gets depth)",
    )
    use_confidence: bool = param(
        True,
        "fuse each depth with its stereo/confidence (32FC1 [0, 1], same stamp) when a "
        "confidence publisher exists (depth_node); a depth source without one is fused on "
        "its own",
    )
    path_period: float = param(
        0.5, "/lapnav/path (the whole trajectory) is published at most this often", unit="s", live=True
    )
    path_max_poses: int = param(
        2000,
        "/lapnav/path keeps at most this many poses: beyond it every second one of the older half is dropped (the "
        "whole trajectory, ever coarser in its past), so memory and message size stay bounded over an operation; "
        "0 = every pose",
    )
    diagnostics_period: float = param(1.0, _DIAG, unit="s")
    opencv_threads: int = param(
        1,
        "OpenCV worker threads of this process, 0 = OpenCV's default (one per core); its calls here are small "
        "(320x256 pyramids, filters): with a second thread the node took more CPU in every run measured, at the same "
        "latency within the noise (docs/figures.md, Live graph)",
    )
    publish_tf: bool = param(
        True,
        "/tf map_frame -> camera_frame per pose (its stamp); /tf_static camera_frame -> "
        "right_camera_frame and world_frame -> map_frame",
        section="TF (REP 105; frames of the rectified pair)",
    )
    map_frame: str = param("map", "frame of the map, poses, path and surfels")
    camera_frame: str = param("left_camera_optical_frame", "left rectified optical frame, child of map_frame")
    right_camera_frame: str = param(
        "right_camera_optical_frame", "right rectified optical frame: camera_frame + baseline along x"
    )
    world_frame: str = param("world", "parent frame of world_to_map")
    world_to_map: str = param("", 'pose of map_frame in world_frame, "x y z qx qy qz qw" (m); "" = unknown: not sent')
    camera_change_messages: int = param(
        5,
        "a changed left camera_info is used (and a new map started, the previous "
        "one saved under its own name) only after this many consecutive identical "
        "messages; malformed ones are dropped",
    )
    save_database: bool = param(
        True, "build the localization database (params/localization.yaml) into every saved map, so loading never writes"
    )
    instrument_mask_topic: str = param(
        "",
        "the instrument masks fused frames and image-only poses ignore (mono8, nonzero = instrument, the frame's "
        'stamp, its size or an integer multiple): "" = stereo/instrument_mask (depth_node\'s), a topic = that one '
        "instead (relative to the namespace; e.g. a segmentation node's, or /ground_truth/instrument_mask "
        "replayed). Rule: until a mask stream is seen (a mask message arrived or the topic has a publisher) "
        "frames are used without a mask; from then on every depth frame and image needs the well-formed mask of "
        "its stamp, waited for up to 0.5 s: without one (none came, wrong size or encoding: the mask is dropped "
        "as invalid) the depth frame is dropped as no_mask and the image is not posed (image_untracked), since "
        "an instrument fused as tissue is worse than a missing frame",
        section="instruments (CONTRACT 5)",
    )

    def __post_init__(self):
        validate(self)  # every numeric parameter in its range (lapnav.params)


@dataclass
class LocalizationNodeConfig:
    map_dir: str = param("map", "map directory to serve (fusion_node / lapnav run-bag output)")
    diagnostics_period: float = param(1.0, _DIAG, unit="s")

    def __post_init__(self):
        validate(self)  # every numeric parameter in its range (lapnav.params)


@dataclass(frozen=True)
class ParamsFile:
    """One params file: the section it holds and the configs of that section (stage, then node)."""

    file: str
    section: str  # the node name (the file's key is /**/<node>), or lapnav_pipeline
    stage: type
    node: type | None
    title: str  # the comment at the top of the file

    @property
    def key(self) -> str:
        return f"/**/{self.section}" if self.node is not None else self.section


def _fusion_config():
    from lapnav.fusion.config import FusionConfig

    return FusionConfig


def _localization_config():
    from lapnav.localization.config import LocalizationConfig

    return LocalizationConfig


def params_files() -> dict[str, ParamsFile]:
    """Section name -> ParamsFile, for every file in params/ (the nodes, then lapnav run-bag's own)."""
    return {
        "rectify_node": ParamsFile(
            "rectify.yaml",
            "rectify_node",
            RectifyConfig,
            RectifyNodeConfig,
            "rectify_node: raw stereo pair -> rectified pair",
        ),
        "depth_node": ParamsFile(
            "depth.yaml",
            "depth_node",
            DepthConfig,
            DepthNodeConfig,
            "depth_node: rectified pair -> disparity, depth (32FC1 m), confidence, points",
        ),
        "fusion_node": ParamsFile(
            "fusion.yaml",
            "fusion_node",
            _fusion_config(),
            FusionNodeConfig,
            "fusion_node: surfel fusion with ICP + photometric odometry (paper Sec. II-C).\n"
            "Units: metres, radians, frames (= processed frames).",
        ),
        "localization_node": ParamsFile(
            "localization.yaml",
            "localization_node",
            _localization_config(),
            LocalizationNodeConfig,
            "localization_node (paper Section II-D): map database, learned global "
            "retrieval, co-visibility clusters,\nlocal features + PnP. Read by "
            "localization_node, `lapnav localize-bag` and `lapnav run-bag`.",
        ),
        "lapnav_pipeline": ParamsFile(
            "pipeline.yaml",
            "lapnav_pipeline",
            PipelineConfig,
            None,
            "lapnav run-bag: how a bag is split and fed. Stage parameters are in "
            "rectify.yaml, depth.yaml,\nfusion.yaml and localization.yaml, the same files "
            "the nodes read.",
        ),
    }


NODE_PARAMS = {
    "rectify_node": RectifyNodeConfig,
    "depth_node": DepthNodeConfig,
    "fusion_node": FusionNodeConfig,
    "localization_node": LocalizationNodeConfig,
}


def load_stage_config(section: str, params_dir: str | os.PathLike | None = None):
    """The stage config of ``section`` (a node name or lapnav_pipeline) from its file in ``params_dir`` (default
    params/), the node's own keys skipped; defaults where the file is silent or absent."""
    pf = params_files()[section]
    return load_config(pf.stage, pf.file, pf.section, params_dir, shared=(pf.node,) if pf.node else ())
