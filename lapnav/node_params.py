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
    sync_slop: float = 0.0                # s: max stamp difference between depth and image
    camera_change_messages: int = 5       # consecutive identical changed camera_info messages before a new map
    save_database: bool = True            # build the localization database into every saved map


@dataclass
class LocalizationNodeConfig:
    map_dir: str = "map"                  # map directory written by fusion_node / lapnav run-bag


@dataclass
class StereoNodeConfig:
    """rectify_node and depth_node: pairing of the left and right messages."""
    sync_slop: float = 0.0                # s: max stamp difference of a left/right pair (0 = equal stamps)


NODE_PARAMS = {"rectify_node": StereoNodeConfig, "depth_node": StereoNodeConfig, "fusion_node": FusionNodeConfig,
               "localization_node": LocalizationNodeConfig}
