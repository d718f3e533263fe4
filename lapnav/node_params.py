"""Node-level parameters: what a node reads from its params file beside its stage config (topic pairing, map
directory, autosave...). ROS-free, so the offline tools can skip them when they load the stage configs from the
same files (lapnav.config.load_config does, by node name)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class FusionNodeConfig:
    map_dir: str = "map"                  # where /lapnav/save_map and autosave write the map directory
    autosave_period: float = 30.0         # s; 0 disables autosave
    surfels_period: float = 2.0           # s between /lapnav/surfels clouds; 0 disables
    surfels_min_confidence: float = 0.0   # publish only surfels at least this confident (0 = all)
    path_period: float = 0.5              # s: /lapnav/path (the whole trajectory) is published at most this often
    sync_slop: float = 0.0                # s: max stamp difference between depth and image
    sync_window: float = 2.0              # s: an image waits this long (stamp time) for its depth, however late
    use_confidence: bool = True           # fuse each depth with its stereo/confidence of the same stamp when a
                                          # confidence publisher exists (depth_node); without one, depth alone
    diagnostics_period: float = 1.0       # s between /diagnostics messages; 0 disables
    publish_tf: bool = True               # /tf map -> camera_frame per pose, /tf_static camera -> right (and world -> map)
    map_frame: str = "map"                # frame of the map, the poses, the path and the surfels
    camera_frame: str = "left_camera_optical_frame"         # left (rectified) optical frame: the pose's child
    right_camera_frame: str = "right_camera_optical_frame"  # right (rectified) optical frame, static from camera_frame
    world_frame: str = "world"            # frame of world_to_map
    world_to_map: str = ""                # pose of map in world_frame "x y z qx qy qz qw" (m); "" = unknown, not sent
    camera_change_messages: int = 5       # consecutive identical changed camera_info messages before a new map
    save_database: bool = True            # build the localization database into every saved map


@dataclass
class LocalizationNodeConfig:
    map_dir: str = "map"                  # map directory written by fusion_node / lapnav run-bag
    diagnostics_period: float = 1.0       # s between /diagnostics messages; 0 disables


@dataclass
class StereoNodeConfig:
    """rectify_node and depth_node: pairing of the left and right messages."""
    sync_slop: float = 0.0                # s: max stamp difference of a left/right pair (0 = equal stamps)
    sync_window: float = 1.0              # s: a left (right) image waits this long (stamp time) for its partner
    diagnostics_period: float = 1.0       # s between /diagnostics messages; 0 disables
    opencv_threads: int = 1               # OpenCV worker threads of the node's process (0 = OpenCV's default, one
                                          # per core)


@dataclass
class DepthNodeConfig(StereoNodeConfig):
    opencv_threads: int = 2               # 2 measured best on 2 cores once fusion works at 320 px: depth is then the
                                          # slowest stage and the second core has room (bench_live, README "Live")
    workers: int = 1                      # pairs matched at once, each worker on the newest pair when it is free
                                          # (for more cores or a GPU backend; on 2 cores 2 workers gave more depth
                                          # maps but fewer poses/s and more latency than 2 OpenCV threads)

    def __post_init__(self):
        if not 1 <= self.workers <= 16:
            raise ValueError(f"workers must lie in [1, 16], got {self.workers}")


NODE_PARAMS = {"rectify_node": StereoNodeConfig, "depth_node": DepthNodeConfig, "fusion_node": FusionNodeConfig,
               "localization_node": LocalizationNodeConfig}


# ---------------------------------------------------------------- what the parameter descriptors state
# (ROS-free; lapnav_ros.node_base turns them into ParameterDescriptors and an on-set-parameters check)
PARAMS_FILES = {"rectify_node": "rectify.yaml", "depth_node": "depth.yaml", "fusion_node": "fusion.yaml",
                "localization_node": "localization.yaml"}   # where each node's documented parameters live

# Parameters a running node applies to its next input (read from the config at each use); every other
# parameter is read-only once the node runs (set it in the params file or with -p at start-up).
LIVE_PARAMS = {
    "DepthConfig": {"min_depth", "max_depth"},
    "FusionConfig": {"min_depth", "max_depth", "min_valid_fraction", "min_inlier_fraction", "max_residual",
                     "max_translation", "max_rotation"},
    "FusionNodeConfig": {"surfels_min_confidence", "path_period"},
    "LocalizationConfig": {"min_inliers", "min_inlier_ratio", "max_reprojection_px", "max_position_std",
                           "max_rotation_std_deg", "max_pose_distance", "max_pose_angle_deg"},
}

# Closed ranges that the configs validate (their __post_init__), stated in the descriptors too.
PARAM_RANGES = {
    "FusionConfig": {"w_photo": (0.0, 10.0)},
    "DepthNodeConfig": {"workers": (1, 16)},
    "LocalizationConfig": {"ratio_test": (0.0, 1.0), "retrieval_grid": (1, 8)},
}
