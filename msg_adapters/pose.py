"""geometry_msgs/PoseStamped and nav_msgs/Path <-> 4x4 matrices."""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion
from nav_msgs.msg import Path

from lapnav.geometry import T_to_pose, pose_to_T

from .errors import AdapterError
from .stamps import make_header, stamp_to_sec


def pose_to_matrix(pose: Pose) -> np.ndarray:
    q = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w], float)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise AdapterError("pose orientation is a zero or non-finite quaternion")
    p = np.array([pose.position.x, pose.position.y, pose.position.z], float)
    if not np.all(np.isfinite(p)):
        raise AdapterError("pose position is not finite")
    return pose_to_T(p, q / n)


def matrix_to_pose(T: np.ndarray) -> Pose:
    p, q = T_to_pose(T)
    return Pose(
        position=Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
    )


def pose_stamped_to_matrix(msg: PoseStamped) -> np.ndarray:
    return pose_to_matrix(msg.pose)


def matrix_to_pose_stamped(T: np.ndarray, stamp=None, frame_id: str = "map") -> PoseStamped:
    return PoseStamped(header=make_header(stamp, frame_id), pose=matrix_to_pose(T))


def path_to_matrices(msg: Path) -> tuple[np.ndarray, np.ndarray]:
    """(stamps (N,) seconds, poses (N,4,4))."""
    stamps = np.array([stamp_to_sec(p.header.stamp) for p in msg.poses], float)
    Ts = np.array([pose_stamped_to_matrix(p) for p in msg.poses]).reshape(-1, 4, 4)
    return stamps, Ts


def matrices_to_path(Ts, stamps, frame_id: str = "map", stamp=None) -> Path:
    Ts = list(Ts)
    stamps = list(stamps)
    if len(Ts) != len(stamps):
        raise AdapterError(f"{len(Ts)} poses but {len(stamps)} stamps")
    last = stamps[-1] if stamps else 0.0
    return Path(
        header=make_header(last if stamp is None else stamp, frame_id),
        poses=[matrix_to_pose_stamped(T, s, frame_id) for T, s in zip(Ts, stamps)],
    )
