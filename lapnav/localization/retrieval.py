"""Coarse retrieval: the N map frames nearest to a query in global-descriptor space (exact k-NN)."""
from __future__ import annotations

import numpy as np


class Retriever:
    """Exact nearest neighbours by Euclidean distance of L2-normalised descriptors (= largest dot product)."""

    def __init__(self, database: np.ndarray):
        db = np.asarray(database, np.float32)
        if db.ndim != 2:
            raise ValueError(f"descriptor database must be (F,D), got shape {db.shape}")
        self.database = db

    def __len__(self) -> int:
        return len(self.database)

    def query(self, descriptor: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(indices, distances) of the ``n`` nearest frames, nearest first."""
        q = np.asarray(descriptor, np.float32).reshape(-1)
        if q.shape[0] != self.database.shape[1]:
            raise ValueError(f"descriptor has {q.shape[0]} dims, database {self.database.shape[1]}")
        d2 = np.maximum(np.sum(self.database ** 2, 1) - 2 * self.database @ q + q @ q, 0.0)
        n = min(int(n), len(d2))
        if n <= 0:
            return np.zeros(0, int), np.zeros(0, np.float32)
        idx = np.argpartition(d2, n - 1)[:n] if n < len(d2) else np.arange(len(d2))
        idx = idx[np.argsort(d2[idx], kind="stable")]
        return idx, np.sqrt(d2[idx]).astype(np.float32)
