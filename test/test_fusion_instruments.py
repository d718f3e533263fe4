"""Instruments in the view (issue 28 item 3): with their mask, tracking (ICP, photometric, image-only) and fusion
ignore them: the poses are as good as without instruments and no instrument surface enters the map; without it,
the same flight gives wrong poses reported as tracked and instrument surfels in the map (what the mask is for).
Scored against the simulator's exact poses and tissue (lapnav.sim instruments, exact masks)."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from lapnav.fusion import Fusion, FusionConfig
from lapnav.geometry import inv_T
from lapnav.sim import SimConfig, simulate

pytestmark = pytest.mark.usefixtures("one_torch_thread")

BASE = dict(width=320, height=256, frames=36, motion="random", seed=4)


@pytest.fixture(scope="module")
def flights():
    return simulate(SimConfig(**BASE)), simulate(SimConfig(**BASE, instruments=2))


def run(seq, masked: bool, images: bool = False):
    """Fuse the flight (exact depth: what the camera sees, instruments included); with ``images`` every 3rd
    image is first posed from the image alone. (depth results, image results, Fusion)."""
    f = Fusion(FusionConfig(), seq.camera)
    res, img = [], []
    for i, fr in enumerate(seq.frames):
        mask = fr.gt_instrument_mask if masked else None
        if images and i % 3 == 1:
            img.append((i, f.track_image(fr.left, fr.stamp, mask=mask)))
        res.append(f.process(fr.gt_depth.astype(np.float32), fr.left, fr.stamp, mask=mask))
    return res, img, f


def errors_mm(seq, results) -> np.ndarray:
    T0 = seq.frames[0].gt_pose
    return np.array(
        [
            1e3 * np.linalg.norm((inv_T(seq.frames[i].gt_pose) @ T0 @ r.T_map_cam)[:3, 3])
            for i, r in results
            if r.tracked
        ]
    )


def outliers(seq, f) -> float:
    """Share of the map's stable surfels more than 2 mm from the tissue."""
    a = f.surfel_arrays(f.cfg.confidence_stable)["positions"].astype(np.float64)
    T0 = seq.frames[0].gt_pose
    d, _ = cKDTree(seq.gt_points).query(a @ T0[:3, :3].T + T0[:3, 3])
    return float((d > 0.002).mean())


def test_masked_instruments_are_neither_tracked_nor_fused(flights):
    clean, inst = flights
    cover = np.mean([fr.gt_instrument_mask.mean() for fr in inst.frames])
    assert 0.05 < cover < 0.2, cover  # two instruments, ~10 % of the view
    r0, _, f0 = run(clean, False)
    r1, img, f1 = run(inst, True, images=True)
    e0, e1 = errors_mm(clean, enumerate(r0)), errors_mm(inst, enumerate(r1))
    assert all(r.tracked for r in r0) and all(r.tracked for r in r1), [r.message for r in r1 if not r.tracked]
    rms0, rms1 = float(np.sqrt(np.mean(e0**2))), float(np.sqrt(np.mean(e1**2)))
    assert rms1 <= 1.2 * rms0 + 0.005, (rms0, rms1)  # the ATE of the flight without instruments
    assert e1.max() < 0.5, e1.max()  # no pose 0.5 mm off reported as tracked
    assert outliers(inst, f1) <= 0.005 and outliers(clean, f0) <= 0.005
    ei = errors_mm(inst, img)
    assert len(ei) >= 0.7 * len(img) and ei.max() < 0.5, (len(ei), len(img), ei.max() if len(ei) else None)


def test_without_the_mask_the_instruments_corrupt_poses_and_map(flights):
    """The same flight without its mask: what the first test guards against happens (so it can fail)."""
    _clean, inst = flights
    r, _, f = run(inst, False)
    e = errors_mm(inst, enumerate(r))
    assert e.max() > 0.5 or outliers(inst, f) > 0.005, (e.max(), outliers(inst, f))


def test_a_mask_at_the_camera_size_or_a_wrong_one(flights):
    _clean, inst = flights
    f = Fusion(FusionConfig(), inst.camera)
    fr = inst.frames[0]
    big = np.repeat(np.repeat(fr.gt_instrument_mask, 2, 0), 2, 1)  # a mask at twice the frame's size: binned
    r = f.process(fr.gt_depth.astype(np.float32), fr.left, fr.stamp, mask=big.astype(np.uint8) * 255)
    assert r.status == "initialised"
    assert f.num_surfels <= np.isfinite(fr.gt_depth).sum() - fr.gt_instrument_mask.sum()  # none on an instrument
    r = f.process(fr.gt_depth.astype(np.float32), fr.left, fr.stamp + 1, mask=np.zeros((7, 9), bool))
    assert r.status == "skipped" and "mask is" in r.reason


def test_a_static_mask_and_the_instrument_mask_together(tmp_path):
    """run-bag's static_mask (a console's status bar, say) and instrument_mask: both ignored in every frame, the
    published depth NaN there; a static mask at twice the frames' size is binned."""
    import cv2

    from lapnav.fusion.frame import read_mask
    from lapnav.pipeline import MappingPipeline, frame_mask
    from lapnav.stereo.config import DepthConfig

    seq = simulate(SimConfig(width=160, height=128, frames=4, motion="follow", seed=1, instruments=1))
    bar = np.zeros((256, 320), np.uint8)
    bar[200:] = 255  # rows 100.. of the frames
    path = tmp_path / "overlay.png"
    cv2.imwrite(str(path), bar)
    m = frame_mask(seq.frames[0], "ground_truth", read_mask(path))
    assert m.shape == (128, 160) and m[100:].all() and m[seq.frames[0].gt_instrument_mask].all()
    assert not m[:100][~seq.frames[0].gt_instrument_mask[:100]].any()
    pipe = MappingPipeline(seq.camera, DepthConfig(), FusionConfig(), "ground_truth", None, "ground_truth", str(path))
    for fr in seq.frames:
        out = pipe.process(fr)
        assert np.isnan(out.depth[100:]).all() and np.isnan(out.depth[fr.gt_instrument_mask]).all()
        assert np.isfinite(out.depth[:100][~fr.gt_instrument_mask[:100]]).mean() > 0.9
    assert frame_mask(seq.frames[0], "none", None) is None


def test_run_bag_computed_mask_and_the_instruments_section(flights):
    """instrument_mask "computed" (lapnav.instruments on each rectified left image and its depth) in the pipeline:
    the frames are fused as with the exact mask, and report.json's instruments section scores the mask used."""
    from lapnav.evaluation import RunRecord, instruments_section
    from lapnav.pipeline import MappingPipeline
    from lapnav.stereo.config import DepthConfig

    _clean, inst = flights
    pipe = MappingPipeline(inst.camera, DepthConfig(), FusionConfig(), "ground_truth", None, "computed")
    rec = RunRecord()
    outs = [pipe.process(fr) for fr in inst.frames[:12]]
    for fr, out in zip(inst.frames, outs):
        rec.add_instruments(out.mask, fr.gt_instrument_mask)
        assert out.track.tracked and np.isnan(out.depth[out.mask]).all() and out.ms["instrument_mask"] > 0
    q = instruments_section(rec)
    assert q["frames"] == 12 and q["iou_mean"] >= 0.9 and q["iou_p10"] >= 0.8 and q["precision"] >= 0.95, q
    e = errors_mm(inst, enumerate(o.track for o in outs))
    assert e.max() < 0.5, e.max()
    rec = RunRecord()
    rec.add_instruments(None, inst.frames[0].gt_instrument_mask)  # no mask used: nothing found
    rec.add_instruments(np.ones((2, 2), bool), np.zeros((2, 2), bool))  # a frame without instruments, masked
    q = instruments_section(rec)
    assert q["iou_mean"] == 0.0 and q["recall"] == 0.0 and q["false_positive_frames"] == 1


def test_the_map_keyframes_keep_their_masks_and_localization_no_keypoint_on_them(flights, tmp_path):
    """A map fused with masks records each keyframe's mask (keyframes/NNNNNN_mask.png); its localization
    database takes no keypoint on an instrument (whose 3D point would be the tissue behind it). Without the
    masks the same keyframes give keypoints there (what the mask is for)."""
    from lapnav.localization.database import load_database, publish_map
    from lapnav.mapdir import read_map

    _clean, inst = flights
    on_instrument = {}
    for masked in (True, False):
        _r, _i, f = run(inst, masked)
        path = publish_map(tmp_path / f"map_{masked}", f.to_map_data())
        m, db = read_map(path), load_database(path)
        by_stamp = {round(fr.stamp, 6): fr.gt_instrument_mask for fr in inst.frames}
        n_on = 0
        for i, kf in enumerate(m.keyframes):
            gt = by_stamp[round(kf.stamp, 6)]
            if masked:
                assert kf.mask is not None and kf.mask.shape == kf.image.shape[:2], i
                assert kf.mask[gt].all() and kf.mask.mean() <= gt.mean() + 0.02, i  # the instruments, little else
            else:
                assert kf.mask is None
            xy = np.rint(db.kp_xy[db.frame(i)]).astype(int)
            n_on += int(gt[xy[:, 1], xy[:, 0]].sum())
        on_instrument[masked] = n_on
    assert on_instrument[True] == 0 and on_instrument[False] > 0, on_instrument


def test_image_only_correlation_leaves_out_the_reference_texture_next_to_its_mask():
    """The reference of image-only tracking (the last fused frame) has no texture next to its masked pixels: it
    is NaN there and left out of the correlation (a zero would still enter it and lower it), so an image posed
    at the reference's own pose correlates as an unmasked one would."""
    seq = simulate(SimConfig(width=160, height=128, frames=2, motion="follow", instruments=2, instrument_coverage=0.3))
    f = Fusion(FusionConfig(), seq.camera)
    for fr in seq.frames:
        m = fr.gt_instrument_mask.astype(bool)
        assert f.process(np.where(m, np.nan, fr.gt_depth).astype(np.float32), fr.left, fr.stamp, mask=m).tracked
    fr = seq.frames[-1]
    r = f.track_image(fr.left, fr.stamp + 0.01, mask=fr.gt_instrument_mask)
    ref = f.images._ref
    assert fr.gt_instrument_mask.mean() > 0.2 and np.isnan(ref.highpass1).mean() > 0.1
    assert r.tracked and r.metrics.photo_ncc >= 0.95, (r.reason, r.metrics.photo_ncc)
