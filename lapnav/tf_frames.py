"""The fixed transforms lapnav states on /tf_static, as 4x4 matrices (parent <- child, REP 103/105).

Frames: ``map`` (the reconstruction's frame, the first camera pose of a run), the left and right optical frames
of the RECTIFIED pair (the frames the images on stereo/*/image_rect, the depth and the poses refer to; rectified
images keep the camera's frame_id, as in stereo_image_proc), and ``world`` (ground truth, when known).

Map segments (lapnav.fusion.segments, CONTRACT 5): segment k > 0 has the frame ``map_<k>`` until it is merged into
an older one (its poses are then in that one's frame; ``map`` -> ``map_<k>`` is the transform of the merge)."""

from __future__ import annotations

import numpy as np

from lapnav.camera import StereoCamera
from lapnav.errors import InputError

MAP_FRAME = "map"


def segment_frame(segment: int, base: str = MAP_FRAME) -> str:
    """The frame of map segment ``segment``: ``map`` for 0, ``map_<k>`` for k (``base``: another map frame name,
    e.g. a node's map_frame parameter)."""
    k = int(segment)
    if k < 0:
        raise ValueError(f"segment must be >= 0, got {k}")
    return base if k == 0 else f"{base}_{k}"


def T_left_right(camera: StereoCamera) -> np.ndarray:
    """Pose of the right rectified optical frame in the left one: a translation of +baseline along x (the
    rectified optical axes are parallel; the right P has P[0,3] = -fx * baseline)."""
    T = np.eye(4)
    T[0, 3] = camera.baseline
    return T


def parse_transform(values, what: str) -> np.ndarray | None:
    """A transform parameter: [] = unknown (None); 16 numbers = a row-major 4x4; 7 = x y z qx qy qz qw."""
    from lapnav.geometry import pose_to_T

    v = np.asarray(list(values), float)
    if v.size == 0:
        return None
    if v.size == 16:
        T = v.reshape(4, 4)
        R = T[:3, :3]
        if not (
            np.allclose(T[3], [0, 0, 0, 1]) and np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0
        ):
            raise InputError(f"{what}: 16 values but not a rigid 4x4 transform (row-major)")
        return T
    if v.size == 7:
        q = v[3:]
        if not np.isfinite(np.linalg.norm(q)) or np.linalg.norm(q) < 1e-9:
            raise InputError(f"{what}: zero quaternion")
        return pose_to_T(v[:3], q / np.linalg.norm(q))
    raise InputError(f"{what}: need [] (unknown), 7 values (x y z qx qy qz qw) or 16 (row-major 4x4), got {v.size}")
