"""Depth confidence as the depth stage publishes it: the backend's per-pixel confidence, lowered in a band
around depth edges, and the threshold below which depth is left out (NaN).

Why the edge band: a stereo matcher's window straddles a depth edge there, so the foreground "fattens" over
the background (and occluded background takes the foreground's disparity). On real-texture flights
(``lapnav sim --scene-from ../shared/data/scared_d1k2``) those pixels are under 2 % of the image but carry
most of the squared error (errors of 5-90 mm against ~0.7 mm elsewhere), and neither the matcher's own
uniqueness / left-right checks nor the local disparity spread flags them all. A depth edge is where two
neighbouring disparities differ by more than ``edge_jump`` px; the confidence is scaled by
min(1, distance to the nearest edge pixel / ``edge_band`` px).

Threshold (``DepthConfig.min_confidence``, 0.6), measured with ``bench/bench_depth.py --flights`` on the four
real-texture flights and four procedural ones (README "Figures"): the published depth's RMSE over the ground
truth falls from 0.5 to 0.6 and is flat above, at a density of 0.95-0.99 of the ground-truth pixels. At 0.6
every filled pixel is left out (a filled pixel's confidence is at most ``fill_confidence`` = 0.5), so are
the inner 5 px of the depth-edge band and the left part of the left border band (x < 0.6 x the typical
disparity: mostly out of the right view).
"""
from __future__ import annotations

import cv2
import numpy as np


def edge_factor(disparity: np.ndarray, jump: float, band: float) -> np.ndarray:
    """(H, W) float32 in [0, 1]: min(1, distance (px) to the nearest depth-edge pixel / ``band``). A pixel is
    on a depth edge when it or a 4-neighbour differ by more than ``jump`` px; NaN (no answer) never makes an
    edge. ``band`` <= 0: all ones."""
    d = np.asarray(disparity, np.float32)
    if band <= 0 or d.size == 0:
        return np.ones(d.shape, np.float32)
    with np.errstate(invalid="ignore"):
        gx = np.abs(d[:, 1:] - d[:, :-1]) > jump         # NaN compares False
        gy = np.abs(d[1:, :] - d[:-1, :]) > jump
    edge = np.zeros(d.shape, bool)
    edge[:, 1:] |= gx
    edge[:, :-1] |= gx
    edge[1:, :] |= gy
    edge[:-1, :] |= gy
    if not edge.any():
        return np.ones(d.shape, np.float32)
    dist = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 3)
    return np.minimum(dist * np.float32(1.0 / band), np.float32(1.0)).astype(np.float32)


def published_confidence(disparity: np.ndarray, confidence: np.ndarray, jump: float, band: float) -> np.ndarray:
    """The backend's confidence times ``edge_factor``, clipped to [0, 1], 0 where there is no disparity."""
    c = np.clip(np.nan_to_num(np.asarray(confidence, np.float32), nan=0.0), 0.0, 1.0)
    c = c * edge_factor(disparity, jump, band)
    c[~np.isfinite(disparity)] = 0.0
    return c.astype(np.float32)
