"""Rectified stereo pair -> disparity, confidence and metric depth (what depth_node, fusion and run-bag call).

The disparity search range comes from the camera: d = f·B / Z + (cx_left - cx_right) for depths Z in
[cfg.min_depth, cfg.max_depth] (the cx term is 0 for the usual CALIB_ZERO_DISPARITY rectification; it is
Middlebury's ``doffs`` with the sign flipped).  Depth is metres, float32, NaN where there is no disparity.
With ``cfg.search_track`` an estimator fed a stream narrows that range to the window the last frames saw
(lapnav.stereo.search_window); the first frame of a camera searches the whole range.

``DepthEstimator.compute`` publishes the backend's confidence with the depth-edge band, the exposure and the
photo-consistency checks of lapnav.stereo.confidence (``DepthResult.confidence``, float32 in [0, 1]) and leaves
out (NaN in both disparity and depth) every pixel whose confidence is below ``DepthConfig.min_confidence``;
``DepthResult.answered`` keeps the backend's full answer (before that cut) for evaluation. A backend with a
temporal prior (lapnav.stereo.temporal) hears what was published (``observe(answered, confidence)``) and is
``reset`` before a too-doubtful frame is matched again over the whole range.

After the backend, per frame: the published confidence (its edge distance transform the largest part), the
photo-consistency check, the doubtful-answer cut and the published disparity/depth (one parallel numba pass
each, the float32 steps of the NumPy code they replace); the grey views are made once and the sgbm backend's
de-biasing reads them too. Measured times: docs/figures.md (Depth stage).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from ..camera import StereoCamera
from ..errors import InputError
from ..working_resolution import decimation
from . import parallel
from .backends import DisparityBackend, get_backend
from .confidence import exposure_ok, photo_consistency, published_confidence
from .config import DepthConfig
from .search_window import SearchWindow


@dataclass
class DepthResult:
    disparity: np.ndarray  # (H, W) float32 px, NaN invalid or below cfg.min_confidence
    confidence: np.ndarray  # (H, W) float32 in [0, 1] (backend confidence x depth-edge band; 0 = no answer)
    depth: np.ndarray  # (H, W) float32 metres, NaN where disparity is NaN
    d_min: float  # px: disparity range searched (the tracked window when ``search_track``)
    d_max: float
    ms: float  # wall time of compute(), milliseconds
    answered: np.ndarray | None = None  # (H, W) float32 px: the backend's disparity before the confidence cut


def principal_offset(camera: StereoCamera) -> float:
    """cx_left - cx_right of the rectified projections (px; 0 for zero-disparity rectification)."""
    return float(camera.left.P[0, 2] - camera.right.P[0, 2]) if camera.right is not None else 0.0


def disparity_limits(camera: StereoCamera, min_depth: float, max_depth: float) -> tuple[float, float]:
    """Disparity interval (px) of depths [min_depth, max_depth] m seen by ``camera``."""
    lo, hi = camera.disparity_range(min_depth, max_depth)
    off = principal_offset(camera)
    return max(0.0, lo + off), hi + off


def disparity_to_depth(camera: StereoCamera, disparity: np.ndarray) -> np.ndarray:
    """Metres (float32, NaN invalid) of a disparity map, with the principal-point offset accounted for."""
    off = principal_offset(camera)
    d = np.asarray(disparity, np.float32)
    return camera.disparity_to_depth(d - np.float32(off) if off else d)


def published_depth(
    camera: StereoCamera, answered: np.ndarray, confidence: np.ndarray, min_confidence: float
) -> tuple[np.ndarray, np.ndarray]:
    """(disparity, depth) as published: ``answered`` where ``confidence`` >= ``min_confidence`` (NaN elsewhere)
    and its ``disparity_to_depth``, in one parallel numba pass (the same float32 steps)."""
    d = np.ascontiguousarray(answered, dtype=np.float32)
    disp = np.empty(d.shape, np.float32)
    depth = np.empty(d.shape, np.float32)
    fb = np.float32(camera.fx * camera.baseline)  # as StereoCamera.disparity_to_depth
    off = principal_offset(camera)
    parallel.run(
        _published_depth,
        d,
        np.ascontiguousarray(confidence, dtype=np.float32),
        np.float32(min_confidence),
        min_confidence > 0,
        np.float32(off),
        off != 0,
        fb,
        disp,
        depth,
    )
    return disp, depth


@numba.njit(cache=True, nogil=True, parallel=True)
def _published_depth(d, conf, min_conf, cut, off, shifted, fb, disp, depth):
    h, w = d.shape
    for y in numba.prange(h):
        for x in range(w):
            v = d[y, x]
            if cut and not (conf[y, x] >= min_conf):
                v = np.float32(np.nan)
            disp[y, x] = v
            if shifted:
                v = v - off
            depth[y, x] = fb / v if v > 0 and v - v == 0.0 else np.float32(np.nan)


def cut_doubtful(answered, conf, zncc, min_zncc: float, bounds, eligible: float) -> tuple[int, int]:
    """Confidence 0 (``conf`` in place) for the answers that would be published (``conf`` >= ``eligible``) but
    are doubtful: ``zncc`` (lapnav.stereo.confidence.photo_consistency; None: no check) below ``min_zncc``, or
    ``answered`` at or beyond ``bounds`` (lo, hi) px (SearchWindow.edge_bounds; None: none). Returns (number of
    doubtful answers, number of answers), from one parallel numba pass."""
    lo, hi = bounds if bounds is not None else (-np.inf, np.inf)
    counts = np.zeros((answered.shape[0], 2), np.int64)
    parallel.run(
        _cut_doubtful,
        np.ascontiguousarray(answered, dtype=np.float32),
        conf,
        np.empty((0, 0), np.float32) if zncc is None else np.ascontiguousarray(zncc, dtype=np.float32),
        np.float32(min_zncc),
        np.float32(lo),
        np.float32(hi),
        np.float32(eligible),
        counts,
    )
    n = counts.sum(axis=0)
    return int(n[0]), int(n[1])


@numba.njit(cache=True, nogil=True, parallel=True)
def _cut_doubtful(d, conf, z, min_z, lo, hi, eligible, counts):
    h, w = d.shape
    check_z = z.shape[0] > 0
    for y in numba.prange(h):
        cut = 0
        answers = 0
        for x in range(w):
            v = d[y, x]
            if not (v - v == 0.0):
                continue
            answers += 1
            if conf[y, x] >= eligible and ((check_z and z[y, x] < min_z) or v <= lo or v >= hi):
                conf[y, x] = 0.0
                cut += 1
        counts[y, 0] = cut
        counts[y, 1] = answers


def check_pair(left: np.ndarray, right: np.ndarray, camera: StereoCamera | None = None) -> None:
    """InputError unless ``left``/``right`` are equal-size uint8 RGB (HxWx3) or mono (HxW) images (of the
    camera's size when one is given)."""
    for name, im in (("left", left), ("right", right)):
        if not isinstance(im, np.ndarray):
            raise InputError(f"{name} image is not an array ({type(im).__name__})")
        if not (im.ndim == 2 or (im.ndim == 3 and im.shape[2] == 3)):
            raise InputError(f"{name} image has shape {im.shape}: expected HxW (mono8) or HxWx3 (rgb8)")
        if im.dtype != np.uint8:
            if np.issubdtype(im.dtype, np.floating) and not np.all(np.isfinite(im)):
                raise InputError(f"{name} image has non-finite pixels")
            raise InputError(f"{name} image has dtype {im.dtype}: expected uint8 (rgb8 or mono8)")
        if min(im.shape[:2]) < 8:
            raise InputError(f"{name} image is too small ({im.shape[1]}x{im.shape[0]})")
    if left.shape != right.shape:
        raise InputError(f"left image {left.shape} and right image {right.shape} differ in size or channels")
    if camera is not None and (left.shape[1], left.shape[0]) != (camera.width, camera.height):
        raise InputError(
            f"images are {left.shape[1]}x{left.shape[0]} but the camera_info says {camera.width}x{camera.height}"
        )


class DepthEstimator:
    """Depth of rectified pairs with the backend ``cfg.backend`` (created once, reused across frames)."""

    def __init__(
        self,
        cfg: DepthConfig | None = None,
        backend: DisparityBackend | None = None,
        window: SearchWindow | None = None,
    ):
        """``window``: a search window shared with other estimators of the same stream (several workers);
        by default the estimator has its own when ``cfg.search_track``."""
        self.cfg = cfg or DepthConfig()
        self.backend = backend if backend is not None else get_backend(self.cfg)
        c = self.cfg
        if window is None and c.search_track:
            window = SearchWindow(c.search_margin, c.search_refresh, c.search_edge_share)
        self.window = window if c.search_track else None
        # a backend that matches on colour may still want the grey views this stage makes anyway (sgbm's debias)
        self._takes_grey = bool(getattr(self.backend, "takes_grey", False))
        self._observes = callable(getattr(self.backend, "observe", None))

    def disparity_range(self, camera: StereoCamera) -> tuple[float, float]:
        if not (np.all(np.isfinite(camera.left.P)) and (camera.right is None or np.all(np.isfinite(camera.right.P)))):
            raise InputError("camera_info has non-finite projection values")
        d_min, d_max = disparity_limits(camera, self.cfg.min_depth, self.cfg.max_depth)  # needs the baseline
        if not (np.isfinite(d_min) and np.isfinite(d_max)) or d_max <= max(d_min, 0.0):
            raise InputError(
                f"camera and depth range [{self.cfg.min_depth}, {self.cfg.max_depth}] m give no "
                f"positive disparity range ({d_min:.2f}..{d_max:.2f} px)"
            )
        return d_min, d_max

    def compute(self, left_rect: np.ndarray, right_rect: np.ndarray, camera: StereoCamera) -> DepthResult:
        t0 = time.perf_counter()
        check_pair(left_rect, right_rect, camera)
        k = decimation(camera.width, self.cfg.working_width)
        if k > 1:
            return self._compute_decimated(left_rect, right_rect, camera, k, t0)
        c = self.cfg
        d_min, d_max = self.disparity_range(camera)
        win = self.window.window(d_min, d_max, (camera.width, camera.height, d_min, d_max)) if self.window else None
        lo, hi = (win.lo, win.hi) if win is not None else (d_min, d_max)
        # grey views and the exposure check once per frame (a retry matches the same images again)
        grey = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) if im.ndim == 3 else im for im in (left_rect, right_rect)]
        exposed = exposure_ok(grey[0], c.dark_level, c.bright_level)
        answered, conf, doubtful, n = self._match(left_rect, right_rect, grey, exposed, camera, lo, hi, win)
        doubt = win is not None and self.window.too_doubtful(doubtful, n)
        if doubt and not win.full:
            win = self.window.retry(d_min, d_max)  # a surface beyond the window: this frame again, whole range
            if hasattr(self.backend, "reset"):  # a backend with a temporal prior: a full search this time
                self.backend.reset()
            lo, hi = d_min, d_max
            answered, conf, doubtful, n = self._match(left_rect, right_rect, grey, exposed, camera, lo, hi, win)
            doubt = self.window.too_doubtful(doubtful, n)
        if win is not None:  # the window reads every 2nd row and column
            s = SearchWindow.SAMPLE
            confident = conf[::s, ::s] >= np.float32(max(c.min_confidence, 0.5))
            self.window.update(answered[::s, ::s], confident, doubt, sampled=True)
        if self._observes:  # a backend with a temporal prior learns what was published (lapnav.stereo.temporal)
            self.backend.observe(answered, conf)
        disp, depth = published_depth(camera, answered, conf, c.min_confidence)
        return DepthResult(disp, conf, depth, lo, hi, (time.perf_counter() - t0) * 1e3, answered)

    def _match(self, left, right, grey, exposed, camera: StereoCamera, lo: float, hi: float, win):
        """(answered disparity, published confidence, number of doubtful answers) of a search over [lo, hi] px:
        the backend's answer and confidence with the depth-edge band, the exposure check (``exposed``) and the
        photo-consistency check (on the ``grey`` views) and, for a narrowed window, the answers at its open
        bounds; a doubtful answer (one that would have been published but is not photo-consistent or lies at an
        open bound) gets confidence 0 (both cuts in one pass, ``cut_doubtful``)."""
        c = self.cfg
        if self._takes_grey:
            disp, conf = self.backend.disparity(left, right, lo, hi, grey=grey)
        else:
            disp, conf = self.backend.disparity(left, right, lo, hi)
        answered = np.asarray(disp, np.float32)
        conf = published_confidence(answered, conf, c.edge_jump, c.edge_band, exposed)
        zncc = photo_consistency(grey[0], grey[1], answered) if c.min_zncc > -1 else None
        bounds = None
        if win is not None and not win.full:
            searched = getattr(self.backend, "searched_interval", None)
            bounds = SearchWindow.edge_bounds(win, searched(lo, hi, camera.width) if searched else (lo, hi))
        doubtful, n_answers = cut_doubtful(answered, conf, zncc, c.min_zncc, bounds, max(c.min_confidence, 1e-6))
        return answered, conf, doubtful, n_answers

    def _compute_decimated(self, left, right, camera: StereoCamera, k: int, t0: float) -> DepthResult:
        """Depth of a pair decimated by ``k`` (lapnav.working_resolution), returned at the input's size: each
        k x k block carries its decimated pixel's depth and confidence (nearest), disparity in the input's
        pixels."""
        h, w = left.shape[:2]
        ws, hs = w // k, h // k
        small_cam = camera.resized(ws, hs)
        small_l = cv2.resize(left, (ws, hs), interpolation=cv2.INTER_AREA)
        small_r = cv2.resize(right, (ws, hs), interpolation=cv2.INTER_AREA)
        small = self.compute(small_l, small_r, small_cam)  # k == 1 at the working size

        def up(a):
            return None if a is None else cv2.resize(a, (w, h), interpolation=cv2.INTER_NEAREST)

        sx = np.float32(ws / w)
        ans = up(small.answered)
        return DepthResult(
            up(small.disparity) / sx,
            up(small.confidence),
            up(small.depth),
            small.d_min / sx,
            small.d_max / sx,
            (time.perf_counter() - t0) * 1e3,
            None if ans is None else ans / sx,
        )
