"""The half-occlusion band of instruments (lapnav.instruments.occlusion): the tissue beside an instrument that the
right view sees only behind it, against its exact extent (a synthetic pair's geometry and the simulator's
right-view masks), and what dropping it does to the depth stage's error next to instruments."""

from __future__ import annotations

import numpy as np
import pytest

from lapnav.instruments import InstrumentMaskConfig, InstrumentMasker
from lapnav.instruments.occlusion import right_occluded
from lapnav.sim import SimConfig, simulate
from lapnav.sim.instruments import half_occlusion
from lapnav.stereo.config import DepthConfig
from lapnav.stereo.depth import DepthEstimator


def test_band_of_a_bar_in_front_of_a_slanted_plane():
    """A vertical bar at 60 px of disparity before tissue whose disparity runs from 18 to 30 px across the view:
    the band is the bar's right-view footprint shifted by the tissue's disparity; the matcher's answer there is
    the bar's (as SGBM's filling gives it)."""
    h, w = 120, 320
    tissue = np.tile(np.linspace(18, 30, w, dtype=np.float32), (h, 1))
    left = np.zeros((h, w), bool)
    left[:, 150:180] = True  # the bar in the left view: columns 150-179 at 60 px
    right = np.zeros((h, w), bool)
    right[:, 90:120] = True  # ... and in the right view
    disp = np.where(left, np.float32(60), tissue)
    exact = half_occlusion(right, tissue, left)
    disp[exact] = 60.0  # the wrong answer on the band
    band = right_occluded(right, disp, left, margin=2)
    assert exact.sum() > 0.05 * h * w
    assert (band & exact).sum() >= 0.97 * exact.sum()
    assert (band & ~exact).sum() <= 0.02 * h * w  # the margin's few px on each side
    assert not (band & left).any()
    # no instrument in the right view: no band; sizes must agree
    assert not right_occluded(np.zeros_like(right), disp, left).any()
    with pytest.raises(ValueError):
        right_occluded(right[:, :-1], disp, left)


def test_masker_switch_and_no_instrument():
    img = np.full((64, 80, 3), (180, 60, 50), np.uint8)  # tissue red: no instrument anywhere
    disp = np.full((64, 80), 20.0, np.float32)
    assert InstrumentMasker().occluded(img, disp, None) is None
    assert InstrumentMasker(InstrumentMaskConfig(right_occlusion=False)).occluded(img, disp, None) is None


@pytest.mark.parametrize("scene", ["procedural", "real"])
def test_dropping_the_band_restores_the_depth_next_to_instruments(scene, request):
    """Simulator flight with instruments near the lens (~30 % of the view) against the same flight without them,
    stereo depth on both: on the tissue outside the computed mask the depth's RMSE is several times the clean
    flight's (bench: 5.4x real texture, 11x procedural), and within 1.25x of it once the band is dropped; the band
    found covers >= 90 % of the exact one (bench: 96-98 %) and little else."""
    kw = {}
    if scene == "real":  # (skips with a message where ../shared/data is absent)
        kw["scene_from"] = str(request.getfixturevalue("shared_data") / "scared_d1k2")
    base = dict(width=640, height=512, frames=3, motion="follow", seed=0, **kw)
    clean = simulate(SimConfig(**base))
    inst = simulate(SimConfig(**base, instruments=2, instrument_coverage=0.3, instrument_nearest=0.2))
    cam = inst.camera
    est_c, est_i, masker = DepthEstimator(DepthConfig()), DepthEstimator(DepthConfig()), InstrumentMasker()
    before, after, recall, extra = [], [], [], []
    for a, b in zip(clean.frames, inst.frames):
        rc, ri = est_c.compute(a.left, a.right, cam), est_i.compute(b.left, b.right, cam)
        mask = masker.compute(b.left, ri.depth, cam, kind="depth").mask
        band = masker.occluded(b.right, ri, mask)
        assert band is not None
        g = a.gt_depth
        exact = half_occlusion(b.gt_instrument_mask_right, cam.fx * cam.baseline / g, b.gt_instrument_mask)
        recall.append((band & exact).sum() / exact.sum())
        extra.append((band & ~exact).mean())
        for out, keep in ((before, ~mask), (after, ~mask & ~band)):
            ok = keep & np.isfinite(rc.depth) & np.isfinite(ri.depth) & np.isfinite(g)
            out.append(np.sqrt(np.mean((ri.depth[ok] - g[ok]) ** 2) / np.mean((rc.depth[ok] - g[ok]) ** 2)))
    assert np.mean(before) >= 2.0, before  # the band's wrong depth is there to drop
    assert np.mean(after) <= 1.25, after
    assert np.mean(recall) >= 0.9 and np.mean(extra) <= 0.01, (recall, extra)
