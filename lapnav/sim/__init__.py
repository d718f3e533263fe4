"""Stereo laparoscope simulator: a textured tissue height field, a rectified SCARED-like rig, the paper's
motions, rendered exactly (gt depth = ray-surface z, true disparity = f*B/depth at every pixel).

    from lapnav.sim import SimConfig, simulate
    seq = simulate(SimConfig(width=320, height=256, frames=24, motion="follow", seed=3))

One seed = one scene in one world frame: sequences of the same seed with different motions can be localized
against each other's maps.
"""

from .config import MOTIONS, SimConfig
from .glitch import Glitch, glitch_at, parse_glitch
from .motion import steps, trajectory
from .render import cast_rays, render_frame, view_samples
from .rig import make_camera, right_pose
from .scene import TissueScene, make_scene
from .sequence import SimSequence, iter_frames, prepare, seen_mask_points, simulate

__all__ = [
    "Glitch",
    "MOTIONS",
    "SimConfig",
    "SimSequence",
    "TissueScene",
    "cast_rays",
    "glitch_at",
    "iter_frames",
    "make_camera",
    "parse_glitch",
    "make_scene",
    "prepare",
    "render_frame",
    "right_pose",
    "seen_mask_points",
    "simulate",
    "steps",
    "trajectory",
    "view_samples",
]
