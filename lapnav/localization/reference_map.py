"""A map directory from ground truth (poses + depth) instead of lapnav's reconstruction: the reference against
which localization can be evaluated on its own, and a stand-in where no reconstruction is at hand.

Frame ``map`` = the first frame's camera (as fusion defines it); ``T_world_map`` is recorded."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ..camera import StereoCamera
from ..frames import StereoFrame, as_rgb
from ..geometry import inv_T
from ..mapdir import Keyframe, MapData


def map_from_ground_truth(
    camera: StereoCamera, frames: Iterable[StereoFrame], stride: int = 2, voxel: float = 0.0005
) -> MapData:
    """Surfels back-projected from every frame's gt_depth (every ``stride``-th pixel), merged per ``voxel``
    (m, mean position and colour); keyframes = all frames with their GT poses expressed in ``map``.
    ``frames`` may be a generator (only the left images are kept)."""
    K = camera.K
    h, w = camera.height, camera.width
    vv, uu = np.mgrid[0:h:stride, 0:w:stride]
    pts, cols = [], []
    keyframes = []
    T_world_map = None
    for f in frames:
        if f.gt_pose is None or f.gt_depth is None:
            raise ValueError("map_from_ground_truth needs frames with gt_pose and gt_depth")
        if T_world_map is None:
            T_world_map = np.asarray(f.gt_pose, float)
            T_map_world = inv_T(T_world_map)
        T = T_map_world @ f.gt_pose
        z = f.gt_depth[::stride, ::stride]
        ok = np.isfinite(z) & (z > 0)
        x = (uu[ok] - K[0, 2]) / K[0, 0] * z[ok]
        y = (vv[ok] - K[1, 2]) / K[1, 1] * z[ok]
        pc = np.stack([x, y, z[ok]], 1)
        pts.append((pc @ T[:3, :3].T + T[:3, 3]).astype(np.float32))
        img = as_rgb(f.left)
        cols.append(img[::stride, ::stride][ok])
        keyframes.append(Keyframe(f.stamp, T, f.left))
    if T_world_map is None:
        raise ValueError("map_from_ground_truth: no frames")
    P, C = np.concatenate(pts).astype(np.float64), np.concatenate(cols).astype(np.float64)
    keys = np.floor(P / voxel).astype(np.int64)
    _, inv, cnt = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    pos = np.zeros((len(cnt), 3))
    col = np.zeros((len(cnt), 3))
    np.add.at(pos, inv, P)
    np.add.at(col, inv, C)
    pos /= cnt[:, None]
    col /= cnt[:, None]
    n = len(pos)
    normals = np.tile(np.array([0, 0, -1.0], np.float32), (n, 1))
    return MapData(
        camera,
        pos.astype(np.float32),
        normals,
        np.clip(col, 0, 255).astype(np.uint8),
        np.full(n, voxel, np.float32),
        cnt.astype(np.float32),
        np.zeros(n, np.float32),
        keyframes,
        T_world_map,
        {"source": "ground truth"},
    )
