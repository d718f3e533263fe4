"""The model check's texture test over glitter (lapnav.fusion.model_check.texture_peak): a frame whose correlation
with the model falls because of specular highlights, which move with the viewpoint, passes when without them it
peaks at the pose; a misaligned frame, whose correlation the highlights' removal raises too, peaks at a shift
and still fails; a frame misaligned by the outer ring fails whatever its correlation's level. On arrays with
exact truth (a smooth random texture, the model's, at half resolution, and the frame's view of it with sharp
bright spots) and on a simulated flight with instruments."""

from dataclasses import replace

import cv2
import numpy as np
import pytest

from lapnav.evaluation import RunRecord, quality_section
from lapnav.fusion import Fusion, FusionConfig
from lapnav.fusion.image_tracking import centred_ncc, highpass
from lapnav.fusion.model_check import texture_peak
from lapnav.geometry import inv_T
from lapnav.sim import SimConfig, simulate

pytestmark = pytest.mark.usefixtures("one_torch_thread")

W, H = 160, 128  # half resolution of a 320 px working image
CHECKS = FusionConfig().checks


def _texture(rng, shift=(0, 0)):
    """A tissue-like texture (blobs of a few px, 0..1 grey) high-passed as the check does, seen shifted by
    ``shift`` px (a misaligned pose)."""
    g = cv2.GaussianBlur(rng.normal(0.0, 1.0, (H + 20, W + 20)).astype(np.float32), (0, 0), 1.5)
    g = 0.5 + 0.04 * g / g.std()
    dy, dx = shift
    return highpass(g[10 + dy : 10 + dy + H, 10 + dx : 10 + dx + W], CHECKS.check_highpass, 2 * W)


def _glitter(rng, hp, share=0.04):
    """``hp`` with sharp highlights (+0.3 grey, 1-2 px) on ``share`` of the pixels."""
    spots = (rng.random(hp.shape) < share / 4).astype(np.uint8)
    spots = cv2.dilate(spots, np.ones((2, 2), np.uint8)).astype(bool)
    return (hp + np.where(spots, np.float32(0.3), np.float32(0.0))).astype(np.float32)


@pytest.fixture
def model():
    rng = np.random.default_rng(3)
    return rng, _texture(np.random.default_rng(7))


def _samples():
    rr, cc = np.mgrid[4 : H - 4 : 2, 4 : W - 4 : 2]
    return rr.ravel(), cc.ravel()


def test_glitter_at_the_right_pose_passes_by_its_peak(model):
    rng, hm = model
    hf = _glitter(rng, _texture(np.random.default_rng(7)))
    rr, cc = _samples()
    seen = np.ones(hm.shape, bool)
    plain = centred_ncc(hm[rr, cc].astype(float), hf[rr, cc].astype(float))[0]
    peak, side, far = texture_peak(hm, seen, hf, rr, cc, CHECKS, 2 * W)
    assert plain < 0.5, plain  # the highlights dominate: the plain correlation fails a limit of ~0.4-0.5
    assert peak > 0.9 and peak >= side + CHECKS.check_peak_margin, (peak, side)
    assert far < peak + CHECKS.check_peak_reject


@pytest.mark.parametrize("shift", [(0, 1), (1, 1), (0, 2), (2, -1)])
def test_glitter_at_a_wrong_pose_peaks_at_a_shift(model, shift):
    """Misaligned by 1-2 px at half resolution (~0.5-1 mm at the flights' depth): without the highlights the
    correlation at the pose rises, but a shifted model correlates more, so the peak test fails."""
    rng, hm = model
    hf = _glitter(rng, _texture(np.random.default_rng(7), shift))
    rr, cc = _samples()
    peak, side, far = texture_peak(hm, np.ones(hm.shape, bool), hf, rr, cc, CHECKS, 2 * W)
    assert peak < side + CHECKS.check_peak_margin, (shift, peak, side)
    if max(map(abs, shift)) == 2:  # by the outer ring: inconsistent whatever the correlation's level
        assert far >= peak + CHECKS.check_peak_reject, (shift, peak, far)


def test_a_foreign_texture_correlates_nowhere(model):
    rng, hm = model
    hf = _glitter(rng, _texture(np.random.default_rng(11)))
    rr, cc = _samples()
    peak, _side, _far = texture_peak(hm, np.ones(hm.shape, bool), hf, rr, cc, CHECKS, 2 * W)
    assert abs(peak) < 0.1, peak  # below any limit (min_photo_ncc 0.2)


def _every_6th(rise: float):
    """A 320x256 follow flight with two instruments (exact depth, their exact mask) fused every 6th frame, as a
    live graph whose depth stage finishes every 6th camera frame: as the camera moves on, the instruments hide the
    veins in the middle of the view and what is left is the procedural tissue's glittering patch. (results,
    pose errors in mm of the tracked frames)."""
    seq = simulate(SimConfig(width=320, height=256, frames=120, motion="follow", fps=20.0, seed=1, instruments=2))
    cfg = FusionConfig()
    f = Fusion(replace(cfg, checks=replace(cfg.checks, check_highlight_rise=rise)), seq.camera)
    res, err = [], []
    for fr in seq.frames[::6]:
        m = fr.gt_instrument_mask.astype(bool)
        r = f.process(np.where(m, np.nan, fr.gt_depth).astype(np.float32), fr.left, fr.stamp, mask=m)
        res.append(r)
        if r.tracked:
            T = inv_T(fr.gt_pose) @ seq.frames[0].gt_pose @ r.T_map_cam
            err.append(1e3 * np.linalg.norm(T[:3, 3]))
    return res, np.array(err)


def test_a_glittering_patch_is_tracked_through_at_the_right_pose():
    """Without the second opinion (rise 0) the texture check rejects right poses there and the camera is lost;
    with it every frame is tracked, none 0.5 mm off, and a frame that passed by it says so (texture_peak)."""
    res, err = _every_6th(0.0)
    lost = [r.reason for r in res if not r.tracked]
    assert lost and all("texture inconsistent" in why for why in lost), lost
    res, err = _every_6th(FusionConfig().checks.check_highlight_rise)
    assert all(r.tracked for r in res), [r.reason for r in res if not r.tracked]
    assert err.max() < 0.5, err.max()
    peaks = [r.metrics.texture_peak for r in res if np.isfinite(r.metrics.texture_peak)]
    assert peaks and min(peaks) >= FusionConfig().checks.min_photo_ncc, peaks
    rec = RunRecord()  # ... and run-bag's report counts those frames (quality.texture_peak_frames)
    for r in res:
        rec.map_stamps.append(r.stamp)
        rec.est[r.stamp] = r.T_map_cam
        rec.add_segment(r.stamp, r)
    assert quality_section(rec)["texture_peak_frames"] == len(peaks)
