"""Region rules of the instrument mask (lapnav.instruments.mask).

Instruments enter the view through a port outside it, so every instrument region touches the image border (or is
large); a specular highlight on tissue is small and inside the tissue; a pale patch of tissue that passes the
appearance test lies on the tissue surface where the depth is known. ``select_regions`` keeps the connected
candidate regions that fit that. (Console overlays: lapnav.instruments.overlay.)
"""

from __future__ import annotations

import cv2
import numpy as np


def frame_of(dark: np.ndarray) -> np.ndarray:
    """The unlit pixels connected to the image border (a video's black frame, the scope's circular edge, what a
    rectification leaves black), grown by one pixel: the edge of the picture's content (uint8 0/1)."""
    d = dark.astype(np.uint8)
    if not d.any():
        return d
    n, lab, st, _ = cv2.connectedComponentsWithStats(d, connectivity=8)
    h, w = d.shape
    x, y, bw, bh = (st[:, i] for i in range(4))
    border = (x == 0) | (y == 0) | (x + bw == w) | (y + bh == h)
    border[0] = False
    return cv2.dilate(border[lab].astype(np.uint8), np.ones((3, 3), np.uint8))


def select_regions(
    cand: np.ndarray, score: np.ndarray, rho: np.ndarray | None, cfg, dark: np.ndarray | None = None
) -> tuple[np.ndarray, int]:
    """(kept-region map uint8 0/1, number of kept regions) of the candidate map ``cand`` (uint8 0/1, the working
    size). A region is kept when it covers at least ``min_area`` of the image and touches the border (the image's,
    or that of the picture's content: ``dark``, the unlit pixels, where they connect to the image border) or
    covers ``interior_area``; one smaller than ``interior_area`` also needs a mean ``score`` of at least
    ``small_score`` (a small region must be clearly grey: pale wet tissue and dark folds at the picture's edge
    score lower); with ``rho`` (relative nearness, NaN unknown) a region whose depth is known on at least
    ``min_known`` of it and is nearer than the tissue by ``near_level`` on less than ``min_near`` of that is dropped
    (it lies on the tissue), and one nearer on more than half of it is kept wherever it is."""
    h, w = cand.shape
    n, lab, st, _ = cv2.connectedComponentsWithStats(cand, connectivity=8)
    if n <= 1:
        return np.zeros_like(cand), 0
    x, y, bw, bh, area = (st[:, i] for i in range(5))
    border = (x == 0) | (y == 0) | (x + bw == w) | (y + bh == h)
    if dark is not None and dark.any():
        fr = frame_of(dark) > 0
        border |= np.bincount(lab[fr], minlength=n) > 0
    big = area >= cfg.min_area * w * h
    large = area >= cfg.interior_area * w * h
    sel = cand > 0  # the per-region sums over the candidate pixels only
    li = lab[sel]
    mean = np.bincount(li, weights=score[sel], minlength=n) / np.maximum(area, 1)
    clear = large | (mean >= cfg.small_score)
    keep = big & clear & (border | large)
    if rho is not None:
        r = rho[sel]
        known = np.isfinite(r)
        n_known = np.bincount(li[known], minlength=n)
        n_near = np.bincount(li[known][r[known] > cfg.near_level], minlength=n)
        measured = n_known >= cfg.min_known * area
        keep &= ~(measured & (n_near < cfg.min_near * n_known))
        keep |= big & clear & measured & (n_near > 0.5 * n_known)
    keep[0] = False
    return keep[lab].astype(np.uint8), int(keep.sum())
