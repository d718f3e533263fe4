"""Trajectory accuracy: ATE after an SE(3) alignment, RTE and RRE from consecutive relative motions.

Definitions of the paper (eqs. ATE/RTE/RRE), which are those of EndoSLAM (Ozyoruk et al., "EndoSLAM dataset and
an unsupervised monocular visual odometry and depth estimation approach for endoscopic videos", Medical Image
Analysis 71, 2021), with Q_t the ground-truth pose T_world_cam, P_t the estimate T_map_cam and Δ the alignment
T_world_map:

    ATE = sqrt(mean_t ||trans(Q_t⁻¹ Δ P_t)||²)                    (RMSE of the aligned positions)
    E_t = (Q_t⁻¹ Q_{t+1})⁻¹ (P_t⁻¹ P_{t+1})
    RTE = sqrt(mean_t ||trans(E_t)||²),  RRE = mean_t |angle(rot(E_t))|

Δ is the least-squares (Umeyama) rigid alignment of the estimated camera positions to the ground-truth ones,
as evo's ``--align`` does. When the positions cannot fix a rotation (a static camera or a straight-line path,
e.g. a pure zoom) the alignment also uses the camera orientations (see ``align_trajectory``), so Δ stays usable
for mapping the reconstruction and localization queries into ``world``; ``alignment`` in the result says which.
Untracked frames (NaN or None in ``est``) are left out of ATE and out of every pair they belong to.
Lengths are reported in millimetres, angles in degrees.
"""

from __future__ import annotations

import numpy as np

from ..geometry import inv_T
from .alignment import rotation_angle, umeyama


def _stack(poses) -> tuple[np.ndarray, np.ndarray]:
    """(N,4,4) float array with NaN for missing poses, and the (N,) mask of valid ones."""
    out = []
    for p in poses:
        out.append(np.full((4, 4), np.nan) if p is None else np.asarray(p, dtype=np.float64).reshape(4, 4))
    arr = np.array(out, dtype=np.float64).reshape(-1, 4, 4)
    ok = np.all(np.isfinite(arr.reshape(len(arr), -1)), axis=1)
    return arr, ok


def align_trajectory(est, gt, degenerate_ratio: float = 0.05, with_scale: bool = False) -> tuple[np.ndarray, str]:
    """(T_world_map, "positions"|"poses"): Umeyama alignment of the positions of ``est`` (T_map_cam, (N,4,4))
    to those of ``gt`` (T_world_cam). When the second singular value of the centred positions is below
    ``degenerate_ratio`` times the first (collinear or static path), points 1 cm along each camera axis are
    added to each position, which makes the camera orientations take part in the fit."""
    est = np.asarray(est, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    ps, pd = est[:, :3, 3], gt[:, :3, 3]
    sv = np.linalg.svd(pd - pd.mean(axis=0), compute_uv=False) if len(pd) > 1 else np.zeros(3)
    if len(pd) >= 3 and sv[1] > degenerate_ratio * sv[0] and sv[0] > 1e-9:
        return umeyama(ps, pd, with_scale=with_scale), "positions"
    arm = 0.01
    src = [ps] + [ps + arm * est[:, :3, k] for k in range(3)]
    dst = [pd] + [pd + arm * gt[:, :3, k] for k in range(3)]
    return umeyama(np.concatenate(src), np.concatenate(dst), with_scale=with_scale), "poses"


def relative_errors(est, gt) -> tuple[np.ndarray, np.ndarray]:
    """Per-step (translation error m, rotation error rad) of consecutive pairs where both poses are valid."""
    est, ok_e = _stack(est)
    gt, ok_g = _stack(gt)
    pair = ok_e[:-1] & ok_e[1:] & ok_g[:-1] & ok_g[1:]
    i = np.nonzero(pair)[0]
    if len(i) == 0:
        return np.zeros(0), np.zeros(0)
    dq = inv_T(gt[i]) @ gt[i + 1]
    dp = inv_T(est[i]) @ est[i + 1]
    E = inv_T(dq) @ dp
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    rot = np.array([rotation_angle(e[:3, :3]) for e in E])
    return trans, rot


def trajectory_errors(est, gt, degenerate_ratio: float = 0.05) -> dict:
    """ATE/RTE/RRE of estimated poses ``est`` (N of T_map_cam: (N,4,4) or a list with None = lost) against
    ``gt`` ((N,4,4) T_world_cam, the same frames in the same order).

    Returns {ate_mm, rte_mm, rre_deg, frames (N), tracked_frames (valid estimates), length_mm (ground-truth
    path length over all N frames), T_world_map (4x4 as nested lists), alignment ("positions"|"poses"),
    ate_max_mm}. Raises ValueError when the lengths differ or no frame has both poses."""
    est_a, ok_e = _stack(est)
    gt_a, ok_g = _stack(gt)
    if len(est_a) != len(gt_a):
        raise ValueError(f"trajectory_errors: {len(est_a)} estimated poses but {len(gt_a)} ground-truth poses")
    both = ok_e & ok_g
    if not both.any():
        raise ValueError("trajectory_errors: no frame has both an estimated and a ground-truth pose")
    T_wm, how = align_trajectory(est_a[both], gt_a[both], degenerate_ratio=degenerate_ratio)
    aligned = T_wm[:3, :3] @ est_a[both, :3, 3].T + T_wm[:3, 3:4]
    d = np.linalg.norm(aligned.T - gt_a[both, :3, 3], axis=1)
    trans, rot = relative_errors(est_a, gt_a)
    gp = gt_a[ok_g, :3, 3]
    length = float(np.sum(np.linalg.norm(np.diff(gp, axis=0), axis=1))) if len(gp) > 1 else 0.0
    nan = float("nan")
    return {
        "ate_mm": float(np.sqrt(np.mean(d**2)) * 1e3),
        "rte_mm": float(np.sqrt(np.mean(trans**2)) * 1e3) if len(trans) else nan,
        "rre_deg": float(np.degrees(np.mean(rot))) if len(rot) else nan,
        "frames": int(len(gt_a)),
        "tracked_frames": int(ok_e.sum()),
        "length_mm": length * 1e3,
        "T_world_map": T_wm.tolist(),
        "alignment": how,
        "ate_max_mm": float(d.max() * 1e3),
    }
