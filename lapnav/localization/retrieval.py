"""Coarse retrieval: the N map frames nearest to a query in global-descriptor space (exact k-NN)."""
from __future__ import annotations

import cv2
import numpy as np


def rotated_views(image: np.ndarray, rotations: int) -> list[np.ndarray]:
    """The image turned about its centre by k * 360 / rotations degrees (k = 0..rotations-1), borders
    reflected: the map side of roll-invariant retrieval (a laparoscope rolls freely about its axis)."""
    h, w = image.shape[:2]
    out = [image]
    for k in range(1, rotations):
        M = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), 360.0 * k / rotations, 1.0)
        out.append(cv2.warpAffine(image, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101))
    return out


class Retriever:
    """Exact nearest neighbours by Euclidean distance of L2-normalised descriptors (= largest dot product).
    ``database`` is (F,D), or (F,R,D) with R descriptors per frame (e.g. in-plane rotations): a frame's
    distance is then its smallest over the R."""

    def __init__(self, database: np.ndarray):
        db = np.asarray(database, np.float32)
        if db.ndim == 2:
            db = db[:, None]
        if db.ndim != 3:
            raise ValueError(f"descriptor database must be (F,D) or (F,R,D), got shape {db.shape}")
        self.rotations = db.shape[1]
        self.database = np.ascontiguousarray(db.reshape(-1, db.shape[2]))
        self._sqnorm = np.einsum("ij,ij->i", self.database, self.database)

    def __len__(self) -> int:
        return len(self.database) // self.rotations

    def query(self, descriptor: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(indices, distances) of the ``n`` nearest frames, nearest first."""
        q = np.asarray(descriptor, np.float32).reshape(-1)
        if q.shape[0] != self.database.shape[1]:
            raise ValueError(f"descriptor has {q.shape[0]} dims, database {self.database.shape[1]}")
        # einsum, not BLAS: a threaded BLAS gemv took 12 ms instead of 0.4 ms on a busy 2-core machine
        d2 = np.maximum(self._sqnorm - 2 * np.einsum("ij,j->i", self.database, q) + q @ q, 0.0)
        d2 = d2.reshape(-1, self.rotations).min(1)
        n = min(int(n), len(d2))
        if n <= 0:
            return np.zeros(0, int), np.zeros(0, np.float32)
        idx = np.argpartition(d2, n - 1)[:n] if n < len(d2) else np.arange(len(d2))
        idx = idx[np.argsort(d2[idx], kind="stable")]
        return idx, np.sqrt(d2[idx]).astype(np.float32)
