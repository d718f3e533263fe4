"""Console overlays (issue 30 item 2; lapnav.instruments.overlay): text, boxes and bars drawn at the same pixels of
both views are found (zero disparity, hard edges) and ignored; tissue, instruments and a still camera are left
alone. Scored against the exact overlay mask (lapnav.sim.overlays) on simulated flights with instruments, the
real SurgT da Vinci clip and the real SCARED pair of ../shared/data (skipped without it)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from lapnav.instruments import OverlayConfig, OverlayDetector
from lapnav.sim import SimConfig, simulate
from lapnav.sim.overlays import burn_overlays

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SHARED = Path(os.environ.get("LAPNAV_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def _iou(a, b) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def score(pairs, overlays: bool, frames_needed: int = 6):
    """(IoU per frame after the first ``frames_needed`` over the picture's content, share of the content masked
    outside the overlays per frame) of a detector fed ``pairs`` (left, right) with or without burned overlays."""
    det = OverlayDetector()
    ious, fps = [], []
    for i, (left, right) in enumerate(pairs):
        gt = np.zeros(left.shape[:2], bool)
        if overlays:
            left, gt = burn_overlays(left, i / 15)
            right, _ = burn_overlays(right, i / 15)
        m = det.update(left, right)
        assert m.shape == gt.shape and m.dtype == bool
        content = left.max(axis=2) > 20  # not a black border
        if i >= frames_needed:
            fps.append(float((m & ~gt & content).mean()))
            if overlays:  # (over the picture: black borders, the same in both views, may be masked or not)
                ious.append(_iou(m & (content | gt), gt))
    return np.array(ious), np.array(fps)


def _flight(motion: str, real: bool):
    kw = {}
    if real:
        if not (SHARED / "scared_d1k2").is_dir():
            pytest.skip(f"real texture needs {SHARED / 'scared_d1k2'} (set LAPNAV_SHARED_DATA)")
        kw["scene_from"] = str(SHARED / "scared_d1k2")
    if motion == "still":
        kw["max_step_m"] = 1e-9
    seq = simulate(
        SimConfig(
            width=640,
            height=512,
            frames=12,
            motion="random" if motion != "follow" else "follow",
            seed=5,
            instruments=2,
            **kw,
        )
    )
    return [(f.left, f.right) for f in seq.frames]


@pytest.mark.parametrize("real", [False, True], ids=["procedural", "real_texture"])
@pytest.mark.parametrize("motion", ["follow", "still"])
def test_overlays_found_and_nothing_else(motion, real):
    pairs = _flight(motion, real)
    ious, fps = score(pairs, overlays=True)
    assert ious.mean() >= 0.8 and ious.min() >= 0.75, ious
    _, fps0 = score(pairs, overlays=False)
    assert fps0.max() <= 0.001, fps0  # tissue and instruments (shafts side-on included) are not overlays
    assert fps.max() <= 0.03, fps  # a halo of a pixel or two around the overlays, no more


def test_surgt_real_video():
    """The SurgT da Vinci clip (rectified, 640x512, forth and back: 20 frames): nothing is masked on the clip
    itself; with overlays burned in they are found."""
    d = SHARED / "surgt_davinci_1280x1024"
    if not (d / "video.mp4").is_file():
        pytest.skip(f"needs {d} (set LAPNAV_SHARED_DATA)")
    import cv2

    from lapnav.datasets.calibration_io import load_stereo_camera
    from lapnav.datasets.video import StereoVideo, VideoConfig
    from lapnav.stereo.rectify import Rectifier

    cam, rect, pairs = load_stereo_camera(d / "calibration.yaml", (1280, 1024)), Rectifier(), []
    for fr in StereoVideo([str(d / "video.mp4")], VideoConfig()).frames():
        left, right, _ = rect.rectify(fr.left, fr.right, cam)
        pairs.append(tuple(cv2.resize(x, (640, 512), interpolation=cv2.INTER_AREA) for x in (left, right)))
    pairs = pairs + pairs[::-1]
    _, fps0 = score(pairs, overlays=False)
    assert fps0.max() <= 0.001, fps0
    ious, fps = score(pairs, overlays=True)
    assert ious.mean() >= 0.8, ious
    assert fps.max() <= 0.03, fps


def test_still_real_pair():
    """The real SCARED pair shown 12 times (a still camera over real tissue): nothing masked."""
    d = SHARED / "scared_d1k2"
    if not d.is_dir():
        pytest.skip(f"needs {d} (set LAPNAV_SHARED_DATA)")
    import cv2

    left, right = (cv2.cvtColor(cv2.imread(str(d / f"{s}.png")), cv2.COLOR_BGR2RGB) for s in ("left", "right"))
    _, fps0 = score([(left, right)] * 12, overlays=False)
    assert fps0.max() <= 0.001, fps0
    ious, _ = score([(left, right)] * 12, overlays=True)
    assert ious.mean() >= 0.8, ious


def test_persistence_appearance_only_and_reset():
    """An overlay is one after `frames` frames, not before; it goes after it has gone as long; without a right
    image the console-colour cue finds a blue box that stays; reset forgets."""
    pairs = _flight("follow", False)
    det = OverlayDetector(OverlayConfig(frames=4))
    masks = []
    for i, (left, right) in enumerate(pairs):
        if i < 6:  # shown for 6 frames
            left, gt = burn_overlays(left, 0.0)
            right, _ = burn_overlays(right, 0.0)
        masks.append(det.update(left, right))
    assert not masks[2][gt].any() and _iou(masks[4], gt) >= 0.8
    assert masks[7][gt].any() and not masks[9].any()  # it fades as long as it had stayed (counted up to 2x4)
    blue = OverlayDetector(OverlayConfig(frames=3))
    for left, _right in pairs[:6]:
        img = left.copy()
        img[440:470, 20:120] = (30, 60, 200)
        m = blue.update(img)
    assert m[440:470, 20:120].mean() > 0.9 and m.mean() < 0.02
    blue.reset()
    assert not blue.update(img).any()
    with pytest.raises(ValueError):
        det.update(pairs[0][0], pairs[0][1][:100])


def test_pipeline_ignores_the_overlays():
    """run-bag's detect_overlays: no depth is published on the overlays found and the flight is tracked as well
    as without overlays; without detection depth is published on them (what the detector is for)."""
    from lapnav.fusion import FusionConfig
    from lapnav.geometry import inv_T
    from lapnav.pipeline import MappingPipeline
    from lapnav.stereo.config import DepthConfig

    seq = simulate(SimConfig(width=320, height=256, frames=14, motion="follow", seed=2))
    frames = []
    for i, f in enumerate(seq.frames):
        f.left, gt = burn_overlays(f.left, i / 15)
        f.right, _ = burn_overlays(f.right, i / 15)
        frames.append((f, gt))
    on_overlay = {}
    for detect in (True, False):
        pipe = MappingPipeline(seq.camera, DepthConfig(), FusionConfig(), detect_overlays=detect)
        outs = [(pipe.process(f), gt) for f, gt in frames]
        late = outs[8:]
        on_overlay[detect] = np.mean([np.isfinite(o.depth[gt]).mean() for o, gt in late])
        T0 = seq.frames[0].gt_pose
        err = [
            np.linalg.norm((inv_T(f.gt_pose) @ T0 @ o.track.T_map_cam)[:3, 3]) * 1e3
            for (o, _), (f, _) in zip(outs, frames)
            if o.track.tracked
        ]
        if detect:
            assert all(o.track.tracked for o, _ in outs) and max(err) < 0.5, err
            assert all(o.mask is not None and _iou(o.mask, gt) >= 0.7 for o, gt in late)
    assert on_overlay[True] <= 0.01 < on_overlay[False], on_overlay
