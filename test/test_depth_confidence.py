"""Published confidence (depth-edge band, threshold), and the sub-pixel de-biasing of SGBM, on synthetic pairs
of exactly known disparity."""

import dataclasses

import cv2
import numpy as np
import pytest

from helpers.stereo import B, F, H, W, render_plane
from helpers.stereo import plane_texture as _texture
from lapnav.camera import StereoCamera
from lapnav.stereo.confidence import edge_factor, published_confidence
from lapnav.stereo.config import DepthConfig
from lapnav.stereo.depth import DepthEstimator
from lapnav.stereo.evaluation import plain_sgbm_config
from lapnav.stereo.subpixel import (
    _lk_at,
    bias_curve,
    correct,
    correct_reference,
    debias,
    grey,
    grid_answers,
    lk_grid,
    lk_grid_reference,
    residual_field,
)


@pytest.fixture(scope="module")
def cam():
    return StereoCamera.rectified(W, H, F, F, W / 2, H / 2, B)


def test_edge_factor_is_the_distance_to_a_depth_edge():
    d = np.full((20, 60), 10.0, np.float32)
    d[:, 30:] = 20.0  # an edge between columns 29 and 30
    d[:, 45:] += np.linspace(0, 1, 15, dtype=np.float32)[None]  # a smooth ramp is no edge
    f = edge_factor(d, jump=2.0, band=8.0)
    assert np.all(f[:, 29] == 0) and np.all(f[:, 30] == 0)
    assert f[5, 25] == pytest.approx(4 / 8, abs=0.05) and f[5, 34] == pytest.approx(4 / 8, abs=0.05)
    assert np.all(f[:, :21] == 1) and np.all(f[:, 39:] == 1)
    d[3, 10] = np.nan  # a hole is no edge
    assert edge_factor(d, 2.0, 8.0)[3, 5] == 1
    assert np.all(edge_factor(d, 2.0, 0.0) == 1)
    c = published_confidence(d, np.full(d.shape, 0.9, np.float32), 2.0, 8.0)
    assert c[3, 10] == 0 and c[5, 5] == pytest.approx(0.9) and c[5, 29] == 0 and c.dtype == np.float32


def test_published_depth_is_the_confident_part(cam):
    left, right, gt = render_plane(cam, (0.3, 0.1, 1), 0.07, _texture(21))
    res = DepthEstimator(DepthConfig()).compute(left, right, cam)
    ok = np.isfinite(res.depth)
    assert np.array_equal(ok, np.isfinite(res.disparity))
    assert np.array_equal(ok, res.confidence >= DepthConfig().min_confidence)
    assert np.all((res.confidence >= 0) & (res.confidence <= 1))
    assert np.isfinite(res.answered).mean() > 0.98 and 0.9 < ok.mean() < np.isfinite(res.answered).mean()
    off = DepthEstimator(DepthConfig(min_confidence=0.0)).compute(left, right, cam)
    assert np.isfinite(off.depth).mean() == pytest.approx(np.isfinite(res.answered).mean())
    gd = cam.fx * B / gt
    err_pub = np.abs(res.disparity - gd)[ok]
    err_out = np.abs(res.answered - gd)[~ok & np.isfinite(res.answered)]
    assert err_out.mean() > 2 * err_pub.mean()  # what is left out is the bad part


def _samples(grid_pass, L, R, d, step, r):
    """(matcher answers, LK estimates) of the usable samples of a grid pass, in row-major order."""
    grid = grid_pass(L, R, d, step, r, 2, 4.0, 0.5)
    ok = ~np.isnan(grid)
    return grid_answers(d, grid, step, r)[ok], grid[ok]


def test_debias_compiled_matches_reference(cam):
    left, right, _ = render_plane(cam, (0.2, -0.1, 1), 0.08, _texture(22))
    d = np.ascontiguousarray(DepthEstimator(plain_sgbm_config()).compute(left, right, cam).disparity, np.float32)
    L, R = grey(left), grey(right)
    a, b = _samples(lk_grid, L, R, d, 3, 3)
    ar, br = _samples(lk_grid_reference, L, R, d, 3, 3)
    assert len(a) == len(ar) > 1000  # the same samples in the same order
    assert np.array_equal(a, ar) and np.allclose(b, br, atol=1e-9)
    # the parallel grid pass keeps exactly the samples (and values) of a serial sweep over rows, then columns
    rw = np.empty((7, 9))
    serial = [
        (d[y, x], v)
        for y in range(3, H - 3, 3)
        for x in range(3, W - 3, 3)
        if np.isfinite(d[y, x]) and np.isfinite(v := _lk_at(L, R, y, x, d[y, x], 3, 2, 4.0, 0.5, rw))
    ]
    assert np.array_equal(a, [s[0] for s in serial]) and np.array_equal(b, [s[1] for s in serial])
    g5, g5r = lk_grid(L, R, d, 5, 3, 2), lk_grid_reference(L, R, d, 5, 3, 2)  # the default grid
    assert np.array_equal(np.isnan(g5), np.isnan(g5r)) and np.isfinite(g5).sum() > 1000
    assert np.allclose(g5, g5r, atol=1e-9, equal_nan=True)
    c = bias_curve(ar, br, 16)
    assert np.allclose(correct(d, c), correct_reference(d, c), atol=1e-5, equal_nan=True)
    d1, c1 = debias(left, right, d)
    d2, c2 = debias(left, right, d, compiled=False)
    assert np.allclose(c1, c2, atol=1e-9) and np.allclose(d1, d2, atol=1e-5, equal_nan=True)
    d1, _ = debias(left, right, d, field_sigma=1.0)
    d2, _ = debias(left, right, d, field_sigma=1.0, compiled=False)
    assert np.allclose(d1, d2, atol=1e-5, equal_nan=True)


@pytest.mark.parametrize("normal,dist", [((0.35, -0.2, 1), 0.06), ((-0.5, 0.1, 1), 0.09), ((0.1, 0.6, 1), 0.07)])
def test_debias_removes_pixel_locking(cam, normal, dist):
    """Slanted planes sweep every sub-pixel fraction: plain SGBM locks to integers; the de-biased answer has
    a clearly smaller disparity error, with no ground truth used."""
    left, right, gt = render_plane(cam, normal, dist, _texture(23))
    d = DepthEstimator(plain_sgbm_config()).compute(left, right, cam).disparity
    gd = cam.fx * B / gt
    fixed, curve = debias(left, right, d)
    ok = np.isfinite(d)
    rms = lambda x: float(np.sqrt(np.mean(x[ok] ** 2)))  # noqa: E731
    assert rms(fixed - gd) < 0.85 * rms(d - gd), (rms(fixed - gd), rms(d - gd))
    assert np.abs(curve).max() > 0.03  # there was a lock to remove
    assert np.array_equal(np.isfinite(fixed), ok)


def test_plain_sgbm_config_is_plain():
    c = plain_sgbm_config()
    assert c.min_confidence == 0 and c.edge_band == 0 and not c.sgbm_debias and not c.sgbm_fill_holes
    assert dataclasses.replace(DepthConfig(), backend="sgbm").sgbm_debias


def test_debias_refresh_reuses_the_last_curve(cam):
    """debias_refresh N: the bias curve is calibrated on every N-th frame and the frames in between are
    corrected with it (1, the default: every frame calibrates its own)."""
    from lapnav.stereo.sgbm import SgbmBackend

    maps = []
    for k, normal in enumerate(((0.35, -0.2, 1), (-0.5, 0.1, 1), (0.1, 0.6, 1), (0.2, 0.2, 1))):
        left, right, _ = render_plane(cam, normal, 0.07, _texture(30 + k))
        maps.append((left, right, DepthEstimator(plain_sgbm_config()).compute(left, right, cam).disparity))
    field = DepthConfig().debias_field  # a frame corrected with an earlier curve gets no residual field (no samples)
    own = [debias(lf, rt, d, field_sigma=field) for lf, rt, d in maps]  # each frame's own curve
    assert not np.allclose(own[0][1], own[1][1])
    every = SgbmBackend(DepthConfig())
    assert all(np.array_equal(every.debiased((lf, rt), d), o[0], equal_nan=True) for (lf, rt, d), o in zip(maps, own))
    third = SgbmBackend(DepthConfig(debias_refresh=3))
    got = [third.debiased((lf, rt), d) for lf, rt, d in maps]
    want = [own[0][0], correct(maps[1][2], own[0][1]), correct(maps[2][2], own[0][1]), own[3][0]]
    assert all(np.array_equal(g, w, equal_nan=True) for g, w in zip(got, want))
    with pytest.raises(ValueError):
        DepthConfig(debias_refresh=0)


def _misaligned(right: np.ndarray, dy: float) -> np.ndarray:
    """The right view moved down by ``dy`` px (a vertical rectification error), bicubic."""
    h, w = right.shape[:2]
    xs = np.broadcast_to(np.arange(w, dtype=np.float32)[None], (h, w))
    ys = np.ascontiguousarray(np.broadcast_to(np.arange(h, dtype=np.float32)[:, None] - np.float32(dy), (h, w)))
    return cv2.remap(right, np.ascontiguousarray(xs), ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)


@pytest.mark.parametrize("normal", [(0.35, -0.2, 1), (-0.5, 0.1, 1), (0.1, 0.6, 1)])
def test_residual_field_removes_what_the_curve_leaves(cam, normal):
    """On slanted planes of exact disparity the curve leaves a smooth error; the residual field (the samples'
    remaining difference, smoothed) removes most of it: measured EPE 0.082-0.090 px with the curve, 0.060-0.064
    with the field. With the views 0.3 px apart vertically, the samples' coupling correction matters: 0.070-0.074
    against 0.077-0.080 without it."""
    left, right, gt = render_plane(cam, normal, 0.07, _texture(30))
    gd = cam.fx * B / gt
    for dy, gain in ((0.0, 0.8), (0.3, 0.85)):
        r2 = _misaligned(right, dy) if dy else right
        d = DepthEstimator(plain_sgbm_config()).compute(left, r2, cam).disparity
        L, R = grey(left), grey(r2)
        grid = lk_grid(L, R, np.ascontiguousarray(d, np.float32), 5, 3, 2)
        ok = ~np.isnan(grid)
        curve = correct(d, bias_curve(grid_answers(d, grid, 5, 3)[ok], grid[ok], 16))
        m = np.isfinite(curve) & np.isfinite(gd)
        epe = {"curve": np.abs(curve - gd)[m].mean()}
        for decouple in (True, False):
            epe[decouple] = np.abs(curve - residual_field(L, curve, grid, 5, 3, 1.0, decouple) - gd)[m].mean()
        assert epe[True] < gain * epe["curve"], epe
        if dy:
            assert epe[True] < 0.96 * epe[False], epe
        full, _ = debias(left, r2, d, field_sigma=1.0)  # the same through debias
        assert np.allclose(full, curve - residual_field(L, curve, grid, 5, 3, 1.0), atol=1e-5, equal_nan=True)


def test_residual_field_on_real_texture(shared_data):
    """Real tissue texture (a flight over the scared_d1k2 keyframe, exact depth): the published depth with the
    residual field against the curve alone. Measured over 60 frames of the follow flight: RMSE 0.423 against
    0.555 mm, mean disparity error -0.045 px -> ~0; the map's RMSE 0.176 against 0.241 mm (bench_fusion)."""
    from lapnav.sim import SimConfig, simulate

    seq = simulate(
        SimConfig(width=640, height=512, frames=3, motion="follow", scene_from=str(shared_data / "scared_d1k2"))
    )
    fb = seq.camera.fx * seq.camera.baseline
    err = {}
    for field in (1.0, 0.0):
        est = DepthEstimator(DepthConfig(debias_field=field))
        sq, bias = [], []
        for f in seq.frames:
            depth = est.compute(f.left, f.right, seq.camera).depth
            ok = np.isfinite(depth) & np.isfinite(f.gt_depth)
            sq.append(np.mean((depth[ok] - f.gt_depth[ok]) ** 2))
            bias.append(np.mean(fb / depth[ok] - fb / f.gt_depth[ok]))
        err[field] = (np.sqrt(np.mean(sq)), np.mean(bias))
    assert err[1.0][0] < 0.85 * err[0.0][0], err
    assert abs(err[1.0][1]) < 0.5 * abs(err[0.0][1]), err
