"""Co-visibility of map frames (shared observed map voxels) and clustering of retrieved frames.

Two map frames that observe some of the same 3D points show the same place; the retrieved frames are grouped
into connected components of the graph "shares >= min_shared voxels", and the largest group is tried first
(paper Section II-D, after Sarlin et al. 2018).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def voxel_ids(points: np.ndarray, voxel: float) -> np.ndarray:
    """Dense id (0..V-1) of the voxel of each point (N,3)."""
    if len(points) == 0:
        return np.zeros(0, np.int64)
    keys = np.floor(np.asarray(points, np.float64) / voxel).astype(np.int64)
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    return inv.reshape(-1)


def covisibility_matrix(visible_voxels: list[np.ndarray], num_voxels: int) -> np.ndarray:
    """(F,F) int32: number of voxels seen by both frames (diagonal: voxels seen by the frame)."""
    rows = np.concatenate([np.full(len(v), i) for i, v in enumerate(visible_voxels)] + [np.zeros(0, int)])
    cols = np.concatenate(list(visible_voxels) + [np.zeros(0, int)])
    A = sp.csr_matrix((np.ones(len(rows), np.float32), (rows, cols)), shape=(len(visible_voxels), max(num_voxels, 1)))
    A.data[:] = 1.0  # duplicates summed above: back to 0/1
    return np.asarray((A @ A.T).todense(), dtype=np.int32)


def cluster_frames(retrieved: list[int] | np.ndarray, covis: np.ndarray, min_shared: int) -> list[list[int]]:
    """Connected components of the retrieved frames (kept in retrieval order inside a cluster), largest first;
    equal sizes keep the order of their best-ranked frame."""
    retrieved = [int(i) for i in retrieved]
    n = len(retrieved)
    parent = list(range(n))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a in range(n):
        for b in range(a + 1, n):
            if covis[retrieved[a], retrieved[b]] >= min_shared:
                parent[find(a)] = find(b)
    groups: dict[int, list[int]] = {}
    for a in range(n):
        groups.setdefault(find(a), []).append(a)
    ordered = sorted(groups.values(), key=lambda g: (-len(g), g[0]))
    return [[retrieved[a] for a in g] for g in ordered]
