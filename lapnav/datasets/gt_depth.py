"""Ground-truth depth in the RECTIFIED left view from points or depth given in the raw left camera.

Datasets give ground truth in the raw (distorted, unrectified) left camera: SCARED's XYZ point maps, ex-vivo
depth images.  The contract wants ``/ground_truth/depth`` aligned with the rectified left image.  The raw and
rectified left cameras share their optical centre (they differ by the rotation ``R1`` and the projection), so
there is no parallax between them: a point ``X_raw`` lands at ``P1 · (R1 X_raw)`` with depth ``(R1 X_raw)_z``.

``points_to_depth`` splats points with a z-buffer (the nearest point per pixel wins); for an organised point
map (one point per raw pixel) ``xyz_map_to_rectified_depth`` then fills the pixels no point fell on (where
rectification magnifies the image) by looking each one up in the raw map through the rectification table and
keeping the looked-up point only if it reprojects within ``fill_px`` of that pixel.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..camera import CameraModel
from ..errors import InputError


def points_to_depth(points_cam: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Depth image (H, W) float32, NaN unknown, of points (N,3) given in the frame of the pinhole camera ``K``
    (3x3; no distortion); size = (width, height).  Each point goes to its nearest pixel; ties keep the
    smallest depth (z-buffer)."""
    w, h = int(size[0]), int(size[1])
    depth = np.full((h, w), np.nan, np.float32)
    p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1) & (p[:, 2] > 0)]
    if not len(p):
        return depth
    uvw = p @ np.asarray(K, float).reshape(3, 3).T
    u = np.rint(uvw[:, 0] / uvw[:, 2])
    v = np.rint(uvw[:, 1] / uvw[:, 2])
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    idx = (v[ok] * w + u[ok]).astype(np.int64)
    z = p[ok, 2]
    order = np.lexsort((z, idx))  # by pixel, then by depth: the first of each pixel is the nearest
    idx, z = idx[order], z[order]
    first = np.ones(len(idx), bool)
    first[1:] = idx[1:] != idx[:-1]
    depth.reshape(-1)[idx[first]] = z[first]
    return depth


def raw_to_rect_points(points_raw: np.ndarray, cam: CameraModel) -> np.ndarray:
    """Points in the raw left camera frame -> the rectified left camera frame (rotation by cam.R)."""
    return np.asarray(points_raw, dtype=np.float64).reshape(-1, 3) @ cam.R.T


def xyz_map_to_rectified_depth(
    xyz: np.ndarray, cam: CameraModel, T_raw: np.ndarray | None = None, fill_px: float = 1.0
) -> np.ndarray:
    """Rectified-view depth (cam.height, cam.width) of an organised point map ``xyz`` (H, W, 3) whose pixel
    (u, v) holds the point seen at raw pixel (u, v) of ``cam`` (NaN or all-zero = unknown).  ``T_raw`` (4x4)
    first moves the points into the raw camera frame of the view being rendered (identity: the map's own)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise InputError(f"point map must be HxWx3, got shape {xyz.shape}")
    pts = xyz.reshape(-1, 3).copy()
    bad = ~np.all(np.isfinite(pts), axis=1) | np.all(pts == 0, axis=1)
    pts[bad] = np.nan
    if T_raw is not None:
        pts = pts @ T_raw[:3, :3].T + T_raw[:3, 3]
    rect = raw_to_rect_points(pts, cam)
    size = (cam.width, cam.height)
    depth = points_to_depth(rect, cam.P[:3, :3], size)
    holes = np.isnan(depth)
    if not holes.any() or xyz.shape[:2] != (cam.height, cam.width):
        return depth
    # look the holes up in the raw map: rectified pixel -> raw (distorted) pixel
    mapx, mapy = cv2.initUndistortRectifyMap(cam.K, cam.D, cam.R, cam.P, size, cv2.CV_32FC1)
    hv, hu = np.nonzero(holes)
    ru = np.rint(mapx[hv, hu]).astype(np.int64)
    rv = np.rint(mapy[hv, hu]).astype(np.int64)
    inside = (ru >= 0) & (ru < cam.width) & (rv >= 0) & (rv < cam.height)
    hv, hu, ru, rv = hv[inside], hu[inside], ru[inside], rv[inside]
    q = rect.reshape(cam.height, cam.width, 3)[rv, ru]
    with np.errstate(invalid="ignore", divide="ignore"):
        uvw = q @ cam.P[:3, :3].T
        pu, pv = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        near = (q[:, 2] > 0) & (np.hypot(pu - hu, pv - hv) <= fill_px)
    depth[hv[near], hu[near]] = q[near, 2]
    return depth


def raw_depth_to_points(depth: np.ndarray, cam: CameraModel) -> np.ndarray:
    """Organised point map (H, W, 3) in the raw left camera frame of a depth image (z, metres, NaN/<=0 unknown)
    aligned with the raw (distorted) left image of ``cam``."""
    z = np.asarray(depth, dtype=np.float64)
    h, w = z.shape
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    if np.allclose(cam.D, 0):
        Kinv = np.linalg.inv(cam.K)
        xn = (pix.reshape(-1, 2) - cam.K[:2, 2]) * np.array([Kinv[0, 0], Kinv[1, 1]])
        xn[:, 0] -= cam.K[0, 1] * Kinv[0, 0] * xn[:, 1]
    else:
        xn = cv2.undistortPoints(pix, cam.K, cam.D).reshape(-1, 2)
    zz = z.reshape(-1)
    pts = np.column_stack([xn * zz[:, None], zz])
    pts[~(zz > 0) | ~np.isfinite(zz)] = np.nan
    return pts.reshape(h, w, 3)
