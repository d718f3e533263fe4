"""Frames of a lapnav.sim flight rendered only where a test needs them (queries and small maps of the
localization tests): exact ground-truth pose and depth."""

from __future__ import annotations

import numpy as np

from lapnav import sim
from lapnav.frames import StereoFrame


def sample_frames(seed, motion, count, frames=60, width=320, height=256, **photometric):
    """(camera, ``count`` StereoFrames spread along a ``frames``-long trajectory); ``photometric``: SimConfig's
    photometric options (gain_range, gamma_range, blur_sigma_max)."""
    cfg = sim.SimConfig(width=width, height=height, frames=frames, motion=motion, seed=seed, **photometric)
    scene, camera, poses = sim.make_scene(seed), sim.make_camera(cfg), sim.trajectory(cfg)
    out = []
    for i in np.linspace(0, frames - 1, count).round().astype(int):
        left, right, depth = sim.render_frame(scene, camera, poses[i], cfg, int(i))
        out.append(StereoFrame(i / cfg.fps, left, right, poses[i], depth, int(i)))
    return camera, out
