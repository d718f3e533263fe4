"""Disparity end-point error and bad-pixel rates (stereo-benchmark style), optionally after nearest fill.

Ground truth counts where it is finite, > 0 and inside ``valid_mask`` (e.g. non-occluded pixels). An estimate
counts where it is finite and > 0. With ``fill=None`` errors are over the ground-truth pixels that have an
estimate ("EPE where the method answers"); with ``fill="nearest"`` every hole of the estimate is first filled
with the value of the nearest pixel that has one (Euclidean distance transform) and errors are over all
ground-truth pixels ("EPE over all GT pixels after nearest fill"). ``density`` is always the fraction of
ground-truth pixels with an estimate before filling. ``badN`` is the fraction (0..1) of scored pixels with
|error| > N px.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

KEYS = ("epe", "bad1", "bad2", "bad3", "density")


def nearest_fill(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Copy of ``values`` whose invalid pixels take the value of the nearest valid pixel."""
    if valid.all() or not valid.any():
        return values.copy()
    idx = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
    return values[tuple(idx)]


def disparity_errors(pred, gt, valid_mask=None, fill: str | None = "nearest") -> dict:
    """{epe, bad1, bad2, bad3, density} of disparity ``pred`` against ``gt`` (HxW, pixels)."""
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"disparity shapes differ: prediction {pred.shape}, ground truth {gt.shape}")
    if fill not in (None, "nearest"):
        raise ValueError(f"fill must be 'nearest' or None, got {fill!r}")
    with np.errstate(invalid="ignore"):
        has_gt = np.isfinite(gt) & (gt > 0)
        has_pred = np.isfinite(pred) & (pred > 0)
    if valid_mask is not None:
        has_gt &= np.asarray(valid_mask, dtype=bool)
    n_gt = int(has_gt.sum())
    nan = float("nan")
    if n_gt == 0:
        return {k: nan for k in KEYS}
    density = float((has_gt & has_pred).sum() / n_gt)
    if fill == "nearest":
        if not has_pred.any():
            return {"epe": nan, "bad1": nan, "bad2": nan, "bad3": nan, "density": density}
        scored = has_gt
        err = np.abs(nearest_fill(pred, has_pred)[scored] - gt[scored])
    else:
        scored = has_gt & has_pred
        if not scored.any():
            return {"epe": nan, "bad1": nan, "bad2": nan, "bad3": nan, "density": density}
        err = np.abs(pred[scored] - gt[scored])
    return {
        "epe": float(err.mean()),
        "bad1": float(np.mean(err > 1)),
        "bad2": float(np.mean(err > 2)),
        "bad3": float(np.mean(err > 3)),
        "density": density,
    }
