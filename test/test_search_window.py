"""The tracked disparity search window (lapnav.stereo.search_window) and the exposure check, on simulated
flights with exact ground truth: the window follows the scene without losing accuracy, a surface that jumps
beyond it is left out (never answered wrong) and found again on the next frame, black pixels publish nothing."""

import dataclasses

import numpy as np
import pytest

from lapnav.sim import SimConfig
from lapnav.sim.sequence import iter_frames, prepare
from lapnav.stereo.config import DepthConfig
from lapnav.stereo.depth import DepthEstimator
from lapnav.stereo.search_window import SearchWindow

SIM = SimConfig(width=320, height=256, frames=24, motion="zoom_in", seed=3)


@pytest.fixture(scope="module")
def flight():
    scene, cam, poses, _ = prepare(SIM)
    return cam, list(iter_frames(SIM, scene, cam, poses))


def _rmse_mm(depth, gt):
    ok = np.isfinite(depth) & np.isfinite(gt)
    return float(np.sqrt(np.mean((depth[ok] - gt[ok]) ** 2)) * 1e3), float(ok.mean())


def test_window_follows_a_flight_without_losing_accuracy(flight):
    cam, frames = flight
    tracked = DepthEstimator(DepthConfig(search_refresh=10))
    whole = DepthEstimator(DepthConfig(search_track=False))
    errs = []
    for fr in frames:
        a = tracked.compute(fr.left, fr.right, cam)
        b = whole.compute(fr.left, fr.right, cam)
        gt_disp = cam.fx * cam.baseline / fr.gt_depth
        # the window holds the scene (what it searches covers every ground-truth disparity)
        assert a.d_min <= np.nanpercentile(gt_disp, 0.5) and np.nanpercentile(gt_disp, 99.5) <= a.d_max
        errs.append((_rmse_mm(a.depth, fr.gt_depth), _rmse_mm(b.depth, fr.gt_depth)))
    w = tracked.window
    assert w.frames == len(frames)
    assert w.full_frames <= 4  # the first, the refreshes at 10 and 20, at most one reset
    narrowed = [r for r, f in zip(errs, range(len(frames)))]
    (ra, da), (rb, db) = np.mean([e[0] for e in narrowed], 0), np.mean([e[1] for e in narrowed], 0)
    assert ra <= 1.05 * rb + 0.01 and da >= db - 0.01, (ra, rb, da, db)
    span = (tracked.window.last.hi - tracked.window.last.lo) if not tracked.window.last.full else None
    full_span = whole.disparity_range(cam)
    assert span is not None and span < 0.6 * (full_span[1] - full_span[0])


def _with_near_patch(fr, cam, depth_m, box):
    """The frame with a fronto-parallel textured patch at ``depth_m`` pasted over ``box`` (y0, y1, x0, x1) of
    the left image and at its integer disparity in the right one (exact stereo for a fronto-parallel plane)."""
    d = int(round(cam.fx * cam.baseline / depth_m))
    y0, y1, x0, x1 = box
    rng = np.random.default_rng(7)
    tex = np.clip(rng.normal(120, 35, (y1 - y0, x1 - x0, 3)), 0, 255).astype(np.uint8)
    tex = np.repeat(np.repeat(tex[::2, ::2], 2, 0), 2, 1)[: y1 - y0, : x1 - x0]
    left, right, gt = fr.left.copy(), fr.right.copy(), fr.gt_depth.copy()
    left[y0:y1, x0:x1] = tex
    right[y0:y1, x0 - d : x1 - d] = tex
    gt[y0:y1, x0:x1] = cam.fx * cam.baseline / d
    return dataclasses.replace(fr, left=left, right=right, gt_depth=gt), d


def test_surface_beyond_the_window_is_left_out_then_found(flight):
    cam, frames = flight
    est = DepthEstimator(DepthConfig(search_refresh=0))
    for fr in frames[:6]:
        est.compute(fr.left, fr.right, cam)
    assert not est.window.last.full
    # an instrument close to the lens: disparity far above the window
    near, d = _with_near_patch(frames[6], cam, 0.022, (90, 170, 150, 250))
    assert d > est.compute(frames[5].left, frames[5].right, cam).d_max + 10
    res = est.compute(near.left, near.right, cam)
    # the narrowed search could not see the patch; the checks caught it and the frame was matched again over the
    # whole range: the patch is published at its true disparity
    assert est.window.resets == 1 and est.window.last.full and res.d_max > d
    patch = np.zeros(near.gt_depth.shape, bool)
    patch[95:165, 160:245] = True
    gt_disp = cam.fx * cam.baseline / near.gt_depth
    ok = np.isfinite(res.disparity) & patch
    assert ok.sum() > 0.8 * patch.sum()
    assert np.all(np.abs(res.disparity[ok] - gt_disp[ok]) < 1.0)
    assert np.median(np.abs(res.disparity[ok] - gt_disp[ok])) < 0.3
    # what the narrowed search alone answered on the patch: wrong, and left out by the photo-consistency check
    narrow = DepthEstimator(DepthConfig(search_refresh=0, search_edge_share=1.0))
    for fr in frames[:6]:
        narrow.compute(fr.left, fr.right, cam)
    alone = narrow.compute(near.left, near.right, cam)
    assert not narrow.window.last.full and alone.d_max < d
    wrong = np.abs(alone.answered - gt_disp) > 1.0
    assert (wrong & patch).sum() > 0.5 * patch.sum()  # the matcher's answer there is wrong ...
    pub = np.isfinite(alone.disparity) & patch
    assert pub.sum() < 0.15 * patch.sum()  # ... and mostly left out even without the retry


def test_refresh_searches_the_whole_range_every_n_frames(flight):
    cam, frames = flight
    est = DepthEstimator(DepthConfig(search_refresh=4))
    full = []
    for fr in frames[:9]:
        est.compute(fr.left, fr.right, cam)
        full.append(est.window.last.full)
    assert full == [True, False, False, False, True, False, False, False, True]


def test_camera_change_starts_over():
    w = SearchWindow(margin=4, refresh=0, edge_share=0.01)
    d = np.full((40, 40), 30.0, np.float32)
    assert w.window(10, 100, key="a").full
    w.update(d, np.ones(d.shape, bool), False)
    win = w.window(10, 100, key="a")
    assert not win.full and win.lo <= 26 and win.hi >= 34 and win.low_open and win.high_open
    assert w.window(10, 100, key="b").full  # another camera
    w.update(np.full((40, 40), np.nan, np.float32), np.zeros((40, 40), bool), False)
    assert w.window(10, 100, key="b").full  # nothing confident: the whole range again


def test_black_pixels_publish_no_depth(flight):
    cam, frames = flight
    fr = frames[3]
    left, right = fr.left.copy(), fr.right.copy()
    left[:, 200:] = 0  # unlit: right part of both views black
    right[:, 200 - 40 :] = 0
    res = DepthEstimator(DepthConfig()).compute(left, right, cam)
    assert not np.isfinite(res.depth[:, 205:]).any()
    assert np.all(res.confidence[:, 205:] == 0)
    lit = np.isfinite(res.depth[:, 60:190]).mean()
    assert lit > 0.8
    off = DepthEstimator(DepthConfig(dark_level=0, bright_level=255)).compute(left, right, cam)
    # without the check the matcher answers on the black part (the reason for it)
    assert np.isfinite(off.answered[:, 205:]).mean() > 0.2
