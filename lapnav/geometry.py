"""SE(3) helpers on 4x4 homogeneous matrices (float64). Conventions: T_a_b maps points in b to a."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_T(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (or a stack (...,4,4) of them)."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply T (4x4) to points (N,3)."""
    pts = np.asarray(pts)
    return pts @ T[:3, :3].T + T[:3, 3]


def quat_xyzw_to_R(q) -> np.ndarray:
    return Rotation.from_quat(np.asarray(q, dtype=float)).as_matrix()


def R_to_quat_xyzw(R) -> np.ndarray:
    return Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()


def pose_to_T(position, quat_xyzw) -> np.ndarray:
    return make_T(quat_xyzw_to_R(quat_xyzw), position)


def T_to_pose(T) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), quaternion xyzw (4,)) of a 4x4."""
    T = np.asarray(T, dtype=float)
    return T[:3, 3].copy(), R_to_quat_xyzw(T[:3, :3])


def rotation_angle(R) -> float:
    """Angle (radians) of a rotation matrix."""
    c = (np.trace(np.asarray(R)[:3, :3]) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def hat(w) -> np.ndarray:
    w = np.asarray(w, dtype=float)
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def exp_se3(xi) -> np.ndarray:
    """Exponential map of a twist xi = (v, w) (translation part first) to a 4x4."""
    xi = np.asarray(xi, dtype=float)
    v, w = xi[:3], xi[3:]
    theta = np.linalg.norm(w)
    W = hat(w)
    if theta < 1e-10:
        R = np.eye(3) + W
        V = np.eye(3) + 0.5 * W
    else:
        a = np.sin(theta) / theta
        b = (1 - np.cos(theta)) / theta**2
        c = (1 - a) / theta**2
        R = np.eye(3) + a * W + b * W @ W
        V = np.eye(3) + b * W + c * W @ W
    return make_T(R, V @ v)


def log_se3(T) -> np.ndarray:
    """Inverse of exp_se3: twist (v, w) of a 4x4."""
    T = np.asarray(T, dtype=float)
    w = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    theta = np.linalg.norm(w)
    W = hat(w)
    if theta < 1e-10:
        Vinv = np.eye(3) - 0.5 * W
    else:
        a = np.sin(theta) / theta
        b = (1 - np.cos(theta)) / theta**2
        Vinv = np.eye(3) - 0.5 * W + (1 / theta**2) * (1 - a / (2 * b)) * W @ W
    return np.concatenate([Vinv @ T[:3, 3], w])


def is_rigid(T, tol: float = 1e-6) -> bool:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return bool(
        np.allclose(R @ R.T, np.eye(3), atol=tol)
        and abs(np.linalg.det(R) - 1) < tol
        and np.allclose(T[3], [0, 0, 0, 1], atol=tol)
    )


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H,W) depth (m, NaN invalid) -> (H,W,3) points in the camera frame: v = D(p) K^-1 (p, 1)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    z = depth.astype(np.float32)
    x = (u - np.float32(K[0, 2])) / np.float32(K[0, 0]) * z
    y = (v - np.float32(K[1, 2])) / np.float32(K[1, 1]) * z
    return np.stack([x, y, z], axis=-1)
