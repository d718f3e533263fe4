"""tf2_msgs/TFMessage and geometry_msgs/TransformStamped <-> 4x4 matrices (REP 105 frames, parent -> child:
the matrix maps child coordinates into the parent frame, as a pose of the child in the parent)."""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Quaternion, Transform, TransformStamped, Vector3

from lapnav.geometry import T_to_pose, pose_to_T

from .errors import AdapterError
from .stamps import make_header


def matrix_to_transform_stamped(T: np.ndarray, stamp, parent: str, child: str) -> TransformStamped:
    T = np.asarray(T, float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise AdapterError(f"transform {parent} -> {child} is not a finite 4x4 matrix")
    p, q = T_to_pose(T)
    return TransformStamped(
        header=make_header(stamp, parent),
        child_frame_id=child,
        transform=Transform(
            translation=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
            rotation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
        ),
    )


def transform_stamped_to_matrix(msg: TransformStamped) -> np.ndarray:
    r, t = msg.transform.rotation, msg.transform.translation
    q = np.array([r.x, r.y, r.z, r.w], float)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise AdapterError(f"transform {msg.header.frame_id} -> {msg.child_frame_id}: zero or non-finite quaternion")
    return pose_to_T(np.array([t.x, t.y, t.z], float), q / n)


def make_tf_message(transforms):
    """A tf2_msgs/TFMessage of TransformStamped messages (tf2_msgs: the real package or third_party/tf2_msgs)."""
    from tf2_msgs.msg import TFMessage

    return TFMessage(transforms=list(transforms))
