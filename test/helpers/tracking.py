"""Scoring of a fusion run's tracked poses against the simulator's exact ones (shared by the tracking tests)."""

from __future__ import annotations

import numpy as np

from lapnav.geometry import inv_T, rotation_angle


def pose_errors(frames, res) -> np.ndarray:
    """(K, 2) (m, rad) error of every tracked frame in the world, through the first frame (map = first camera)."""
    T0 = frames[0].gt_pose
    out = []
    for fr, r in zip(frames, res):
        if r.tracked:
            E = inv_T(fr.gt_pose) @ T0 @ r.T_map_cam
            out.append((np.linalg.norm(E[:3, 3]), rotation_angle(E[:3, :3])))
    return np.array(out)
