"""The ``temporal`` disparity backend: the previous frame's disparity refined on the new pair, checked against a
coarse full search, and a full search where that fails (issue 29: a cheaper depth stage at the published accuracy).

Consecutive frames of a laparoscope stream see nearly the same disparity at the same pixel: the camera moves a
fraction of a millimetre per frame and the disparity field is smooth, so the last frame's disparity at a pixel
is within a pixel of the new one, except at depth edges that moved and on surfaces that came into view. Per frame
(``DepthConfig.temporal``):

1. full search (the ``sgbm`` backend, exactly: search window, padding, de-biasing, fill, confidence) on the
   first frame, after ``reset`` (the depth stage calls it before matching a too-doubtful frame again over the
   whole range; depth_node while fusion_node's lapnav/tracking says lost), after a change of the image size,
   on every ``temporal_refresh``-th frame, and whenever the last frame left too little to start from (under
   ``MIN_PRIOR`` of its pixels with a published confidence > 0: a blackout, a covered lens);
2. otherwise the prior: the last frame's disparity (as the depth stage published it: ``observe``; its NaN holes
   filled) at the same pixel, extrapolated by the change between the last two frames (``temporal_velocity``:
   averaged over ``VELOCITY_WINDOW`` px, at most ``temporal_band``: a zoom changes every disparity). No camera
   pose is used (the depth stage has none of this frame);
3. a coarse full search (``temporal_check_scale`` 2: the sgbm matcher on the pair area-downscaled by 2, over the
   searched range, upsampled: ~1/8 of the full matching): where the prior differs from its answer by more than
   ``temporal_agree_tol`` px (a moved depth edge, a new surface) the fit starts from whichever of the two has
   the smaller 5x5 grey SAD (``temporal_pick``: the coarse search fattens depth edges by its half-size block;
   unlit pixels take the coarse answer); with ``temporal_coarse_holes`` the coarse search's holes (its
   left-right, uniqueness or speckle check failed) are holes of the answer too;
4. ``temporal_iterations`` Gauss-Newton steps of the dense one-dimensional Lucas-Kanade fit of the dis backend
   (lapnav.stereo.dis.refine_lk: cubic resampling of the right view, zero-mean residual, ``temporal_window``
   boxes smoothed by ``temporal_sigma``; each step moves an answer by at most 1 px), each pixel's residual
   Huber-weighted (``temporal_huber`` grey levels: a specular highlight, which the two views see at different
   places, would otherwise pull the fit off the surface and the error grow from frame to frame). More steps
   are worse: the dense fit converges slowly and its fixed point is less accurate than the de-biased full
   search it starts from;
5. an answer fails where it moved more than ``temporal_band`` px from its start, where its match in the right
   view is hidden behind a nearer surface (``check_answers``: its right-image column lies more than
   ``temporal_occlusion_tol`` px beyond the smallest right-image column of the pixels to its right), where the
   last frame published nothing there (confidence 0: an edge, a doubtful answer) and where its window is
   textureless (``temporal_min_texture``); more than ``temporal_max_fail`` of the lit pixels failed and the frame
   is searched in full (step 1) instead. Failed answers are holes; unlit and saturated pixels (the exposure
   check's) take the column-wise fill of their lit neighbours (no row fill across other surfaces, which would
   make depth edges, and so an edge band, along the tissue's border); ``temporal_fail_coarse``: a failed answer
   takes the coarse answer instead (off: better on one real-texture flight, worse on another);
6. the sgbm backend's refinement of the answers (lapnav.stereo.sgbm ``SgbmBackend.refine``): confidence
   1/(1 + 3x3 spread), edge-aware hole filling (filled pixels at most ``fill_confidence``, below
   ``min_confidence``), the left border band, the bilateral smoothing. The depth stage then applies the same
   published confidence as for sgbm (depth-edge band, exposure, photo-consistency, min_confidence), and tells
   the backend what it published (``observe``).

The backend keeps per-stream state: one instance per stream and per worker (depth_node makes one estimator per
worker; with ``workers: 2`` each sees every other frame, so its prior is two frames old). Measured figures:
docs/figures.md (Depth backend ``temporal``, issue 29).
"""

from __future__ import annotations

import dataclasses
import threading

import cv2
import numba
import numpy as np

from . import parallel
from .backends import register_backend
from .confidence import exposure_ok
from .config import DepthConfig
from .dis import Workspace, refine_lk
from .filling import scanline_fill
from .sgbm import SgbmBackend

MIN_PRIOR = 0.2  # share of the frame the last frame must have published for it to be a prior
VELOCITY_WINDOW = 15  # px: the disparity change from frame to frame is averaged over this square


@numba.njit(cache=True, nogil=True, parallel=True)
def _check(d, prior, prior_conf, band, tol, out):
    """``out`` <- True where the refined answer ``d`` fails (module step 5): NaN, further than ``band`` from
    ``prior`` (the fit's start), a prior without support (``prior_conf`` <= 0), or occluded: scanning each row
    right to left, its right-image column x - d lies more than ``tol`` px right of the smallest right-image
    column of the pixels to its right (a nearer surface hides its match)."""
    h, w = d.shape
    for y in numba.prange(h):
        m = np.float32(np.inf)
        for x in range(w - 1, -1, -1):
            v = d[y, x]
            bad = not (v - v == 0.0)
            if not bad:
                xr = np.float32(x) - v
                bad = abs(v - prior[y, x]) > band or prior_conf[y, x] <= 0.0 or xr > m + tol
                if xr < m:
                    m = xr
            out[y, x] = bad


def check_answers(d, prior, prior_conf, band: float, tol: float = 0.0) -> np.ndarray:
    """(H, W) bool: the refined answers that fail (module step 5), one parallel numba pass."""
    out = np.empty(d.shape, np.bool_)
    parallel.run(
        _check,
        np.ascontiguousarray(d, dtype=np.float32),
        np.ascontiguousarray(prior, dtype=np.float32),
        np.ascontiguousarray(prior_conf, dtype=np.float32),
        np.float32(band),
        np.float32(tol),
        out,
    )
    return out


@numba.njit(cache=True, nogil=True, parallel=True)
def _robust_products(g, e, mean_e, c, gg, ge):
    """gg <- w g^2, ge <- w g (e - mean_e) with the Huber weight w = min(1, c / |e - mean_e|): a pixel whose
    residual is far off its window's (a specular highlight, which the two views see at different places) pulls
    the fit less."""
    h, w = g.shape
    for y in numba.prange(h):
        for x in range(w):
            r = e[y, x] - mean_e[y, x]
            a = abs(r)
            wt = np.float32(1.0) if a <= c else c / a
            gg[y, x] = wt * g[y, x] * g[y, x]
            ge[y, x] = wt * g[y, x] * r


def robust_refine(left, right, d, iterations: int, window: int, sigma: float, huber: float, ws: Workspace):
    """lapnav.stereo.dis.refine_lk with the Huber weight of ``_robust_products`` (``huber`` grey levels; <= 0:
    refine_lk itself). Returns ``ws.d``."""
    if huber <= 0:
        return refine_lk(left, right, d, iterations, window, sigma, ws)
    c = np.float32(huber)

    def products(w):
        parallel.run(_robust_products, w.g, w.e, w.mean_e, c, w.gg, w.ge)

    return refine_lk(left, right, d, iterations, window, sigma, ws, products=products)


@numba.njit(cache=True, nogil=True, parallel=True)
def _pick(L, R, prior, coarse, off, r, out):
    """``out`` <- ``prior``; where ``off``: ``coarse`` unless the prior's (2r+1)^2 grey SAD (the right view
    linearly interpolated at x - d) is smaller than the coarse answer's."""
    h, w = L.shape
    for y in numba.prange(h):
        for x in range(w):
            out[y, x] = prior[y, x]
            if not off[y, x]:
                continue
            costs = np.zeros(2, np.float32)
            for k in range(2):
                c = prior[y, x] if k == 0 else coarse[y, x]
                for yy in range(max(y - r, 0), min(y + r + 1, h)):
                    for xx in range(max(x - r, 0), min(x + r + 1, w)):
                        xf = min(max(np.float32(xx) - c, np.float32(0.0)), np.float32(w - 1))
                        x0 = int(xf)
                        x1 = min(x0 + 1, w - 1)
                        t = xf - np.float32(x0)
                        v = (np.float32(1.0) - t) * np.float32(R[yy, x0]) + t * np.float32(R[yy, x1])
                        costs[k] += abs(v - np.float32(L[yy, xx]))
            if costs[1] <= costs[0]:
                out[y, x] = coarse[y, x]


def pick_start(left, right, prior, coarse, off, radius: int = 2) -> np.ndarray:
    """The fit's start (module step 3): ``prior``, and where ``off`` (prior and coarse answer disagree) the one
    of the two whose 5x5 SAD is smaller (one parallel numba pass over the disagreeing pixels)."""
    out = np.empty_like(prior)
    parallel.run(
        _pick,
        np.ascontiguousarray(left),
        np.ascontiguousarray(right),
        np.ascontiguousarray(prior, dtype=np.float32),
        np.ascontiguousarray(coarse, dtype=np.float32),
        np.ascontiguousarray(off),
        radius,
        out,
    )
    return out


_warmed = False


def warm_kernels() -> None:
    """Compile (or load from numba's cache) this module's kernels on a tiny pair, once per process: a backend is
    made before the stream starts (depth_node's warm-up runs one frame, a full search), so the first propagated
    frame does not pay the compilation."""
    global _warmed
    if _warmed:
        return
    rng = np.random.default_rng(0)
    grey = [rng.integers(0, 255, (16, 24), dtype=np.uint8) for _ in range(2)]
    d = np.full((16, 24), 2.0, np.float32)
    fitted = robust_refine(grey[0], grey[1], d, 1, 3, 1.0, 1.0, Workspace()).copy()
    check_answers(fitted, d, np.ones_like(d), 2.0)
    pick_start(grey[0], grey[1], d, d + 1.0, np.ones(d.shape, bool))
    scanline_fill(np.where(d > 0, np.nan, d).astype(np.float32), 1.0)
    _warmed = True


class TemporalBackend:
    """DisparityBackend of the module doc, with per-stream state (not safe to share between threads)."""

    name = "temporal"
    takes_grey = True

    def __init__(self, cfg: DepthConfig):
        self.cfg = cfg
        self.sgbm = SgbmBackend(cfg)  # the full search: exactly the sgbm backend
        warm_kernels()
        self.coarse = None  # the coarse full search of every frame (module step 3)
        if cfg.temporal_check_scale > 1:
            from .dis import DisBackend

            self.coarse = DisBackend(
                dataclasses.replace(cfg, dis_prior="sgbm", dis_prior_scale=cfg.temporal_check_scale, dis_agree_tol=0)
            )
        self._prior: np.ndarray | None = None  # last frame's disparity (finite)
        self._prior_conf: np.ndarray | None = None
        self._velocity: np.ndarray | None = None  # px per frame: last frame's disparity minus the one before
        self._before: np.ndarray | None = None  # the prior of the frame before the last
        self._observed = -1  # the frame (count) observe last heard of
        self._generation = 0  # reset() counts up; a frame's answer becomes the prior only in its own generation
        self._frame_generation = 0
        self._key = None
        self._since_full = 0
        self._workspace = Workspace()
        self._lock = threading.Lock()
        self.frames = 0  # statistics
        self.full_frames = 0
        self.fallbacks = 0  # full searches forced by too many failed answers
        self.last_failed = 0.0  # share of the last temporal frame's answers that failed
        self.last_full = False

    def reset(self) -> None:
        """Drop the prior: the next pair is searched in full."""
        with self._lock:
            self._prior = self._prior_conf = self._velocity = self._before = None
            self._generation += 1  # a frame under way when this came (another thread) leaves no prior either

    def searched_interval(self, d_min: float, d_max: float, width: int) -> tuple[float, float]:
        return self.sgbm.searched_interval(d_min, d_max, width)

    def disparity(self, left_rect, right_rect, d_min: float, d_max: float, grey=None):
        c = self.cfg
        views = grey if grey is not None else [_grey(im) for im in (left_rect, right_rect)]
        key = left_rect.shape
        self.frames += 1
        with self._lock:
            self._frame_generation = self._generation
            prior, prior_conf, velocity = self._prior, self._prior_conf, self._velocity
            if key != self._key:
                self._key, prior = key, None
                self._before = None
        due = c.temporal_refresh > 0 and self._since_full + 1 >= c.temporal_refresh
        out = None
        if prior is not None and not due:
            if velocity is not None:
                prior = prior + velocity
            out = self._propagate(left_rect, right_rect, views, prior, prior_conf, d_min, d_max)
            if out is None:
                self.fallbacks += 1
        self.last_full = out is None
        if out is None:
            out = self.sgbm.disparity(left_rect, right_rect, d_min, d_max, grey=grey)
            self.full_frames += 1
            self._since_full = 0
        else:
            self._since_full += 1
        d, conf = out
        self.observe(d, conf)  # until the depth stage says what it published
        return d, conf

    def observe(self, disparity: np.ndarray, confidence: np.ndarray) -> None:
        """The next frame's prior: ``disparity`` (this frame's answer, NaN filled with its median) where
        ``confidence`` > 0 (the published confidence: DepthEstimator calls this after its checks); too little
        of it (MIN_PRIOR) and the next frame is searched in full."""
        sub_d, sub_c = disparity[::4, ::4], confidence[::4, ::4]
        usable = sub_d[np.isfinite(sub_d) & (sub_c > 0)]
        with self._lock:
            if self._frame_generation != self._generation:  # reset while this frame was matched
                return
            if usable.size >= MIN_PRIOR * sub_d.size:
                prior = np.array(disparity, np.float32)
                holes = ~np.isfinite(prior)
                if holes.any():
                    prior[holes] = np.float32(np.median(usable))
                if self._observed != self.frames:  # the first word on this frame: the last one becomes the one before
                    self._before, self._observed = self._prior, self.frames
                last = self._before
                self._velocity = None
                if self.cfg.temporal_velocity and last is not None and last.shape == prior.shape:
                    # the change since the frame before, smoothed (its noise and depth edges averaged out) and
                    # clipped: the next frame's disparity is extrapolated by it (a zoom changes every disparity)
                    v = cv2.blur(prior - last, (VELOCITY_WINDOW, VELOCITY_WINDOW))
                    band = np.float32(self.cfg.temporal_band)
                    self._velocity = np.clip(v, -band, band, out=v)
                self._prior, self._prior_conf = prior, confidence
            else:
                self._prior = self._prior_conf = self._velocity = self._before = None

    def _propagate(self, left, right, views, prior, prior_conf, d_min: float, d_max: float):
        """(disparity, confidence) refined from ``prior`` (module steps 2-5), None when too much of it failed."""
        c = self.cfg
        gl, gr = views
        exposed = exposure_ok(gl, c.dark_level, c.bright_level)  # unlit or saturated pixels say nothing
        start, coarse = prior, None
        if self.coarse is not None:
            coarse = self.coarse.prior_disparity(left, right, d_min, d_max)
            with np.errstate(invalid="ignore"):
                off = ~(np.abs(coarse - prior) <= np.float32(c.temporal_agree_tol)) & np.isfinite(coarse)
            if c.temporal_pick:  # (lit pixels only: in the dark the two are as good, the cheaper is the coarse)
                start = pick_start(gl, gr, prior, coarse, off & exposed)
                start = np.where(off & ~exposed, coarse, start)
            else:
                start = np.where(off, coarse, prior)
            self.last_replaced = float(off.mean())

        d = robust_refine(
            gl, gr, start, c.temporal_iterations, c.temporal_window, c.temporal_sigma, c.temporal_huber, self._workspace
        ).copy()
        failed = check_answers(d, start, prior_conf, c.temporal_band, c.temporal_occlusion_tol)
        share = float(np.count_nonzero(failed & exposed)) / max(int(np.count_nonzero(exposed)), 1)
        self.last_failed = share
        self.last_failed_mask = failed
        if share > c.temporal_max_fail:
            return None
        # the unlit / saturated pixels keep their prior (what the full search answered there, or the tissue's
        # disparity before it went dark): a hole there would be filled from the rows' other surfaces and make
        # depth edges (and so an edge band) along the tissue's border that the full search does not make
        unlit = ~exposed
        if unlit.any():
            d[unlit] = np.nan
            d = np.ascontiguousarray(scanline_fill(np.ascontiguousarray(d.T), c.fill_max_jump).T)
            d[unlit & ~np.isfinite(d)] = prior[unlit & ~np.isfinite(d)]
        holes = failed & exposed
        if coarse is not None and c.temporal_coarse_holes:  # not counted as failed: the full search has them too
            holes |= ~np.isfinite(coarse)
        if c.temporal_min_texture > 0:  # the fit's window sums of the squared gradient (its last step's)
            holes |= (self._workspace.gg if c.temporal_sigma > 0 else self._workspace.sgg) < c.temporal_min_texture
        d[holes] = np.nan
        if coarse is not None and c.temporal_fail_coarse:  # a failed fit takes the coarse answer (if any)
            take = failed & exposed & np.isfinite(coarse)
            d[take] = coarse[take]
        return self.sgbm.refine(d)


def _grey(im):
    return cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) if im.ndim == 3 else im


def _temporal(cfg: DepthConfig) -> TemporalBackend:
    return TemporalBackend(cfg)


register_backend("temporal", _temporal)
