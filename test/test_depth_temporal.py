"""The ``temporal`` depth backend (lapnav.stereo.temporal, issue 29) on a simulated stream with exact ground truth:
the first frame is exactly the sgbm backend's full search, the frames after it are propagated at sgbm's accuracy
and density, a blackout ends the prior and the next lit frame is searched in full, the depth stage's confidence
semantics, and the answer checks (moved too far, occluded) on arrays built for them.

Tolerances: on the procedural 640x512 flights of ``bench/bench_depth.py --flights --stream 60`` the published
RMSE of ``temporal`` was 0.86-1.0x that of ``sgbm`` (docs/figures.md, Depth backend ``temporal``); here 1.05x +
0.02 mm and a density within 0.01 on a few frames of one procedural flight (the real-texture flights, where it
is not as good, are the bench's).
"""

import numpy as np
import pytest

from lapnav.sim import SimConfig
from lapnav.sim.sequence import iter_frames, prepare
from lapnav.stereo.backends import available_backends, get_backend
from lapnav.stereo.config import DepthConfig
from lapnav.stereo.depth import DepthEstimator
from lapnav.stereo.temporal import TemporalBackend, check_answers

# frames 0-5 clean, 6-7 blacked out, 8-9 clean again (the camera keeps moving)
SIM = SimConfig(width=640, height=512, frames=150, motion="follow", seed=2, glitches=("blackout:6:2",))
N = 10


@pytest.fixture(scope="module")
def stream():
    scene, cam, poses, _ = prepare(SIM)
    return cam, list(iter_frames(SIM, scene, cam, poses, indices=range(N)))


@pytest.fixture(scope="module")
def results(stream):
    """(sgbm result, temporal result, temporal frame was a full search) per frame, both estimators fed the stream."""
    cam, frames = stream
    sgbm, temporal = DepthEstimator(DepthConfig()), DepthEstimator(DepthConfig(backend="temporal"))
    out = []
    for fr in frames:
        a = sgbm.compute(fr.left, fr.right, cam)
        b = temporal.compute(fr.left, fr.right, cam)
        out.append((a, b, temporal.backend.last_full))
    return out


def _scores(depth, gt):
    """(RMSE mm over the published ground-truth pixels, density over the ground-truth pixels)."""
    ok = np.isfinite(gt)
    pub = ok & np.isfinite(depth)
    return float(np.sqrt(np.mean((depth[pub] - gt[pub]) ** 2)) * 1e3), float(pub.sum() / max(ok.sum(), 1))


def test_backend_is_registered_and_configured():
    assert "temporal" in available_backends()
    cfg = DepthConfig(backend="temporal", temporal_iterations=1)  # flat names, as in params files
    assert cfg.temporal.temporal_iterations == 1
    assert isinstance(get_backend(cfg), TemporalBackend)
    with pytest.raises(ValueError):
        DepthConfig(temporal_window=6)  # odd windows only
    with pytest.raises(ValueError):
        DepthConfig(temporal_max_fail=1.5)  # its range


def test_first_frame_is_the_sgbm_full_search(results):
    a, b, full = results[0]
    assert full
    np.testing.assert_array_equal(a.disparity, b.disparity)
    np.testing.assert_array_equal(a.confidence, b.confidence)


def test_propagated_frames_as_accurate_as_sgbm(stream, results):
    cam, frames = stream
    propagated = 0
    for fr, (a, b, full) in list(zip(frames, results))[1:6]:
        propagated += not full
        (ra, da), (rb, db) = _scores(a.depth, fr.gt_depth), _scores(b.depth, fr.gt_depth)
        assert rb <= 1.05 * ra + 0.02, (rb, ra)
        assert db >= da - 0.01 and db > 0.9, (db, da)
        gt_disp = cam.fx * cam.baseline / fr.gt_depth
        ok = np.isfinite(b.disparity) & np.isfinite(gt_disp)
        assert np.median(np.abs(b.disparity[ok] - gt_disp[ok])) < 0.1
    assert propagated == 5  # none of them needed the full search


def test_blackout_ends_the_prior(stream, results):
    cam, frames = stream
    for _a, b, _full in results[6:8]:  # black: nothing published
        assert not np.isfinite(b.depth).any()
    assert results[8][2]  # the first lit frame after it: a full search
    assert not results[9][2]  # and the next one propagated again
    r, d = _scores(results[9][1].depth, frames[9].gt_depth)
    ra, da = _scores(results[9][0].depth, frames[9].gt_depth)
    assert r <= 1.05 * ra + 0.02 and d >= da - 0.01, (r, ra, d, da)


def test_reset_searches_in_full(stream):
    cam, frames = stream
    est = DepthEstimator(DepthConfig(backend="temporal"))
    for fr in frames[:2]:
        est.compute(fr.left, fr.right, cam)
    assert not est.backend.last_full
    est.backend.reset()
    est.compute(frames[2].left, frames[2].right, cam)
    assert est.backend.last_full and est.backend.full_frames == 2


def test_reset_during_a_frame_leaves_no_prior(stream):
    """A reset that comes while a frame is matched (depth_node: fusion's lost verdict on another thread) wins over
    that frame's answer: the next frame is searched in full."""
    cam, frames = stream
    est = DepthEstimator(DepthConfig(backend="temporal"))
    b = est.backend
    est.compute(frames[0].left, frames[0].right, cam)
    real = b.sgbm.refine

    def refine_then_reset(d):
        out = real(d)
        b.reset()  # as if from the other thread, before the depth stage's observe
        return out

    b.sgbm.refine = refine_then_reset
    est.compute(frames[1].left, frames[1].right, cam)
    assert not b.last_full
    b.sgbm.refine = real
    est.compute(frames[2].left, frames[2].right, cam)
    assert b.last_full


def test_confidence_semantics(stream):
    cam, frames = stream
    for min_conf in (0.6, 0.85):
        est = DepthEstimator(DepthConfig(backend="temporal", min_confidence=min_conf))
        for fr in frames[:3]:
            r = est.compute(fr.left, fr.right, cam)
        assert not est.backend.last_full
        c = r.confidence
        assert c.dtype == np.float32 and c.shape == frames[0].gt_depth.shape
        assert np.all(np.isfinite(c)) and c.min() >= 0.0 and c.max() <= 1.0
        assert not np.isfinite(r.depth[c < min_conf]).any()  # NaN exactly below min_confidence
        keep = (c >= min_conf) & np.isfinite(r.answered)
        assert np.isfinite(r.depth[keep]).all()
        assert np.array_equal(np.isfinite(r.depth), np.isfinite(r.disparity))


def test_check_answers_flags_moved_and_occluded_pixels():
    w = 100
    d = np.full((3, w), 10.0, np.float32)
    d[:, 50:] = 20.0  # a nearer surface from x = 50: it hides right-image columns 30..40 of the background
    prior = d.copy()
    prior[1, 70] = 17.5  # row 1: this answer moved 2.5 px from its start
    conf = np.ones_like(d)
    conf[2, 80] = 0.0  # row 2: no support there in the last frame
    failed = check_answers(d, prior, conf, band=2.0)
    # background pixels x = 41..49 match right columns 31..39, behind the surface's x - d = 30 (from x = 50)
    expected = np.zeros((3, w), bool)
    expected[:, 41:50] = True
    expected[1, 70] = True
    expected[2, 80] = True
    np.testing.assert_array_equal(failed, expected)
    # x = 40 matches column 30 exactly, where the surface's first pixel does: not beyond it
    assert not failed[0, 40]
