"""The CPU instrument mask (lapnav.instruments): IoU against the simulator's exact masks on two flights (floors
below what bench/bench_instrument_mask.py measures on other seeds), no mask on a flight without instruments (its
specular highlights included), the region rules on synthetic images (a highlight inside tissue, a grey patch
lying on the tissue surface, a grey bar from the border), disparity and depth alike, console overlays, the
config's validation and bad input; ms bounded loosely. ROS-free."""

from __future__ import annotations

import numpy as np
import pytest

from lapnav.errors import InputError
from lapnav.instruments import InstrumentMaskConfig, InstrumentMasker
from lapnav.sim import SimConfig, simulate
from lapnav.stereo.config import DepthConfig
from lapnav.stereo.depth import DepthEstimator

# 640x512: the working grid is 320 px wide, so the upsampling and the edge refinement are exercised
FLIGHT = dict(width=640, height=512, frames=6, seed=5, instrument_seed=5)


def _iou(mask, gt):
    return np.count_nonzero(mask & gt) / max(np.count_nonzero(mask | gt), 1)


def _flight_scores(seq):
    est, masker = DepthEstimator(DepthConfig()), InstrumentMasker()
    out = []
    for fr in seq.frames[::2]:
        disp = est.compute(fr.left, fr.right, seq.camera).disparity
        r = masker.compute(fr.left, disp, seq.camera)
        assert r.mask.shape == fr.left.shape[:2] and r.mask.dtype == bool and r.geometry
        assert r.score.dtype == np.float32 and 0 <= r.score.min() and r.score.max() <= 1
        mono = masker.compute(fr.left)
        # depth_node's full mask starts from its arrival mask's appearance stage: the very same answer
        again = masker.compute(fr.left, disp, seq.camera, appearance=mono.appearance)
        assert np.array_equal(again.mask, r.mask) and np.array_equal(again.score, r.score)
        out.append((_iou(r.mask, fr.gt_instrument_mask), _iou(mono.mask, fr.gt_instrument_mask)))
    return np.array(out)


def test_iou_procedural_flight():
    """bench_instrument_mask (seeds 3-4, 2026-12-24): every setting's mean IoU >= 0.980, its 10th percentile >=
    0.971 (stereo and mono alike); the floors 0.93 (mean) and 0.88 (every frame) leave room for other seeds."""
    seq = simulate(SimConfig(**FLIGHT, motion="follow", instruments=2))
    s = _flight_scores(seq)
    assert s[:, 0].mean() >= 0.93 and s[:, 0].min() >= 0.88, s
    assert s[:, 1].mean() >= 0.93 and s[:, 1].min() >= 0.88, s


def test_iou_real_texture_large_instruments(shared_data):
    seq = simulate(
        SimConfig(
            **FLIGHT,
            motion="zoom_in",
            instruments=3,
            instrument_coverage=0.3,
            scene_from=str(shared_data / "scared_d1k2"),
        )
    )
    s = _flight_scores(seq)
    assert s[:, 0].mean() >= 0.93 and s[:, 0].min() >= 0.88, s


def test_clean_flight_no_mask():
    """No instrument: (almost) nothing masked, none of the wet tissue's specular highlights."""
    seq = simulate(SimConfig(**{**FLIGHT, "frames": 4}, motion="zoom_in", specular=1.5))
    est, masker = DepthEstimator(DepthConfig()), InstrumentMasker()
    ms = []
    for fr in seq.frames[::2]:
        bright = fr.left.max(axis=2) >= 235
        assert bright.sum() > 50  # the flight has highlights
        for disp in (None, est.compute(fr.left, fr.right, seq.camera).disparity):
            r = masker.compute(fr.left, disp, seq.camera)
            ms.append(r.ms)
            assert r.mask.mean() <= 0.002 and not (r.mask & bright).any()
    assert np.median(ms) < 60  # bench: ~5 ms on a 2-core machine; loose for a loaded CI


def _tissue(h=256, w=320, seed=0):
    """Red-pink textured tissue, RGB uint8."""
    rng = np.random.default_rng(seed)
    base = np.array([170, 70, 80], np.float32)
    tex = rng.normal(0, 8, (h, w, 1)).astype(np.float32)
    return np.clip(base + tex * np.array([1.0, 0.5, 0.5], np.float32), 0, 255).astype(np.uint8)


def test_region_rules_synthetic():
    img = _tissue()
    img[100:106, 150:158] = 250  # a specular highlight inside the tissue
    img[0:5, 40:46] = 250  # a small one at the border
    img[180:200, 200:320] = (110, 110, 115)  # a grey bar from the right border: an instrument
    r = InstrumentMasker().compute(img)
    bar = np.zeros(img.shape[:2], bool)
    bar[180:200, 200:320] = True
    assert _iou(r.mask, bar) > 0.95
    assert not r.mask[95:111, 145:163].any() and not r.mask[0:8, 36:50].any()
    assert r.regions == 1


def test_geometry_drops_grey_patch_on_the_tissue():
    """A grey patch from the border that lies on the tissue surface (flat disparity) is dropped; the same patch
    nearer than the tissue is kept; a depth map (m) says the same as the disparity (px)."""
    img = _tissue()
    img[0:60, 100:160] = (150, 140, 140)  # pale, instrument-like
    masker = InstrumentMasker()
    patch = np.zeros(img.shape[:2], bool)
    patch[0:60, 100:160] = True
    assert _iou(masker.compute(img).mask, patch) > 0.9  # appearance alone takes it
    flat = np.full(img.shape[:2], 30.0, np.float32)
    assert not masker.compute(img, flat).mask.any()
    # known on a third of it only, at the tissue's disparity (a shaft nearer than the search window: the matcher
    # carries the tissue over its few textured pixels): not enough to say it lies on the tissue, kept
    sparse = flat.copy()
    sparse[0:60, 100:160][np.arange(60) % 3 != 0] = np.nan
    assert _iou(masker.compute(img, sparse).mask, patch) > 0.9
    near = flat.copy()
    near[patch] = 45.0
    assert _iou(masker.compute(img, near).mask, patch) > 0.9
    fxb = 535.0 * 0.0043
    assert not masker.compute(img, fxb / flat, kind="depth").mask.any()
    assert _iou(masker.compute(img, fxb / near).mask, patch) > 0.9  # auto: median < 1 -> metres
    # the model's depth as the tissue reference: the patch on the model surface is dropped, even where the
    # stereo reference around it would be missing
    assert not masker.compute(img, flat, model_depth=fxb / flat).mask.any()
    assert _iou(masker.compute(img, near, model_depth=fxb / flat).mask, patch) > 0.9


def test_grey_at_any_input_size():
    """A disparity at another size than the image is sampled to the working grid."""
    img = np.repeat(np.repeat(_tissue(128, 160), 4, axis=0), 4, axis=1)  # 512x640
    img[200:260, 0:400] = (90, 90, 95)
    disp = np.full((256, 320), 20.0, np.float32)
    disp[100:130, 0:200] = 30.0
    r = InstrumentMasker().compute(img, disp)
    bar = np.zeros(img.shape[:2], bool)
    bar[200:260, 0:400] = True
    assert _iou(r.mask, bar) > 0.95


def test_console_overlays():
    """overlays: a blue box and white text at a fixed place over moving tissue are masked once they have stayed
    overlay_frames frames; off by default."""
    cfg = InstrumentMaskConfig(overlays=True, overlay_frames=5)
    on, off = InstrumentMasker(cfg), InstrumentMasker()
    box = np.zeros((256, 320), bool)
    box[220:250, 10:90] = True
    for i in range(7):
        img = _tissue(seed=i)
        img[220:250, 10:90] = (30, 60, 200)
        img[222:226, 100:140] = 255
        r, r0 = on.compute(img), off.compute(img)
        assert not r0.mask[box].any()
        if i < 4:
            assert not r.mask[box].any()
    assert r.mask[box].mean() > 0.95 and r.mask[222:226, 100:140].mean() > 0.9
    assert r.mask.mean() < 0.05
    on.reset()
    assert not on.compute(img).mask[box].any()


def test_an_appearance_of_another_image_size_is_not_used():
    """The appearance stage handed to compute() is used only for an image of its own size (a stale or foreign
    one of another camera would otherwise give another image's mask)."""
    seq = simulate(SimConfig(**FLIGHT, motion="follow", instruments=2))
    img = seq.frames[0].left
    masker = InstrumentMasker()
    small = masker.compute(np.ascontiguousarray(img[::2, ::2])).appearance
    assert small is not None and small.shape == (256, 320)
    r, with_small = masker.compute(img), masker.compute(img, appearance=small)
    assert np.array_equal(r.mask, with_small.mask) and r.appearance.shape == (512, 640)
    assert _iou(r.mask, seq.frames[0].gt_instrument_mask) >= 0.9


def test_config_and_input_errors():
    with pytest.raises(ValueError):
        InstrumentMaskConfig(threshold=1.5)
    with pytest.raises(ValueError):
        InstrumentMaskConfig(near_low=0.2, near_high=0.1)
    masker = InstrumentMasker()
    with pytest.raises(InputError):
        masker.compute(np.zeros((64, 80), np.uint8))
    with pytest.raises(InputError):
        masker.compute(np.zeros((64, 80, 3), np.float32))
    with pytest.raises(InputError):
        masker.compute(np.zeros((64, 80, 3), np.uint8), np.zeros((4, 4, 2), np.float32))
    r = masker.compute(np.zeros((64, 80, 3), np.uint8), np.full((64, 80), np.nan, np.float32))
    assert not r.mask.any() and not r.geometry  # black, no valid depth
