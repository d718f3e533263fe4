"""Depth metrics of the paper's Table III (Abs Rel, Sq Rel, RMSE, RMSE log, δ thresholds) plus density.

Depths come in metres (REP 118). Ground truth counts where it is finite and > 0; an estimate counts where it is
finite and > 0. ``density`` is the fraction of ground-truth pixels that have an estimate; every error is over the
pixels that have both. RMSE is reported in millimetres and Sq Rel is computed with depths in millimetres, as in
the paper (Sq Rel = mean(|d*-d|²/d*) is not scale-free: the paper's 0.124 with RMSE 2.959 mm is in mm; the
same errors in metres would read 0.000124). Abs Rel, RMSE log and δ are unit-free. δ_k is the fraction (0..1) of
pixels with max(d/d*, d*/d) < 1.25**k.
"""

from __future__ import annotations

import numpy as np

KEYS = ("abs_rel", "sq_rel", "rmse_mm", "rmse_log", "delta1", "delta2", "delta3", "density")
_MM = 1000.0


def _masks(pred, gt, mask=None):
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"depth shapes differ: prediction {pred.shape}, ground truth {gt.shape}")
    with np.errstate(invalid="ignore"):
        has_gt = np.isfinite(gt) & (gt > 0)
        if mask is not None:
            has_gt &= np.asarray(mask, dtype=bool)
        both = has_gt & np.isfinite(pred) & (pred > 0)
    return pred, gt, has_gt, both


def _sums(pred, gt, mask=None) -> np.ndarray:
    """Sufficient statistics: [n_gt, n, Σ|e|/d*, Σ e²/d* (mm), Σ e² (m²), Σ log², n_δ1, n_δ2, n_δ3]."""
    pred, gt, has_gt, both = _masks(pred, gt, mask)
    d, g = pred[both], gt[both]
    e = d - g
    ratio = np.maximum(d / g, g / d)
    return np.array(
        [
            has_gt.sum(),
            both.sum(),
            np.sum(np.abs(e) / g),
            np.sum((e * _MM) ** 2 / (g * _MM)),
            np.sum(e**2),
            np.sum((np.log(g) - np.log(d)) ** 2),
            np.sum(ratio < 1.25),
            np.sum(ratio < 1.25**2),
            np.sum(ratio < 1.25**3),
        ],
        dtype=np.float64,
    )


def _from_sums(s: np.ndarray) -> dict:
    n_gt, n = s[0], s[1]
    nan = float("nan")
    if n == 0:
        out = {k: nan for k in KEYS}
    else:
        out = {
            "abs_rel": s[2] / n,
            "sq_rel": s[3] / n,
            "rmse_mm": np.sqrt(s[4] / n) * _MM,
            "rmse_log": np.sqrt(s[5] / n),
            "delta1": s[6] / n,
            "delta2": s[7] / n,
            "delta3": s[8] / n,
        }
    out["density"] = (n / n_gt) if n_gt > 0 else nan
    return {k: float(out[k]) for k in KEYS}


def depth_errors(pred, gt, mask=None) -> dict:
    """Table III metrics of one depth map ``pred`` against ``gt`` (both HxW, metres; NaN/0 = none).

    ``mask`` (optional, HxW bool) restricts the ground-truth pixels further (e.g. non-occluded ones).
    Returns {abs_rel, sq_rel, rmse_mm, rmse_log, delta1, delta2, delta3, density}; errors are NaN when no
    pixel has both, density is NaN when there is no ground truth at all.
    """
    return _from_sums(_sums(pred, gt, mask))


class DepthAccumulator:
    """Pools pixels over frames (paper style: one mean over all pixels of all frames, not a mean of means)."""

    def __init__(self):
        self._s = np.zeros(9)
        self.frames = 0

    def add(self, pred, gt, mask=None) -> dict:
        """Adds one frame; returns that frame's own metrics (handy for logs). Frames with no ground-truth
        pixel are not counted."""
        s = _sums(pred, gt, mask)
        if s[0] > 0:
            self._s += s
            self.frames += 1
        return _from_sums(s)

    @property
    def pixels(self) -> int:
        """Number of pixels scored so far (ground truth and estimate both present)."""
        return int(self._s[1])

    def result(self) -> dict | None:
        """Pooled metrics + ``frames``; None when no frame had ground truth (the report section is then null)."""
        if self.frames == 0:
            return None
        out = _from_sums(self._s)
        out["frames"] = self.frames
        return out
