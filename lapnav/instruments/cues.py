"""The per-pixel cues of the instrument mask (lapnav.instruments.mask): appearance and nearness.

Appearance: an instrument is grey (shaft, metal: red, green and blue alike) where tissue is red, pink or yellow;
``instrument_score`` maps each pixel's saturation (max - min over max + ``dark_offset``) to [0, 1] with a
threshold that falls with the brightness (tissue whitened by wet reflection keeps some saturation, bright metal
keeps almost none), times a ramp that rules out unlit black. A specular highlight (saturated white) says nothing by
itself: each highlight blob takes the mean score of the ring of pixels around it, so a highlight on tissue is
tissue and one on metal is metal.

Nearness: the relative nearness ``rho = q / q_tissue - 1`` of each pixel, where q is the inverse depth (or the
disparity, any scale) and q_tissue that of the tissue around it: the model's rendered depth where given, else the
tissue-looking pixels' mean inverse depth in a window (normalised convolution, two window sizes). Scale-free:
disparity and inverse depth give the same rho.
"""

from __future__ import annotations

import cv2
import numpy as np

_RING = np.ones((5, 5), np.uint8)


def value_min(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(max, min) over the colour channels of an HxWx3 image, as float32 (cv2: faster than a NumPy axis reduction;
    on a uint8 image before the conversion, which gives the same values)."""
    c0, c1, c2 = cv2.split(rgb)
    V, m = cv2.max(cv2.max(c0, c1), c2), cv2.min(cv2.min(c0, c1), c2)
    return V.astype(np.float32, copy=False), m.astype(np.float32, copy=False)


def saturation(V: np.ndarray, m: np.ndarray, cfg) -> np.ndarray:
    """(max - min) / (max + dark_offset): dark pixels count as grey."""
    return (V - m) / (V + np.float32(cfg.dark_offset))


def sat_factor(V: np.ndarray, m: np.ndarray, cfg) -> float:
    """How much the saturation thresholds shrink for this image: its median saturation over the lit pixels (the
    tissue, most of any view) / ``tissue_sat_ref``, within [``min_sat_factor``, 1] (1 = a usual image)."""
    sub_v, sub_m = V[::2, ::2], m[::2, ::2]
    lit = sub_v > np.float32(cfg.dark_level + cfg.dark_ramp)
    if lit.sum() < 100 or cfg.tissue_sat_ref <= 0:
        return 1.0
    med = float(np.median(saturation(sub_v[lit], sub_m[lit], cfg)))
    return float(np.clip(med / cfg.tissue_sat_ref, cfg.min_sat_factor, 1.0))


def greyness(V: np.ndarray, m: np.ndarray, cfg, factor: float = 1.0) -> np.ndarray:
    """Per-pixel appearance score in [0, 1] from the channel max ``V`` and min ``m`` (grey levels, float32): 1 =
    grey and lit (instrument-like), 0 = saturated (tissue) or unlit. ``factor`` scales the saturation thresholds
    (:func:`sat_factor`). Works on arrays of any shape."""
    sat = saturation(V, m, cfg)
    t = np.clip((V - np.float32(cfg.value_mid)) / np.float32(max(cfg.value_bright - cfg.value_mid, 1e-3)), 0, 1)
    s50 = np.float32(factor) * (np.float32(cfg.sat_dark) + np.float32(cfg.sat_bright - cfg.sat_dark) * t)
    grey = np.clip(0.5 + (s50 - sat) / np.float32(2 * cfg.sat_ramp * factor), 0, 1)
    lit = np.clip((V - np.float32(cfg.dark_level)) / np.float32(max(cfg.dark_ramp, 1e-3)), 0, 1)
    return (grey * lit).astype(np.float32)


def instrument_score(small: np.ndarray, cfg) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(appearance score, channel max, channel min, saturation factor) of an HxWx3 image (uint8 or float32) at
    the working size. Specular pixels (max >= ``specular_level``) take the mean score of the 2-px ring around
    their blob."""
    V, m = value_min(small)
    factor = sat_factor(V, m, cfg)
    a = greyness(V, m, cfg, factor)
    spec = (V >= np.float32(cfg.specular_level)).astype(np.uint8)
    at = cv2.findNonZero(spec)  # (the few highlight pixels as coordinates: faster than full-size masks)
    if at is not None:
        n, lab = cv2.connectedComponents(spec, connectivity=8)
        ring = cv2.dilate(lab.astype(np.float32), _RING).astype(np.int32)  # label of a neighbouring blob
        around = cv2.findNonZero(((ring > 0) & (spec == 0)).view(np.uint8))  # (None: the image is one highlight)
        rx, ry = (np.zeros(0, np.int32),) * 2 if around is None else around.reshape(-1, 2).T
        rl = ring[ry, rx]
        num = np.bincount(rl, weights=a[ry, rx], minlength=n)
        den = np.bincount(rl, minlength=n)
        val = np.where(den > 0, num / np.maximum(den, 1), 0.0).astype(np.float32)
        xs, ys = at.reshape(-1, 2).T
        a[ys, xs] = val[lab[ys, xs]]
    return a, V, m, factor


def local_mean(values: np.ndarray, weight: np.ndarray, size: tuple[int, int], win: int, fallback: float) -> np.ndarray:
    """A smooth local mean of ``values`` (float32, 0 where ``weight`` is 0) over the pixels of ``weight`` (float32
    0/1): normalised box filters at ``size`` (W, H), a window of 3 x ``win`` cells, then ``win`` where that holds
    >= 5 % weight, ``fallback`` where neither does; bilinearly upsampled to the values' size."""
    h, w = values.shape
    num0 = cv2.resize(values, size, interpolation=cv2.INTER_AREA)
    den0 = cv2.resize(weight, size, interpolation=cv2.INTER_AREA)
    local = np.full(den0.shape, np.float32(fallback), np.float32)
    for s in (3 * win, win):  # the wide window, then the narrow one where it holds enough
        num, den = cv2.blur(num0, (s, s)), cv2.blur(den0, (s, s))
        local = np.where(den > 0.05, num / np.maximum(den, 1e-6), local)
    return cv2.resize(local, (w, h), interpolation=cv2.INTER_LINEAR)


def relative_nearness(q: np.ndarray, tissue: np.ndarray, window: int, q_model: np.ndarray | None = None) -> np.ndarray:
    """rho = q / q_tissue - 1 (NaN where q is unknown). ``q``: inverse depth or disparity (any scale, NaN or <= 0
    unknown); ``tissue``: bool, the pixels that look like tissue (the reference is made of them only);
    ``q_model``: the model's inverse depth in the same units (NaN unknown), the reference where known. The local
    reference is smooth: it is computed at half the size and upsampled."""
    valid = np.isfinite(q) & (q > 0)
    w = (valid & tissue).astype(np.float32)
    qw = np.where(w > 0, q, 0).astype(np.float32)
    ref = None
    if q_model is not None:
        ref = np.where(np.isfinite(q_model) & (q_model > 0), q_model, np.nan).astype(np.float32)
    if (ref is None or not np.isfinite(ref).all()) and w.any():
        h, wd = q.shape
        size = (max(wd // 2, 1), max(h // 2, 1))
        local = local_mean(qw, w, size, max(3, (window // 2) | 1), float(np.median(qw[w > 0])))
        ref = local if ref is None else np.where(np.isfinite(ref), ref, local)
    if ref is None:
        return np.full(q.shape, np.nan, np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(valid & np.isfinite(ref), q / ref - 1, np.nan).astype(np.float32)


def model_scale(q: np.ndarray, inv_model: np.ndarray, tissue: np.ndarray) -> float | None:
    """The factor s with q = s / model_depth on the tissue (median ratio; None with < 50 common tissue pixels):
    makes a rendered depth comparable with a disparity of any resolution."""
    both = np.isfinite(q) & (q > 0) & np.isfinite(inv_model) & (inv_model > 0) & tissue
    if both.sum() < 50:
        return None
    return float(np.median(q[both] / inv_model[both]))
