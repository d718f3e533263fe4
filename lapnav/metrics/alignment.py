"""Least-squares rigid / similarity alignment of point sets (Umeyama, IEEE TPAMI 13(4), 1991)."""

from __future__ import annotations

import numpy as np


def umeyama(src, dst, with_scale: bool = False, weights=None) -> np.ndarray:
    """4x4 T minimising Σ w_i ||dst_i - T(src_i)||² over rotations+translations (and a scale s when
    ``with_scale``; the 3x3 block is then s·R). ``src``, ``dst``: (N,3) corresponding points, N >= 1.

    With fewer than 3 non-collinear points the rotation is not determined; the SVD still returns a proper
    rotation (one of the minimisers)."""
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if src.shape != dst.shape:
        raise ValueError(f"umeyama: point sets differ in shape {src.shape} vs {dst.shape}")
    if len(src) == 0:
        raise ValueError("umeyama: no points")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError("umeyama: points must be finite")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    xs, xd = src - mu_s, dst - mu_d
    cov = (xd * w[:, None]).T @ xs  # Σ w (dst-μd)(src-μs)^T
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    s = 1.0
    if with_scale:
        var_s = float(w @ np.sum(xs**2, axis=1))
        s = float(np.trace(np.diag(S) @ D) / var_s) if var_s > 0 else 1.0
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = mu_d - s * R @ mu_s
    return T


def rotation_angle(R) -> float:
    """Angle (radians) of a rotation matrix, accurate for small angles too (atan2 of the skew and symmetric
    parts; arccos of the trace loses ~1e-8 rad near 0)."""
    R = np.asarray(R, dtype=np.float64)[:3, :3]
    s = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    c = 0.5 * (np.trace(R) - 1.0)
    return float(np.arctan2(s, c))
