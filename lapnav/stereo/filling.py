"""Edge-aware hole filling of a disparity map (holes = NaN after the matcher's checks).

Holes left by a stereo matcher are of two kinds: occlusions and out-of-view pixels, which belong to the
farther surface (in the left view the occluded band lies on the left of a foreground object, between the
background on its left and the foreground on its right), and weakly textured or specular patches on a smooth
surface.  Along each image row a hole therefore takes

* the linear interpolation of its left and right borders when they agree within ``max_jump`` px (a smooth
  surface runs through the hole), and
* the smaller disparity of the two borders (the background side) when they do not (a depth edge).

A hole touching the image border has one side only and takes it.  Rows without any answer are then filled
the same way along columns, and whatever is still empty takes the nearest answer.  Everything is a few
vectorised passes (no per-pixel Python), a few ms at 640x512.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage


@dataclass
class FillResult:
    disparity: np.ndarray    # (H, W) float32, holes filled (NaN only where fill_max_hole leaves them)
    filled: np.ndarray       # (H, W) bool: pixel was a hole and got a value
    distance: np.ndarray     # (H, W) float32 px: distance of a filled pixel to its nearest answer (0 = answered)


def scanline_fill(d: np.ndarray, max_jump: float) -> np.ndarray:
    """Row-wise fill of the NaNs of ``d`` (see module doc); pixels of rows without an answer stay NaN."""
    h, w = d.shape
    ok = np.isfinite(d)
    out = d.copy()
    ys, xs = np.nonzero(~ok)
    if not len(ys):
        return out
    x = np.arange(w, dtype=np.int32)
    # index of the nearest answer at or left of / at or right of each pixel (-1 / w: none)
    il = np.maximum.accumulate(np.where(ok, x, np.int32(-1)), axis=1)[ys, xs]
    ir = np.minimum.accumulate(np.where(ok, x, np.int32(w))[:, ::-1], axis=1)[:, ::-1][ys, xs]
    has_l, has_r = il >= 0, ir < w
    flat = d.reshape(-1)
    vl = np.where(has_l, flat[ys * w + np.maximum(il, 0)], np.nan)
    vr = np.where(has_r, flat[ys * w + np.minimum(ir, w - 1)], np.nan)
    nl = (xs - il).astype(np.float32)
    nr = (ir - xs).astype(np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        lin = (vl * nr + vr * nl) / (nl + nr)
    smooth = has_l & has_r & (np.abs(vl - vr) <= max_jump)
    out[ys, xs] = np.where(smooth, lin, np.fmin(vl, vr))   # fmin: the one side there is, or the background
    return out


def fill_holes(disparity: np.ndarray, max_jump: float = 1.0, max_hole: int = 0) -> FillResult:
    """Fill the NaN holes of ``disparity`` (H, W, px).  ``max_jump``: px, border difference above which a
    hole is treated as a depth edge (background side wins).  ``max_hole``: px, pixels farther than this from
    any answer stay NaN (0 = fill everything)."""
    d = np.asarray(disparity, dtype=np.float32)
    answered = np.isfinite(d)
    if answered.all() or not answered.any():
        return FillResult(d.copy(), np.zeros(d.shape, bool), np.zeros(d.shape, np.float32))
    out = scanline_fill(d, max_jump)
    if not np.isfinite(out).all():                       # whole rows without an answer: along columns
        out = scanline_fill(out.T, max_jump).T.copy()
    if not np.isfinite(out).all():
        ok = np.isfinite(out)
        idx = ndimage.distance_transform_edt(~ok, return_distances=False, return_indices=True)
        out = out[tuple(idx)]
    dist = cv2.distanceTransform((~answered).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5)
    if max_hole > 0:
        out[dist > max_hole] = np.nan
    filled = ~answered & np.isfinite(out)
    return FillResult(out.astype(np.float32, copy=False), filled, dist)
