"""Localization accuracy of query poses: errors in ``world`` after mapping the estimates with T_world_map.

Translation error = distance between the estimated and true camera centres (mm); rotation error = angle of
R_est⁻¹ R_gt (degrees). ``success_rate`` = share of queries that returned a pose; the mean/median errors are
over those; ``recall_2mm_1.5deg`` (the paper's recall@(2.0 mm, 1.5°), ablation table) is the share of ALL
queries with a pose within both thresholds, a failure counting as a miss. ``frames_near`` is the retrieval
criterion (a retrieved map frame "near" the query: within 5 mm, optical axes within 10 deg, roll free);
``view_overlap`` the content criterion (the share of the surface the query sees that a map frame also has in view).
"""

from __future__ import annotations

import numpy as np

from .alignment import rotation_angle


def pose_errors(T_est_world, T_gt) -> tuple[float, float]:
    """(translation error m, rotation error rad) between two T_world_cam."""
    A = np.asarray(T_est_world, dtype=np.float64)
    B = np.asarray(T_gt, dtype=np.float64)
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3])), rotation_angle(A[:3, :3].T @ B[:3, :3])


def frames_near(T_query, poses, max_dist: float = 0.005, max_axis_deg: float = 10.0) -> np.ndarray:
    """(F,) mask of the frames ``poses`` (F,4,4) whose camera centre is within ``max_dist`` (m) of the query
    pose's and whose optical axis is within ``max_axis_deg`` of its (roll about the axis not counted); all
    poses in one frame."""
    T_query, poses = np.asarray(T_query, np.float64), np.asarray(poses, np.float64).reshape(-1, 4, 4)
    d = np.linalg.norm(poses[:, :3, 3] - T_query[:3, 3], axis=1)
    a = np.degrees(np.arccos(np.clip(poses[:, :3, 2] @ T_query[:3, 2], -1, 1)))
    return (d < max_dist) & (a < max_axis_deg)


def view_overlap(points_world, poses, K, width: int, height: int) -> np.ndarray:
    """(F,) share of the surface points ``points_world`` (P,3) -- a sample of what the query sees, e.g. its
    depth map back-projected -- that fall inside the image of each camera ``poses`` (F,4,4 T_world_cam, pinhole
    ``K``, ``width`` x ``height``) in front of it. A frame farther back along the same axis contains the whole
    view (overlap 1, at a smaller scale); occlusion by the surface itself is not modelled."""
    X = np.asarray(points_world, np.float64).reshape(-1, 3)
    X = X[np.all(np.isfinite(X), axis=1)]
    poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    if len(X) == 0:
        return np.zeros(len(poses))
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    Xc = np.einsum("fji,fpj->fpi", R, X[None] - t[:, None])  # R^T (X - t): points in each camera
    z = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * Xc[..., 0] / z + K[0, 2]
        v = K[1, 1] * Xc[..., 1] / z + K[1, 2]
    inside = (z > 0) & (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)
    return inside.mean(axis=1)


def localization_errors(
    est, gt, T_world_map=None, trans_mm: float = 2.0, rot_deg: float = 1.5, retrieved_n: int | None = None
) -> dict:
    """Errors of query estimates ``est`` (list of T_map_cam 4x4, None = failed) against ``gt`` ((N,4,4)
    T_world_cam), ``T_world_map`` the map's alignment to ``world`` (identity when None).

    Returns {queries, success_rate, trans_err_mm_mean, rot_err_deg_mean, trans_err_mm_median,
    rot_err_deg_median, recall_2mm_1.5deg, retrieved_n, trans_err_mm (per query, None where failed),
    rot_err_deg (idem)}. Errors are NaN when no query succeeded. ``recall_2mm_1.5deg`` keeps its name for the
    report even when other thresholds are passed (they are echoed as recall_trans_mm / recall_rot_deg)."""
    gt = np.asarray(gt, dtype=np.float64).reshape(-1, 4, 4)
    est = list(est)
    if len(est) != len(gt):
        raise ValueError(f"localization_errors: {len(est)} estimates but {len(gt)} ground-truth poses")
    if len(gt) == 0:
        raise ValueError("localization_errors: no queries")
    if not np.all(np.isfinite(gt)):
        raise ValueError("localization_errors: every query needs a finite ground-truth pose (leave the others out)")
    T_wm = np.eye(4) if T_world_map is None else np.asarray(T_world_map, dtype=np.float64).reshape(4, 4)
    te, re = [], []
    for T, G in zip(est, gt):
        T = None if T is None else np.asarray(T, dtype=np.float64).reshape(4, 4)
        if T is None or not np.all(np.isfinite(T)):
            te.append(None)
            re.append(None)
            continue
        t, r = pose_errors(T_wm @ T, G)
        te.append(t * 1e3)
        re.append(float(np.degrees(r)))
    ok_t = np.array([t for t in te if t is not None])
    ok_r = np.array([r for r in re if r is not None])
    n = len(gt)
    hits = int(np.sum((ok_t < trans_mm) & (ok_r < rot_deg))) if len(ok_t) else 0
    nan = float("nan")
    return {
        "queries": n,
        "success_rate": len(ok_t) / n,
        "trans_err_mm_mean": float(ok_t.mean()) if len(ok_t) else nan,
        "rot_err_deg_mean": float(ok_r.mean()) if len(ok_r) else nan,
        "trans_err_mm_median": float(np.median(ok_t)) if len(ok_t) else nan,
        "rot_err_deg_median": float(np.median(ok_r)) if len(ok_r) else nan,
        "recall_2mm_1.5deg": hits / n,
        "retrieved_n": retrieved_n,
        "recall_trans_mm": float(trans_mm),
        "recall_rot_deg": float(rot_deg),
        "trans_err_mm": te,
        "rot_err_deg": re,
    }
