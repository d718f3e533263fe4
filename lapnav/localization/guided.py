"""Guided matching: with a candidate pose of the query (a PnP solution that did not pass verification, e.g.
too few or too clustered inliers), the cluster's map keypoints are projected into the query and each query
keypoint is matched only among the map keypoints projected near it. The search window replaces most of the
ratio test's work, so many more true matches survive (far or partly overlapping queries), and a wrong
candidate pose finds few descriptor-consistent neighbours.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import inv_T


def guided_matches(q_xy: np.ndarray, q_desc: np.ndarray, map_xyz: np.ndarray, map_desc: np.ndarray,
                   T_map_cam: np.ndarray, K: np.ndarray, width: int, height: int, radius_px: float,
                   ratio: float, binary: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(query keypoint indices, map keypoint indices, descriptor distances) for the keypoints of ONE map
    frame (another frame's view of the same point would fail the ratio test): for each query keypoint, the map keypoint projected
    within ``radius_px`` with the smallest descriptor distance, kept when it beats the second-best candidate by
    ``ratio`` (or is the only one); each map keypoint is used once (its closest query keypoint)."""
    none = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))
    if len(q_xy) == 0 or len(map_xyz) == 0:
        return none
    T = inv_T(np.asarray(T_map_cam, np.float64))
    pc = np.asarray(map_xyz, np.float64) @ T[:3, :3].T + T[:3, 3]
    z = pc[:, 2]
    front = np.flatnonzero(z > 1e-6)
    uv = pc[front, :2] / z[front, None] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    inside = (uv[:, 0] > -radius_px) & (uv[:, 0] < width + radius_px) & (uv[:, 1] > -radius_px) & \
             (uv[:, 1] < height + radius_px)
    front, uv = front[inside], uv[inside]
    if len(front) == 0:
        return none
    cand = cKDTree(uv).query_ball_point(np.asarray(q_xy, np.float64), radius_px)
    counts = np.fromiter((len(c) for c in cand), np.int64, len(cand))
    if counts.sum() == 0:
        return none
    qi = np.repeat(np.arange(len(q_xy)), counts)
    mj = front[np.concatenate([np.asarray(c, np.int64) for c in cand if c])]
    if binary:
        dist = np.unpackbits(np.bitwise_xor(q_desc[qi], map_desc[mj]), axis=1).sum(1).astype(np.float32)
    else:
        dist = np.linalg.norm(np.float32(q_desc[qi]) - np.float32(map_desc[mj]), axis=1)
    # best and second best per query keypoint (pairs are grouped by qi, ascending)
    order = np.lexsort((dist, qi))
    qi, mj, dist = qi[order], mj[order], dist[order]
    first = np.r_[0, np.flatnonzero(np.diff(qi)) + 1]
    has2 = np.r_[np.diff(first), len(qi) - first[-1]] > 1
    second = np.where(has2, dist[np.minimum(first + 1, len(dist) - 1)], np.inf)
    ok = dist[first] < ratio * second
    qi, mj, dist = qi[first[ok]], mj[first[ok]], dist[first[ok]]
    # one query keypoint per map keypoint: the closest in descriptor space
    order = np.lexsort((dist, mj))
    keep = order[np.r_[True, np.diff(mj[order]) != 0]]
    return qi[keep], mj[keep], dist[keep]
