"""The depth stage's parallel numba passes (lapnav.stereo.parallel) against the NumPy steps they replace, value for
value, and the whole sgbm path at one thread against all of numba's threads (the results must not depend on
the split)."""

import numba
import numpy as np
import pytest

from helpers.stereo import B, F, H, W, box_in_front_of_plane
from lapnav.camera import StereoCamera
from lapnav.stereo.confidence import (
    edge_factor,
    edge_factor_reference,
    published_confidence,
    published_confidence_reference,
)
from lapnav.stereo.config import DepthConfig
from lapnav.stereo.depth import DepthEstimator, cut_doubtful, disparity_to_depth, published_depth
from lapnav.stereo.search_window import EDGE_TOLERANCE, SearchWindow, Window
from lapnav.stereo.subpixel import median


def _maps(rng, shape):
    """A disparity map with steps (depth edges), a ramp, NaN holes and an inf, and a confidence map with NaN,
    values outside [0, 1] and infs."""
    h, w = shape
    d = (30 + 4 * (np.arange(w)[None] >= w // 2) + rng.uniform(-1.2, 1.2, shape)).astype(np.float32)
    d[rng.random(shape) < 0.1] = np.nan
    if h > 3 and w > 3:
        d[1, 2] = np.inf
        d[2:, 1] += np.float32(2.05)  # differences right at the threshold's float32 rounding
    c = rng.uniform(-0.2, 1.2, shape).astype(np.float32)
    c.flat[:: max(1, c.size // 7)] = np.nan
    c.flat[1 :: max(1, c.size // 5)] = np.inf
    return d, c


@pytest.mark.parametrize("shape", [(1, 1), (1, 7), (7, 1), (3, 4), (40, 57), (128, 200)])
def test_edge_and_published_confidence_equal_numpy(shape):
    rng = np.random.default_rng(sum(shape))
    d, c = _maps(rng, shape)
    exposed = rng.random(shape) > 0.1
    for jump, band in ((2.0, 8.0), (2.1, 3.0), (0.7, 8.0), (2.0, 0.0), (100.0, 8.0)):
        a, b = edge_factor(d, jump, band), edge_factor_reference(d, jump, band)
        assert a.dtype == b.dtype == np.float32 and np.array_equal(a, b), (jump, band)
        for ex in (None, exposed):
            a = published_confidence(d, c, jump, band, ex)
            b = published_confidence_reference(d, c, jump, band, ex)
            assert a.dtype == np.float32 and np.array_equal(a, b), (jump, band)
            assert np.all((a >= 0) & (a <= 1)) and np.all(a[~np.isfinite(d)] == 0)


def test_cut_and_published_depth_equal_numpy():
    """The doubtful-answer cut and the published disparity / depth against the NumPy steps depth.py used."""
    rng = np.random.default_rng(5)
    shape = (64, 90)
    d, _ = _maps(rng, shape)
    for off in (0.0, 3.5):
        cam = StereoCamera.rectified(shape[1], shape[0], 80.0, 80.0, 45.0, 32.0, B)
        if off:
            cam.right.P[0, 2] -= off  # cx_left - cx_right = off
        for bounds in (None, (29.3, 33.9), (-np.inf, 33.0)):
            for zncc in (None, rng.uniform(-1, 1, shape).astype(np.float32)):
                conf = rng.uniform(0, 1, shape).astype(np.float32)
                conf[~np.isfinite(d)] = 0.0
                ref = conf.copy()
                eligible = np.float32(0.6)
                n = 0
                if zncc is not None:
                    misfit = (zncc < np.float32(0.3)) & (ref >= eligible)
                    n += int(np.count_nonzero(misfit))
                    ref[misfit] = 0.0
                if bounds is not None:
                    with np.errstate(invalid="ignore"):
                        edge = (d <= bounds[0]) | (d >= bounds[1])
                    edge &= ref >= eligible
                    n += int(np.count_nonzero(edge))
                    ref[edge] = 0.0
                got = cut_doubtful(d, conf, zncc, 0.3, bounds, 0.6)
                assert got == (n, int(np.count_nonzero(np.isfinite(d)))) and np.array_equal(conf, ref)
                for min_conf in (0.0, 0.6):
                    disp, depth = published_depth(cam, d, conf, min_conf)
                    want = np.where(conf >= np.float32(min_conf), d, np.float32(np.nan)) if min_conf else d
                    assert np.array_equal(disp, want, equal_nan=True)
                    assert np.array_equal(depth, disparity_to_depth(cam, want), equal_nan=True)


def test_window_edge_bounds_are_its_edge_pixels():
    d = np.linspace(20, 60, 400, dtype=np.float32).reshape(20, 20)
    d[0, :3] = np.nan
    for low, high in ((True, True), (True, False), (False, True), (False, False)):
        w = Window(30.0, 50.0, low, high, False)
        lo, hi = SearchWindow.edge_bounds(w, (28.0, 51.0))
        with np.errstate(invalid="ignore"):
            mine = (d <= np.float32(lo)) | (d >= np.float32(hi))
        assert np.array_equal(mine, SearchWindow.edge_pixels(w, d, (28.0, 51.0)))
        assert lo == (28.0 + EDGE_TOLERANCE if low else -np.inf)


def test_median_is_np_median():
    rng = np.random.default_rng(9)
    for dtype in (np.float32, np.float64):
        for n in (*range(1, 12), 560, 561, 20480):
            v = rng.normal(40, 9, n).astype(dtype)
            v[: n // 3] = np.round(v[: n // 3])  # ties
            assert median(v) == float(np.median(v)), (dtype, n)


def test_window_learns_the_same_from_a_sampled_frame():
    rng = np.random.default_rng(2)
    d = rng.uniform(20, 60, (64, 80)).astype(np.float32)
    d[rng.random(d.shape) < 0.2] = np.nan
    conf = rng.uniform(0, 1, d.shape).astype(np.float32)
    a, b = SearchWindow(8.0, 30, 0.005), SearchWindow(8.0, 30, 0.005)
    for win in (a, b):
        win.window(0.0, 100.0)  # the first frame searches the whole range
    a.update(d, conf >= 0.5, False)
    s = SearchWindow.SAMPLE
    b.update(d[::s, ::s], conf[::s, ::s] >= 0.5, False, sampled=True)
    wa, wb = a.window(0.0, 100.0), b.window(0.0, 100.0)
    assert not wa.full and (wa.lo, wa.hi) == (wb.lo, wb.hi)


def test_depth_does_not_depend_on_the_thread_count():
    """The whole default path (tracked window: a full-range first frame, then narrowed ones) at one numba
    thread and at all of them: identical disparity, confidence, depth and answers."""
    n = numba.config.NUMBA_NUM_THREADS
    if n < 2:
        pytest.skip("numba has a single thread here (NUMBA_NUM_THREADS=1 or one core)")
    cam = StereoCamera.rectified(W, H, F, F, W / 2, H / 2, B)
    left, right = box_in_front_of_plane(cam)
    runs = []
    before = numba.get_num_threads()
    try:
        for threads in (1, n):
            numba.set_num_threads(threads)
            est = DepthEstimator(DepthConfig())
            runs.append([est.compute(left, right, cam) for _ in range(2)])
    finally:
        numba.set_num_threads(before)
    for a, b in zip(*runs):
        for x, y in ((a.disparity, b.disparity), (a.confidence, b.confidence), (a.depth, b.depth)):
            assert np.array_equal(x, y, equal_nan=True)
        assert np.array_equal(a.answered, b.answered, equal_nan=True) and (a.d_min, a.d_max) == (b.d_min, b.d_max)
    assert np.isfinite(runs[0][1].depth).mean() > 0.5
