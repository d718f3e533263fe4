"""Absolute pose from 2D-3D correspondences: PnP in RANSAC, Levenberg-Marquardt refinement, verification."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import inv_T, make_T


@dataclass
class PnPResult:
    ok: bool  # a pose was found (not yet verified)
    T_map_cam: np.ndarray | None  # 4x4 left optical frame in map
    inliers: np.ndarray  # indices of the inlier correspondences
    num_correspondences: int
    rms_px: float  # RMS reprojection error of the inliers (px)
    message: str = ""
    position_std: float = float("inf")  # m: 1-sigma uncertainty of the camera centre (largest axis)
    rotation_std_deg: float = float("inf")  # deg: 1-sigma rotation uncertainty (largest axis)

    @property
    def num_inliers(self) -> int:
        return int(len(self.inliers))

    @property
    def inlier_ratio(self) -> float:
        return self.num_inliers / self.num_correspondences if self.num_correspondences else 0.0


def reprojection_errors(T_cam_map: np.ndarray, pts3d: np.ndarray, pts2d: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel distance of each projected map point to its keypoint (inf behind the camera)."""
    pc = pts3d @ T_cam_map[:3, :3].T + T_cam_map[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (pc[:, :2] / z[:, None]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    e = np.linalg.norm(uv - pts2d, axis=1)
    e[~(z > 1e-9)] = np.inf
    return e


def solve_pnp(
    pts3d: np.ndarray,
    pts2d: np.ndarray,
    K: np.ndarray,
    reprojection_px: float = 3.0,
    iterations: int = 500,
    confidence: float = 0.999,
) -> PnPResult:
    """RANSAC PnP (AP3P minimal solver) + LM refinement on the inliers, re-scored once after refinement."""
    n = len(pts3d)
    none = PnPResult(False, None, np.zeros(0, int), n, float("inf"))
    if n < 6:
        none.message = f"only {n} 2D-3D correspondences (need >= 6)"
        return none
    obj = np.ascontiguousarray(pts3d, np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(pts2d, np.float64).reshape(-1, 1, 2)
    K = np.asarray(K, np.float64)
    cv2.setRNGSeed(0x1A9)  # reproducible: the same query gives the same answer
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            obj,
            img,
            K,
            None,
            iterationsCount=int(iterations),
            reprojectionError=float(reprojection_px),
            confidence=float(confidence),
            flags=cv2.SOLVEPNP_AP3P,
        )
    except cv2.error as e:
        none.message = f"PnP failed ({str(e).strip().splitlines()[-1]})"
        return none
    if not ok or inl is None or len(inl) < 4:
        none.message = "RANSAC PnP found no consistent pose"
        return none
    inl = inl.reshape(-1)
    for _ in range(2):
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
        T_cam_map = make_T(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
        err = reprojection_errors(T_cam_map, obj.reshape(-1, 3), img.reshape(-1, 2), K)
        new = np.flatnonzero(err < reprojection_px)
        if len(new) < 4:
            none.message = "pose refinement lost the inliers"
            return none
        inl = new
    rms = float(np.sqrt(np.mean(err[inl] ** 2)))
    pos_std, rot_std = pose_uncertainty(obj[inl], rvec, tvec, K, max(rms, 0.3))
    return PnPResult(True, inv_T(T_cam_map), inl, n, rms, "", pos_std, rot_std)


def pose_uncertainty(obj: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, K: np.ndarray, sigma_px: float):
    """(camera-centre std m, rotation std deg), largest axes, of the least-squares pose: covariance
    sigma^2 (J^T J)^-1 of (rvec, tvec) from the projection Jacobian, propagated to C = -R^T t."""
    _, J = cv2.projectPoints(obj, rvec, tvec, K, None)
    J = J[:, :6]
    try:
        cov = sigma_px**2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return float("inf"), float("inf")
    R = cv2.Rodrigues(rvec)[0]
    t = tvec.reshape(3)
    G = np.zeros((3, 6))  # dC / d(r, t), numerically for r
    for k in range(3):
        dr = np.zeros(3)
        dr[k] = 1e-6
        Rk = cv2.Rodrigues(rvec.reshape(3) + dr)[0]
        G[:, k] = (-Rk.T @ t + R.T @ t) / 1e-6
    G[:, 3:] = -R.T
    cC = G @ cov @ G.T
    pos = float(np.sqrt(max(np.linalg.eigvalsh(cC).max(), 0.0)))
    rot = float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(cov[:3, :3]).max(), 0.0))))
    return pos, rot


def verify_pose(
    res: PnPResult,
    cluster_poses: np.ndarray,
    min_inliers: int,
    min_inlier_ratio: float,
    max_reprojection_px: float,
    max_distance,
    max_angle_deg: float,
    max_position_std: float = float("inf"),
    max_rotation_std_deg: float = float("inf"),
) -> str:
    """'' when the pose passes every check, otherwise why it failed (in words). ``max_distance`` (m, scalar or
    one per cluster frame): the camera centre must be this close to a cluster frame whose optical axis is
    within ``max_angle_deg`` of the pose's (the axis angle ignores roll)."""
    if not res.ok:
        return res.message or "no pose"
    if res.num_inliers < min_inliers:
        return f"{res.num_inliers} PnP inliers < {min_inliers}"
    if res.inlier_ratio < min_inlier_ratio:
        return f"inlier ratio {res.inlier_ratio:.2f} < {min_inlier_ratio:.2f}"
    if not res.rms_px <= max_reprojection_px:
        return f"reprojection RMS {res.rms_px:.2f} px > {max_reprojection_px:.2f} px"
    T = res.T_map_cam
    if not np.all(np.isfinite(T)):
        return "non-finite pose"
    if not (res.position_std <= max_position_std and res.rotation_std_deg <= max_rotation_std_deg):
        return (
            f"pose poorly constrained (std {res.position_std * 1000:.2f} mm / {res.rotation_std_deg:.2f} deg; "
            f"limits {max_position_std * 1000:.2f} mm / {max_rotation_std_deg:.2f} deg)"
        )
    poses = np.asarray(cluster_poses).reshape(-1, 4, 4)
    dist = np.linalg.norm(poses[:, :3, 3] - T[:3, 3], axis=1)
    ang = np.degrees(np.arccos(np.clip(poses[:, :3, 2] @ T[:3, 2], -1.0, 1.0)))
    lim = np.broadcast_to(np.asarray(max_distance, float), dist.shape)
    ok = (dist <= lim) & (ang <= max_angle_deg)
    if not np.any(ok):
        j = int(np.argmin(dist / lim))
        return (
            f"pose inconsistent with the retrieved frames (nearest {dist[j] * 1000:.1f} mm / axis {ang[j]:.1f} deg "
            f"away; limits {lim[j] * 1000:.0f} mm / {max_angle_deg:.0f} deg)"
        )
    return ""
