"""The ``dis`` disparity backend: OpenCV DIS optical flow between the rectified views, checked against a coarse
SGBM prior and refined at full resolution (issue 29: a cheaper depth stage at the published accuracy).

Steps (``DepthConfig.dis``; what each one buys is measured by ``bench/bench_depth.py --flights --backends
sgbm,dis,dis:KEY=VALUE...``):

1. prior (``dis_prior: sgbm``): the ``sgbm`` backend's matcher (the sgbm group's block, penalties, checks, left
   padding) on the pair area-downscaled by ``dis_prior_scale`` over the searched range scaled alike, upsampled
   back (nearest). Its answers say where the views match at all: its holes (left-right check, uniqueness,
   speckles, out of the right view) stay holes, and its depth edges bound the answers (step 5). It costs a
   fraction of the full-resolution SGBM (at scale 2 a quarter of the pixels, half the disparities);
2. DIS optical flow (``cv2.DISOpticalFlow``, preset ``dis_preset`` with the ``dis_*`` overrides) from the left
   to the right grey view; the disparity is minus its horizontal component. Where it lies within
   ``dis_agree_tol`` px of the prior it is kept, elsewhere the prior's answer is (the flow's smoothness drags
   it across depth edges and over occluded bands, where the prior is right); ``dis_agree_tol: 0`` computes no
   flow (the prior refined alone: coarse-to-fine SGBM, candidate (c) of the issue);
3. ``dis_refine_iterations`` Gauss-Newton steps of a dense one-dimensional Lucas-Kanade fit at full resolution
   (zero-mean residual, ``dis_refine_window`` box sums smoothed by a Gaussian of ``dis_refine_sigma`` px, the
   right view resampled bicubically): removes the flow's coarse-scale error and the prior's half-resolution
   staircase;
4. the sgbm backend's refinement (lapnav.stereo.sgbm ``SgbmBackend.refine``): confidence 1/(1 + 3x3 spread),
   edge-aware hole filling (filled pixels at most ``fill_confidence``, below ``min_confidence``), the left border
   band and the bilateral smoothing;
5. the confidence times min(1, distance to the prior's depth edges / ``dis_edge_band``): the refined map is
   smooth across an edge where the prior has a jump, so the depth stage's own edge band (on the published
   disparity) would miss it.

Without a prior (``dis_prior: none``, candidate (a) of the issue) the flow alone answers, with the confidence
1/(1 + 3x3 spread) x (1 - 0.4 |vertical flow| / ``dis_max_vertical``) x (1 - 0.4 x 7x7 disparity range /
``dis_max_range``) (each factor 0.6 at its tolerance: a rectified pair has no vertical flow, and a ramp wider
than the tolerance is a depth edge the flow smoothed over), the left border band, and confidence 0 where the
match falls out of the right view or outside the searched range (a surface beyond a narrowed search window is
then not flagged to lapnav.stereo.search_window: use ``search_track: false`` with it).

The depth stage around it is the same as for ``sgbm`` (lapnav.stereo.depth: search window, published
confidence, exposure and photo-consistency checks, the ``min_confidence`` cut). An initial flow (the previous
frame's, or the prior's) was measured and changes nothing: OpenCV seeds only the coarsest pyramid level with it.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numba
import numpy as np

from ..errors import InputError
from . import parallel
from .backends import register_backend
from .confidence import edge_factor
from .config import DepthConfig
from .filling import fill_holes
from .sgbm import SgbmBackend, answer_confidence, search_range
from .subpixel import median

PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}
MIN_PRIOR_SIZE = 32  # px: a pair whose downscaled prior would be smaller than this is matched at full size
MAX_STEP = 1.0  # px: one Lucas-Kanade step is clipped to this
MIN_TEXTURE = 1.0  # grey levels^2: floor of the mean squared gradient in a refinement window


def make_flow(cfg: DepthConfig) -> cv2.DISOpticalFlow:
    """The DIS optical-flow object of ``cfg`` (preset, then the explicit settings)."""
    f = cv2.DISOpticalFlow_create(PRESETS[cfg.dis_preset])
    f.setFinestScale(int(cfg.dis_finest_scale))
    f.setPatchSize(int(cfg.dis_patch_size))
    f.setPatchStride(int(cfg.dis_patch_stride))
    f.setGradientDescentIterations(int(cfg.dis_gd_iterations))
    f.setVariationalRefinementIterations(int(cfg.dis_vr_iterations))
    return f


class Workspace:
    """Reusable (H, W) float32 buffers of ``refine_lk`` (fresh arrays of this size cost their page faults on
    every frame, about as much as the refinement's arithmetic)."""

    NAMES = ("g", "e", "mean_e", "gg", "ge", "sgg", "sge", "d")

    def __init__(self):
        self.shape: tuple | None = None

    def get(self, shape: tuple[int, int]) -> Workspace:
        if self.shape != shape:
            for n in self.NAMES:
                setattr(self, n, np.empty(shape, np.float32))
            self.shape = shape
        return self


def refine_lk(
    left: np.ndarray,
    right: np.ndarray,
    d: np.ndarray,
    iterations: int,
    window: int,
    sigma: float,
    workspace: Workspace | None = None,
    products=None,
) -> np.ndarray:
    """``d`` (finite, px) after ``iterations`` dense 1-D Lucas-Kanade steps on the grey views (uint8): the right
    view resampled (cubic convolution, OpenCV's a = -0.75) at x - d, the residual made zero-mean over the
    window, the step sum(g e) / sum(g^2) over ``window`` x ``window`` boxes (smoothed by a Gaussian of ``sigma``
    px when > 0), clipped to MAX_STEP. The per-pixel passes are parallel numba loops (rows over numba's
    threads), the window sums OpenCV box and Gaussian filters. ``products(ws)``: fills ``ws.gg`` and ``ws.ge``
    from ``ws.g``, ``ws.e``, ``ws.mean_e`` (default: g^2 and g (e - mean e); lapnav.stereo.temporal weights
    them). Returns a new array, or ``workspace.d``."""
    ws = (workspace or Workspace()).get(left.shape)
    box = (window, window)
    np.copyto(ws.d, d, casting="same_kind")
    L = np.ascontiguousarray(left)
    R = np.ascontiguousarray(right)
    for _ in range(iterations):
        parallel.run(_gradient_residual, L, R, ws.d, ws.g, ws.e)
        cv2.blur(ws.e, box, dst=ws.mean_e)
        if products is None:
            parallel.run(_products, ws.g, ws.e, ws.mean_e, ws.gg, ws.ge)
        else:
            products(ws)
        cv2.blur(ws.gg, box, dst=ws.sgg)
        cv2.blur(ws.ge, box, dst=ws.sge)
        if sigma > 0:
            cv2.GaussianBlur(ws.sgg, (0, 0), sigma, dst=ws.gg)
            cv2.GaussianBlur(ws.sge, (0, 0), sigma, dst=ws.ge)
            sgg, sge = ws.gg, ws.ge
        else:
            sgg, sge = ws.sgg, ws.sge
        parallel.run(_step, sgg, sge, np.float32(MIN_TEXTURE), np.float32(MAX_STEP), ws.d)
    return ws.d


@numba.njit(cache=True, nogil=True, parallel=True)
def _gradient_residual(L, R, d, g, e):
    """Per row: the right row resampled at x - d by cubic convolution (a = -0.75, OpenCV's INTER_CUBIC; samples
    clamped to the row's ends), its central difference ``g`` (one-sided at the ends) and the residual ``e`` =
    resampled - left."""
    h, w = L.shape
    a = np.float32(-0.75)
    one = np.float32(1.0)
    for y in numba.prange(h):
        warped = np.empty(w, np.float32)
        row = R[y]
        for x in range(w):
            xf = np.float32(x) - d[y, x]
            x0 = int(math.floor(xf))
            t = xf - np.float32(x0)
            u = one - t
            t1 = t + one
            w0 = ((a * t1 - np.float32(5.0) * a) * t1 + np.float32(8.0) * a) * t1 - np.float32(4.0) * a
            w1 = ((a + np.float32(2.0)) * t - (a + np.float32(3.0))) * t * t + one
            w2 = ((a + np.float32(2.0)) * u - (a + np.float32(3.0))) * u * u + one
            w3 = one - w0 - w1 - w2
            if x0 >= 1 and x0 + 2 < w:
                v = w0 * row[x0 - 1] + w1 * row[x0] + w2 * row[x0 + 1] + w3 * row[x0 + 2]
            else:
                v = (
                    w0 * row[min(max(x0 - 1, 0), w - 1)]
                    + w1 * row[min(max(x0, 0), w - 1)]
                    + w2 * row[min(max(x0 + 1, 0), w - 1)]
                    + w3 * row[min(max(x0 + 2, 0), w - 1)]
                )
            warped[x] = v
        for x in range(w):
            if 0 < x < w - 1:
                g[y, x] = (warped[x + 1] - warped[x - 1]) * np.float32(0.5)
            elif w > 1:
                g[y, x] = warped[1] - warped[0] if x == 0 else warped[w - 1] - warped[w - 2]
            else:
                g[y, x] = 0.0
            e[y, x] = warped[x] - np.float32(L[y, x])


@numba.njit(cache=True, nogil=True, parallel=True)
def _products(g, e, mean_e, gg, ge):
    h, w = g.shape
    for y in numba.prange(h):
        for x in range(w):
            gg[y, x] = g[y, x] * g[y, x]
            ge[y, x] = g[y, x] * (e[y, x] - mean_e[y, x])


@numba.njit(cache=True, nogil=True, parallel=True)
def _step(sgg, sge, floor, max_step, d):
    """d += clip(sge / max(sgg, floor), -max_step, max_step): R(x - d - s) ~ resampled - g s = left."""
    h, w = d.shape
    for y in numba.prange(h):
        for x in range(w):
            s = sge[y, x] / max(sgg[y, x], floor)
            d[y, x] += min(max(s, -max_step), max_step)


class DisBackend:
    """DisparityBackend of the module doc. One DIS object and one prior matcher per instance (neither is safe to
    share between threads: the depth node makes one estimator per worker)."""

    name = "dis"
    takes_grey = True  # disparity(..., grey=) reuses the caller's grey views

    def __init__(self, cfg: DepthConfig):
        self.cfg = cfg
        self.flow = make_flow(cfg)
        self.prior = None
        if cfg.dis_prior == "sgbm":
            # the prior is matched downscaled by this backend itself (no sgbm_max_width), never de-biased (the
            # refinement replaces it)
            self.prior = SgbmBackend(dataclasses.replace(cfg, sgbm_max_width=0, sgbm_debias=False))
        self._last_scale: int | None = None  # the prior's scale on the last pair (searched_interval reads it)
        self._workspace = Workspace()

    def _scale(self, width: int, height: int) -> int:
        k = int(self.cfg.dis_prior_scale)
        return k if min(width // k, height // k) >= MIN_PRIOR_SIZE else 1

    def searched_interval(self, d_min: float, d_max: float, width: int) -> tuple[float, float]:
        """The disparities (px of the input) a search over [d_min, d_max] really covers: the prior's OpenCV
        range (rounded out to 16 disparities at the prior's scale); the flow alone searches no range."""
        if self.prior is None:
            return d_min, d_max
        k = self._last_scale or int(self.cfg.dis_prior_scale)
        s = (width // k) / width
        lo, num = search_range(d_min * s, d_max * s, width // k)
        return lo / s, (lo + num - 1) / s

    def prior_disparity(self, left: np.ndarray, right: np.ndarray, d_min: float, d_max: float) -> np.ndarray:
        """The prior (step 1): SGBM answers at 1/``dis_prior_scale`` size, upsampled (nearest) to the input's
        size and pixels; NaN where it has none."""
        return self._prior(left, right, d_min, d_max)[0]

    def _prior(self, left, right, d_min: float, d_max: float):
        """(prior at the input's size and pixels, the prior as matched (its own size and pixels), the scale
        between the two: matched px = input px x scale)."""
        h, w = left.shape[:2]
        k = self._last_scale = self._scale(w, h)
        if k == 1:
            d = self.prior.raw_disparity(left, right, d_min, d_max)
            return d, d, 1.0
        size = (w // k, h // k)
        small = [cv2.resize(im, size, interpolation=cv2.INTER_AREA) for im in (left, right)]
        s = size[0] / w
        ds = self.prior.raw_disparity(small[0], small[1], d_min * s, d_max * s)
        return cv2.resize(ds, (w, h), interpolation=cv2.INTER_NEAREST) * np.float32(1.0 / s), ds, s

    def _edge_factor(self, matched: np.ndarray, s: float, shape: tuple[int, int]) -> np.ndarray:
        """Step 5's factor at the input's ``shape``, computed on the prior as matched (edge jump and band in
        the input's pixels, scaled by ``s``) and upsampled (nearest): a quarter of the work at scale 2."""
        c = self.cfg
        f = edge_factor(matched, c.edge_jump * s, c.dis_edge_band * s)
        if f.shape != shape:
            f = cv2.resize(f, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
        return f

    def flow_disparity(self, grey_left: np.ndarray, grey_right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(disparity, vertical flow) px of the DIS flow from the left to the right grey view (step 2)."""
        try:
            flow = self.flow.calc(grey_left, grey_right, None)
        except cv2.error as e:  # a pair smaller than the flow's patches
            lines = str(e).strip().splitlines() or [""]
            raise InputError(
                f"depth backend dis: no flow for a {grey_left.shape[1]}x{grey_left.shape[0]} pair ({lines[-1]})"
            ) from None
        return np.ascontiguousarray(-flow[..., 0]), np.ascontiguousarray(flow[..., 1])

    def disparity(self, left_rect: np.ndarray, right_rect: np.ndarray, d_min: float, d_max: float, grey=None):
        """(disparity, confidence) of the module doc; ``grey``: the pair's grey views when the caller has them."""
        gl, gr = grey if grey is not None else [_grey(im) for im in (left_rect, right_rect)]
        c = self.cfg
        if self.prior is None:
            return self._flow_only(gl, gr, *self.flow_disparity(gl, gr), d_min, d_max)
        d0, matched, s = self._prior(left_rect, right_rect, d_min, d_max)
        holes = ~np.isfinite(d0)
        if c.dis_agree_tol > 0:
            d, _ = self.flow_disparity(gl, gr)
            with np.errstate(invalid="ignore"):
                agree = np.abs(d - d0) <= np.float32(c.dis_agree_tol)  # NaN (no prior) -> False
            d1 = np.where(agree, d, d0)
            stand_in = np.where(holes, d, d1)
        else:  # no flow: the prior alone, refined (coarse-to-fine SGBM)
            d1 = d0
            stand_in = fill_holes(d0).disparity if holes.any() else d0
        if c.dis_refine_iterations > 0:
            d1 = self._refine(gl, gr, stand_in)
            d1[holes] = np.nan
        out, conf = self.prior.refine(d1.astype(np.float32, copy=False))
        if c.dis_edge_band > 0:
            conf *= self._edge_factor(matched, s, conf.shape)
        return out, conf

    def _refine(self, gl, gr, d):
        c = self.cfg
        # a copy: the workspace's buffer is reused by the next frame
        return refine_lk(
            gl, gr, d, c.dis_refine_iterations, c.dis_refine_window, c.dis_refine_sigma, self._workspace
        ).copy()

    def _flow_only(self, gl, gr, d, vertical, d_min: float, d_max: float):
        """``dis_prior: none``: the flow's answers and the confidence of the module doc."""
        c = self.cfg
        h, w = d.shape
        if c.dis_refine_iterations > 0:
            d = self._refine(gl, gr, d)
        xs = np.arange(w, dtype=np.float32)[None, :]
        with np.errstate(invalid="ignore"):
            bad = ~((d >= d_min - 1) & (d <= d_max + 1)) | (xs - d < 0)
        checked = np.where(bad, np.float32(np.nan), d).astype(np.float32)
        conf = answer_confidence(checked)
        if c.dis_max_vertical > 0:
            conf *= np.clip(1.0 - np.abs(vertical) * np.float32(0.4 / c.dis_max_vertical), 0.0, 1.0)
        if c.dis_max_range > 0:
            k = np.ones((7, 7), np.uint8)
            filled = np.nan_to_num(checked, nan=0.0)
            spread = cv2.dilate(filled, k) - cv2.erode(filled, k)
            conf *= np.clip(1.0 - spread * np.float32(0.4 / c.dis_max_range), 0.0, 1.0)
        sub = checked[::4, ::4]
        sub = sub[np.isfinite(sub)]
        if sub.size:  # the left border band, as the sgbm backend's
            d_typ = median(sub)
            band = int(min(w, math.ceil(d_typ)))
            if band > 0:
                conf[:, :band] *= (np.arange(band, dtype=np.float32) / np.float32(d_typ))[None, :]
        conf[bad] = 0.0
        # the flow's own values stay where they are not confident (as the sgbm backend's filled pixels): the
        # photo-consistency windows of their neighbours read them
        return d.astype(np.float32, copy=False), conf.astype(np.float32, copy=False)


def _grey(im: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) if im.ndim == 3 else im


def _dis(cfg: DepthConfig) -> DisBackend:
    return DisBackend(cfg)


register_backend("dis", _dis)
