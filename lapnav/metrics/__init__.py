"""Evaluation metrics of the paper (Performance Metrics section): depth (Table III), disparity, trajectory
(ATE/RTE/RRE), reconstruction RMSE after ICP, localization errors and recall. Pure NumPy/SciPy, arrays in,
plain dicts out (each dict is a ready report.json section, see CONTRACT.md §4)."""

from .alignment import umeyama
from .depth import DepthAccumulator, depth_errors
from .disparity import disparity_errors
from .localization import localization_errors, pose_errors
from .reconstruction import reconstruction_errors
from .trajectory import align_trajectory, trajectory_errors

__all__ = [
    "umeyama",
    "DepthAccumulator",
    "depth_errors",
    "disparity_errors",
    "localization_errors",
    "pose_errors",
    "reconstruction_errors",
    "align_trajectory",
    "trajectory_errors",
]
