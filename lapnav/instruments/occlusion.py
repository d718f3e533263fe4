"""Half-occlusion by instruments (issue 28): the tissue that the left camera sees beside an instrument and the
right camera sees only behind it. An instrument nearer the lens than the tissue shifts more between the views
(its disparity is larger), so in the right view it covers tissue that the left view shows: a band beside each
instrument in the left image, as wide as the instrument's disparity minus the tissue's (tens of px for an
instrument near the lens). That tissue has no match in the right image. A matcher answers there all the same,
from the instrument's disparity or its filling, and that wrong depth (~2 mm RMSE on the simulator's flights) was
published as measured; fusion's checks kept it out of the map there (bench/bench_instruments.py).

``right_occluded(right_mask, disparity, left_mask)`` finds the band from the right view's instrument mask and the
tissue's disparity around it: a left pixel at column x with tissue disparity d matches the right pixel x - d; the
pixel is occluded when that falls on an instrument of the right view. d is a smooth local reference of the
tissue's disparity, not the pixel's own answer, which is the wrong one there: a normalised box filter of the
disparity outside the instruments, or, where smaller, the farthest answer in a window to the pixel's left (the
side the band lies on, beyond it: the band's wrong answers are nearer than the tissue), both computed again
without the band the first pass found. The band is found on a grid of about 320 px (WORKING_WIDTH), grown along
the rows by a margin for the reference's error and the rounding, and brought back to the image's size. The
depth stage's answer on the band is no measurement: depth_node and the in-process pipeline publish it as NaN
(confidence 0), whatever ``nan_on_instruments`` says, since it is tissue whose depth is unknown, not an
instrument.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..working_resolution import decimation
from .cues import local_mean

SCALE = 8  # the reference is computed at 1/SCALE of the size: it is smooth
WORKING_WIDTH = 320  # wider images are decimated to about this for the band (its margin covers the rounding)


def _tissue_reference(disparity: np.ndarray, usable: np.ndarray, window: float) -> np.ndarray | None:
    """Local mean of ``disparity`` over the ``usable`` pixels (normalised box filter of ``window`` x the width at
    1/SCALE size, 3x as wide where that holds none), at full size; None without a usable pixel."""
    h, w = disparity.shape
    if not usable.any():
        return None
    size = (max(w // SCALE, 1), max(h // SCALE, 1))
    sub = disparity[::4, ::4][usable[::4, ::4]]  # (the fallback: the median, of a sample)
    fallback = float(np.median(sub if sub.size else disparity[usable]))
    values = np.where(usable, disparity, 0).astype(np.float32)
    return local_mean(values, usable.astype(np.float32), size, max(3, int(round(window * size[0])) | 1), fallback)


def right_occluded(
    right_mask: np.ndarray,
    disparity: np.ndarray,
    left_mask: np.ndarray | None = None,
    margin: int | None = None,
    window: float = 0.1,
) -> np.ndarray:
    """(H, W) bool: the left image's pixels (outside ``left_mask``) whose match in the right image, x - d with d
    the tissue's local disparity, lies on an instrument of the right view. ``right_mask``: the right image's
    instruments (bool, the left image's size); ``disparity``: the depth stage's disparity of the pair (px, x_left -
    x_right, NaN unknown); ``left_mask``: the left image's instruments (bool or None); ``margin``: px the band is
    grown by along the rows (None: 0.5 % of the width, at least 2 px); ``window``: the reference's window, a share of
    the width."""
    rm = np.asarray(right_mask, bool)
    disp = np.asarray(disparity, np.float32)
    if rm.shape != disp.shape or rm.ndim != 2:
        raise ValueError(f"right mask {rm.shape} and disparity {disp.shape} must be one (H, W) size")
    h, w = disp.shape
    lm = np.zeros((h, w), bool) if left_mask is None else np.asarray(left_mask, bool)
    if not rm.any():
        return np.zeros((h, w), bool)
    margin = max(2, int(round(0.005 * w))) if margin is None else int(margin)
    k = decimation(w, WORKING_WIDTH)
    if k > 1:  # on the grid decimated by k (the disparity in its px), the band brought back to the image's size
        size = (max(w // k, 1), max(h // k, 1))
        small = [cv2.resize(m.view(np.uint8), size, interpolation=cv2.INTER_AREA) > 0 for m in (rm, lm)]  # any
        d_small = cv2.resize(disp, size, interpolation=cv2.INTER_NEAREST) / np.float32(k)
        band = _band(small[0], d_small, small[1], -(-margin // k), window, cut=False)  # (cut at full size)
        return (cv2.resize(band.view(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0) & ~lm
    return _band(rm, disp, lm, margin, window)


def _band(rm: np.ndarray, disp: np.ndarray, lm: np.ndarray, margin: int, window: float, cut: bool = True) -> np.ndarray:
    """right_occluded on one grid (``cut``: without the left mask's pixels)."""
    h, w = disp.shape
    usable = np.isfinite(disp) & (disp > 0) & ~lm
    band = np.zeros((h, w), bool)
    rows = np.ascontiguousarray(np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)))
    cols = np.arange(w, dtype=np.float32)[None, :]
    right = rm.view(np.uint8)
    reach = max(3, int(round(window * w)))
    for _ in range(2):  # the second pass: the reference without the band's wrong answers
        ref = _tissue_reference(disp, usable & ~band, window)
        if ref is None:
            return np.zeros((h, w), bool)
        # the band's wrong answers are nearer than the tissue (the instrument's, or between): where the tissue a
        # little to the left (the side the band lies on) is farther than the mean, its disparity is taken
        far = np.where(usable & ~band, disp, np.float32(np.inf)).astype(np.float32)
        left_min = cv2.erode(far, np.ones((1, reach + 1), np.uint8), anchor=(reach, 0), borderType=cv2.BORDER_REPLICATE)
        ref = np.where(np.isfinite(left_min), np.minimum(ref, left_min), ref)
        # the right mask at x - d (nearest; outside the right image: no instrument)
        band = cv2.remap(right, cols - ref, rows, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT) > 0
        if margin > 0:
            band = cv2.dilate(band.view(np.uint8), np.ones((1, 2 * margin + 1), np.uint8)) > 0
        if cut:
            band &= ~lm
    return band
