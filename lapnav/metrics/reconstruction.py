"""Reconstruction accuracy: RMSE of reconstructed points against a ground-truth cloud after ICP refinement.

The paper registers the reconstruction to the structured-light cloud (manual landmarks) and refines with ICP,
then reports the RMSE of the remaining distances (Table "Quantitative evaluation of the 3D structure"). Here the
initial registration is the trajectory alignment T_world_map (reconstruction frame ``map`` -> ``world``), the
refinement is point-to-plane ICP (normals of the ground truth from its k nearest neighbours, correspondences
closer than a gate that shrinks to ``max_corr_dist``), and the RMSE is over the nearest-neighbour distances of the reconstructed points
to the ground-truth cloud (all of them, not only ICP inliers; a random subset of ``max_points`` when larger).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import exp_se3, transform_points


def _subsample(pts: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return pts if len(pts) <= n else pts[rng.choice(len(pts), n, replace=False)]


def estimate_normals(pts: np.ndarray, tree: cKDTree, k: int = 10) -> np.ndarray:
    """Unit normals (N,3) of ``pts`` from the smallest principal axis of their k nearest neighbours."""
    k = min(k, len(pts))
    _, idx = tree.query(pts, k=k)
    nb = tree.data[idx.reshape(len(pts), k)]
    nb = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    _, vec = np.linalg.eigh(cov)
    return vec[:, :, 0]


def icp_point_to_plane(src: np.ndarray, tree: cKDTree, normals: np.ndarray, T_init: np.ndarray,
                       max_corr_dist: float, max_iterations: int = 50, tol: float = 1e-7,
                       min_correspondences: int = 10) -> tuple[np.ndarray, int, float]:
    """Refines T (src -> tree's frame) by Gauss-Newton point-to-plane ICP; returns (T, iterations,
    inlier ratio of the last iteration). Stops early when the update is below ``tol`` (metres / radians) or
    fewer than ``min_correspondences`` pairs remain (T is then the last good estimate)."""
    T = np.asarray(T_init, dtype=np.float64).copy()
    ratio, it = 0.0, 0
    for it in range(1, max_iterations + 1):
        p = transform_points(T, src)
        d, j = tree.query(p, distance_upper_bound=max_corr_dist)
        inl = np.isfinite(d)
        ratio = float(inl.mean())
        if inl.sum() < min_correspondences:
            break
        p, q, n = p[inl], tree.data[j[inl]], normals[j[inl]]
        A = np.hstack([n, np.cross(p, n)])              # twist (v, w): residual n·(p + w×p + v - q)
        b = np.einsum("ij,ij->i", n, q - p)
        xi = np.linalg.lstsq(A, b, rcond=None)[0]
        T = exp_se3(xi) @ T
        if np.linalg.norm(xi) < tol:
            break
    return T, it, ratio


def reconstruction_errors(points, gt_points, T_world_map_init=None, max_corr_dist: float = 0.005,
                          max_points: int = 200000, refine: bool = True, max_iterations: int = 50,
                          coarse_to_fine: tuple[float, ...] = (4.0, 2.0, 1.0), seed: int = 0,
                          workers: int = -1) -> dict:
    """RMSE (mm) of reconstructed ``points`` ((N,3), map frame, metres) against ``gt_points`` ((M,3), world),
    starting from ``T_world_map_init`` (4x4; identity when None) and, when ``refine``, refined by ICP run with
    correspondence gates ``coarse_to_fine`` × ``max_corr_dist`` in turn (up to ``max_iterations`` each).

    Returns {rmse_mm, points (N), gt_points (M), T_world_map_refined (4x4 nested lists), rmse_init_mm (before
    ICP), median_mm, inlier_ratio (share of points within ``max_corr_dist`` after refinement), icp_iterations}.
    ``workers``: threads for the nearest-neighbour queries (-1 = all cores). Cost grows with the GT density
    times the squared error (a kd-tree must rule out every GT point nearer than the found one): ~1M GT points
    at 0.04 mm spacing vs 200k points 0.5 mm off took ~8 s on a loaded 2-core machine; lower ``max_points``
    to go faster (the RMSE of a 50k random subset is within ~1 % of the full one). Non-finite points are
    dropped. Raises ValueError when either cloud is empty."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(gt_points, dtype=np.float64).reshape(-1, 3)
    n_pts, n_gt = len(pts), len(gt)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    gt = gt[np.all(np.isfinite(gt), axis=1)]
    if len(pts) == 0 or len(gt) == 0:
        raise ValueError(f"reconstruction_errors: empty cloud ({len(pts)} reconstructed, "
                         f"{len(gt)} ground-truth points)")
    T0 = np.eye(4) if T_world_map_init is None else np.asarray(T_world_map_init, dtype=np.float64).reshape(4, 4)
    rng = np.random.default_rng(seed)
    full_tree = cKDTree(gt, balanced_tree=False)
    eval_pts = _subsample(pts, max_points, rng)
    d0, _ = full_tree.query(transform_points(T0, eval_pts), workers=workers)
    T, iters = T0, 0
    if refine:
        gt_s = _subsample(gt, max_points, rng)
        tree = full_tree if len(gt_s) == len(gt) else cKDTree(gt_s, balanced_tree=False)
        normals = estimate_normals(gt_s, tree)
        src = _subsample(eval_pts, max_points // 2, rng)
        for f in coarse_to_fine:                        # wide gates first: tolerates a few mm of start error
            T, it, _ = icp_point_to_plane(src, tree, normals, T, f * max_corr_dist, max_iterations=max_iterations)
            iters += it
    d, _ = full_tree.query(transform_points(T, eval_pts), workers=workers)
    return {"rmse_mm": float(np.sqrt(np.mean(d ** 2)) * 1e3), "points": int(n_pts), "gt_points": int(n_gt),
            "T_world_map_refined": T.tolist(), "rmse_init_mm": float(np.sqrt(np.mean(d0 ** 2)) * 1e3),
            "median_mm": float(np.median(d) * 1e3), "inlier_ratio": float(np.mean(d <= max_corr_dist)),
            "icp_iterations": int(iters)}
