#!/usr/bin/env python3
"""Console-overlay detector benchmark (issue 30 item 2; lapnav.instruments.overlay).

Every setting is fed to a fresh ``OverlayDetector`` frame by frame, once with a console's overlays burned into
both views (lapnav.sim.overlays: a status bar with labels, a warning box with text, a date stamp whose seconds
change) and once without:

* simulated 640x512 flights with two instruments (held-out seed 7; procedural and SCARED real texture; follow,
  random and a still camera);
* the real SurgT da Vinci clip of ../shared/data (rectified, 640x512; its 10 frames forth and back);
* the real SCARED pair of ../shared/data shown 12 times (a still camera over real tissue).

Reported per setting, after the first 6 frames (the detector's persistence): the IoU against the exact overlay
mask over the picture's content (black borders, the same in both views, may be masked), the share of the content
masked outside the overlays (with and without overlays: the false positives), and ms per frame (median).

Usage: ``python bench/bench_overlays.py [--json OUT]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
SHARED = Path(os.environ.get("LAPNAV_SHARED_DATA", ROOT.parent / "shared" / "data"))

from lapnav.instruments import OverlayDetector  # noqa: E402
from lapnav.sim import SimConfig, simulate  # noqa: E402
from lapnav.sim.overlays import burn_overlays  # noqa: E402

SKIP = 6  # frames before the detector can have found anything (OverlayConfig.frames 5)


def score(pairs, overlays: bool) -> dict:
    det = OverlayDetector()
    ious, fps, ms = [], [], []
    for i, (left, right) in enumerate(pairs):
        gt = np.zeros(left.shape[:2], bool)
        if overlays:
            left, gt = burn_overlays(left, i / 15)
            right, _ = burn_overlays(right, i / 15)
        t0 = time.perf_counter()
        m = det.update(left, right)
        ms.append((time.perf_counter() - t0) * 1e3)
        content = left.max(axis=2) > 20
        if i >= SKIP:
            fps.append(float((m & ~gt & content).mean()))
            if overlays:
                ious.append(float((m & (content | gt) & gt).sum() / max((m & (content | gt) | gt).sum(), 1)))
    out = {"false_pos_mean": float(np.mean(fps)), "false_pos_max": float(np.max(fps)), "ms": float(np.median(ms))}
    if ious:
        out |= {"iou_mean": float(np.mean(ious)), "iou_min": float(np.min(ious))}
    return out


def sim_settings():
    for scene in ("procedural", "real texture"):
        kw = {}
        if scene == "real texture":
            if not (SHARED / "scared_d1k2").is_dir():
                print(f"real texture skipped: {SHARED / 'scared_d1k2'} not found")
                continue
            kw["scene_from"] = str(SHARED / "scared_d1k2")
        for motion in ("follow", "random", "still"):
            extra = {"max_step_m": 1e-9} if motion == "still" else {}
            m = "follow" if motion == "still" else motion
            seq = simulate(SimConfig(width=640, height=512, frames=16, motion=m, seed=7, instruments=2, **kw, **extra))
            yield f"sim {scene}, {motion}, 2 instruments", [(f.left, f.right) for f in seq.frames]


def real_settings():
    d = SHARED / "surgt_davinci_1280x1024"
    if (d / "video.mp4").is_file():
        from lapnav.datasets.calibration_io import load_stereo_camera
        from lapnav.datasets.video import StereoVideo, VideoConfig
        from lapnav.stereo.rectify import Rectifier

        cam, rect, pairs = load_stereo_camera(d / "calibration.yaml", (1280, 1024)), Rectifier(), []
        for fr in StereoVideo([str(d / "video.mp4")], VideoConfig()).frames():
            left, right, _ = rect.rectify(fr.left, fr.right, cam)
            pairs.append(tuple(cv2.resize(x, (640, 512), interpolation=cv2.INTER_AREA) for x in (left, right)))
        yield "real SurgT da Vinci clip (20 frames)", pairs + pairs[::-1]
    d = SHARED / "scared_d1k2"
    if d.is_dir():
        lr = [cv2.cvtColor(cv2.imread(str(d / f"{s}.png")), cv2.COLOR_BGR2RGB) for s in ("left", "right")]
        yield "real SCARED pair, still x12", [tuple(lr)] * 12


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    rows = []
    print("| setting | IoU mean / min | masked outside the overlays: with / without them (mean, max) | ms |")
    print("|---|---|---|---|")
    for name, pairs in (*sim_settings(), *real_settings()):
        on, off = score(pairs, True), score(pairs, False)
        rows.append({"setting": name, "with_overlays": on, "without": off})
        print(
            f"| {name} | {on['iou_mean']:.3f} / {on['iou_min']:.3f} | {100 * on['false_pos_mean']:.2f} % / "
            f"{100 * off['false_pos_mean']:.3f} % (max {100 * off['false_pos_max']:.3f} %) | {on['ms']:.1f} |",
            flush=True,
        )
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
