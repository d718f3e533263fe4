"""Local image features for the fine stage: ORB (default), AKAZE or SIFT from OpenCV, and ratio-test matching."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Features:
    keypoints: np.ndarray       # (K,2) float32 pixel coordinates (x, y)
    descriptors: np.ndarray     # (K,D) uint8 (binary: ORB/AKAZE) or float32 (SIFT)

    def __len__(self) -> int:
        return len(self.keypoints)


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 mono from (H,W) mono or (H,W,3) RGB."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(img, dtype=np.uint8)


class FeatureExtractor:
    """``extract(image) -> Features``; ``match(query, train) -> (qi, ti)`` with Lowe's ratio test."""

    def __init__(self, kind: str = "orb", num_features: int = 1000, scale_factor: float = 1.2, levels: int = 8,
                 ratio: float = 0.8):
        self.kind = kind
        self.ratio = ratio
        if kind == "orb":
            self._det = cv2.ORB_create(nfeatures=num_features, scaleFactor=scale_factor, nlevels=levels,
                                       fastThreshold=10)
        elif kind == "akaze":
            self._det = cv2.AKAZE_create(threshold=5e-4)
        elif kind == "sift":
            self._det = cv2.SIFT_create(nfeatures=num_features)
        else:
            raise ValueError(f"unknown local feature type {kind!r}")
        self.binary = kind in ("orb", "akaze")
        self.num_features = num_features
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING if self.binary else cv2.NORM_L2)

    @property
    def descriptor_dtype(self):
        return np.uint8 if self.binary else np.float32

    def extract(self, image: np.ndarray, mask: np.ndarray | None = None) -> Features:
        gray = to_gray(image)
        kps, desc = self._det.detectAndCompute(gray, mask)
        if desc is None or not kps:
            width = 32 if self.binary else 128
            return Features(np.zeros((0, 2), np.float32), np.zeros((0, width), self.descriptor_dtype))
        if self.kind == "akaze" and len(kps) > self.num_features:
            order = np.argsort([-k.response for k in kps])[: self.num_features]
            kps, desc = [kps[i] for i in order], desc[order]
        pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
        return Features(pts, np.ascontiguousarray(desc))

    def match(self, query_desc: np.ndarray, train_desc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Indices (qi, ti) and distances of the query descriptors whose best train match passes the ratio test."""
        empty = (np.zeros(0, int), np.zeros(0, int), np.zeros(0, np.float32))
        if len(query_desc) == 0 or len(train_desc) < 2:
            return empty
        knn = self._matcher.knnMatch(query_desc, train_desc, k=2)
        qi, ti, dist = [], [], []
        for m in knn:
            if len(m) == 2 and m[0].distance < self.ratio * m[1].distance:
                qi.append(m[0].queryIdx)
                ti.append(m[0].trainIdx)
                dist.append(m[0].distance)
        if not qi:
            return empty
        return np.array(qi), np.array(ti), np.array(dist, np.float32)


def extractor_from_config(cfg) -> FeatureExtractor:
    return FeatureExtractor(cfg.features, cfg.num_features, cfg.orb_scale_factor, cfg.orb_levels, cfg.ratio_test)
