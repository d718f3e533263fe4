"""Classical global descriptors: the distillation teacher (VLAD over dense RootSIFT with a k-means codebook,
PCA-whitened) and a tiny-image baseline.

No pretrained NetVLAD weights are available offline, so the teacher is the aggregated-descriptor method that
NetVLAD makes differentiable (Jegou et al. VLAD, Arandjelovic & Zisserman intra-normalisation, RootSIFT).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from .local_features import to_gray


class DenseSiftVLAD:
    """VLAD of dense RootSIFT (grid ``step`` px, patch ``size`` px on the grey image resized to ``image_size``),
    hard-assigned to a k-means codebook, intra- and power-normalised, then PCA-whitened to ``dim``."""

    def __init__(self, image_size=(320, 256), step: int = 8, size: int = 16, num_clusters: int = 32, dim: int = 256):
        self.image_size, self.step, self.size = tuple(image_size), step, size
        self.num_clusters, self.dim = num_clusters, dim
        self.centroids: np.ndarray | None = None  # (K,128)
        self.pca_mean: np.ndarray | None = None  # (K*128,)
        self.pca_proj: np.ndarray | None = None  # (K*128, dim), whitening included
        self._sift = cv2.SIFT_create()
        w, h = self.image_size
        m = size // 2
        self._kps = [
            cv2.KeyPoint(float(x), float(y), float(size))
            for y in range(m, h - m + 1, step)
            for x in range(m, w - m + 1, step)
        ]

    def local(self, image: np.ndarray) -> np.ndarray:
        """(N,128) dense RootSIFT descriptors."""
        g = cv2.resize(to_gray(image), self.image_size, interpolation=cv2.INTER_AREA)
        _, d = self._sift.compute(g, self._kps)
        d = d.astype(np.float32)
        d /= np.abs(d).sum(1, keepdims=True) + 1e-7
        return np.sqrt(d)

    def fit(self, images, codebook_images: int = 200, max_local: int = 200_000, seed: int = 0) -> np.ndarray:
        """Codebook (k-means on dense RootSIFT of up to ``codebook_images`` images) and PCA-whitening (on the
        VLADs of all ``images``); returns the teacher descriptors of ``images`` (N, dim)."""
        rng = np.random.default_rng(seed)
        images = list(images)
        pick = rng.choice(len(images), min(codebook_images, len(images)), replace=False)
        per = max(1, max_local // len(pick))
        sample = []
        for i in pick:
            d = self.local(images[i])
            sample.append(d[rng.choice(len(d), min(per, len(d)), replace=False)])
        sample = np.concatenate(sample).astype(np.float32)
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-4)
        cv2.setRNGSeed(seed)
        _, _, centers = cv2.kmeans(sample, self.num_clusters, None, crit, 1, cv2.KMEANS_PP_CENTERS)
        self.centroids = centers.astype(np.float32)
        raw = np.stack([self.vlad(im) for im in images])
        self.pca_mean = raw.mean(0)
        _, s, vt = np.linalg.svd(raw - self.pca_mean, full_matrices=False)
        k = min(self.dim, len(s))
        self.pca_proj = (vt[:k].T / (s[:k] / np.sqrt(max(len(raw) - 1, 1)) + 1e-2)).astype(np.float32)
        if k < self.dim:  # fewer training images than dims: pad with zeros
            self.pca_proj = np.hstack([self.pca_proj, np.zeros((raw.shape[1], self.dim - k), np.float32)])
        y = (raw - self.pca_mean) @ self.pca_proj
        return (y / (np.linalg.norm(y, axis=1, keepdims=True) + 1e-7)).astype(np.float32)

    def vlad(self, image: np.ndarray) -> np.ndarray:
        d = self.local(image)
        c = self.centroids
        assign = np.argmin((d**2).sum(1)[:, None] - 2 * d @ c.T + (c**2).sum(1)[None], axis=1)
        onehot = np.zeros((len(d), len(c)), np.float32)
        onehot[np.arange(len(d)), assign] = 1.0
        v = onehot.T @ d - onehot.sum(0)[:, None] * c
        v /= np.linalg.norm(v, axis=1, keepdims=True) + 1e-7
        v = np.sign(v) * np.sqrt(np.abs(v))
        v = v.reshape(-1)
        return v / (np.linalg.norm(v) + 1e-7)

    def describe_one(self, image: np.ndarray) -> np.ndarray:
        if self.centroids is None:
            raise RuntimeError("teacher codebook not fitted")
        y = (self.vlad(image) - self.pca_mean) @ self.pca_proj
        return (y / (np.linalg.norm(y) + 1e-7)).astype(np.float32)

    def describe(self, images) -> np.ndarray:
        if not len(images):
            return np.zeros((0, self.dim), np.float32)
        return np.stack([self.describe_one(im) for im in images])

    def save(self, path: str | Path) -> Path:
        from ..durable import replacing_file  # written beside, fsynced, swapped in

        with replacing_file(path) as tmp:
            self._save(tmp)
        return Path(path)

    def _save(self, path) -> None:
        torch.save(
            {
                "format": "lapnav-vlad-teacher",
                "image_size": list(self.image_size),
                "step": self.step,
                "size": self.size,
                "num_clusters": self.num_clusters,
                "dim": self.dim,
                "centroids": torch.from_numpy(self.centroids),
                "pca_mean": torch.from_numpy(self.pca_mean),
                "pca_proj": torch.from_numpy(self.pca_proj),
            },
            path,
        )

    @classmethod
    def load(cls, path: str | Path) -> DenseSiftVLAD:
        ck = torch.load(path, map_location="cpu", weights_only=True)
        t = cls(tuple(ck["image_size"]), ck["step"], ck["size"], ck["num_clusters"], ck["dim"])
        t.centroids, t.pca_mean, t.pca_proj = (ck[k].numpy() for k in ("centroids", "pca_mean", "pca_proj"))
        return t


class TinyImage:
    """Baseline: the grey image shrunk to ``size``, zero mean, unit norm (Torralba's tiny images)."""

    def __init__(self, size=(20, 16)):
        self.size = tuple(size)
        self.dim = self.size[0] * self.size[1]

    def describe_one(self, image: np.ndarray) -> np.ndarray:
        g = cv2.resize(to_gray(image), self.size, interpolation=cv2.INTER_AREA).astype(np.float32).reshape(-1)
        g -= g.mean()
        return g / (np.linalg.norm(g) + 1e-7)

    def describe(self, images) -> np.ndarray:
        if not len(images):
            return np.zeros((0, self.dim), np.float32)
        return np.stack([self.describe_one(im) for im in images])
