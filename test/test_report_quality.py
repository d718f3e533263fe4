"""report.json's ``quality`` section (CONTRACT §5, issue 30): present for every run, with or without ground truth,
and true to the run: a bag without ground truth whose camera goes black for a stretch reports the tracked share,
the lost frames by reason, the depth density and the residuals; report.md shows them."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from helpers.ros import lapnav
from lapnav.evaluation import RunRecord, quality_section


def test_quality_section_counts_what_happened():
    rec = RunRecord()
    rec.map_stamps = [0.0, 0.1, 0.2, 0.3, 0.4]
    rec.est = {0.0: np.eye(4), 0.1: np.eye(4), 0.4: np.eye(4)}
    rec.statuses = {
        0.2: "lost: inlier fraction 0.03 < 0.25",
        0.3: "lost: inlier fraction 0.11 < 0.25",
        0.4: "relocalized: localized with 40/50 inliers (cluster 0)",
    }
    rec.relocalized = {0.4}
    for stamp, held, peak in ((0.0, False, np.nan), (0.1, True, np.nan), (0.4, False, 0.31), (0.3, False, 0.3)):
        metrics = SimpleNamespace(texture_peak=peak)  # (0.3: not posed, not counted)
        rec.add_segment(stamp, SimpleNamespace(segment=0, segment_verified=True, held=held, metrics=metrics))
    rec.add_quality(np.array([[1.0, np.nan], [0.05, 0.06]]), np.array([[0.5, 0.0], [1.0, 0.9]]), 0.8, 2e-4)
    q = quality_section(rec)
    assert q["mapping_frames"] == 5 and q["tracked_share"] == 0.6
    assert q["lost_by_reason"] == {"lost: inlier fraction N < N": 2}
    assert q["relocalizations"] == 1 and q["segments"] == 1 and q["held_frames"] == 1
    assert q["texture_peak_frames"] == 1
    assert q["depth_density_mean"] == 0.75 and abs(q["confidence_mean"] - 0.8) < 1e-6
    assert abs(q["photometric_residual_mean"] - 0.2) < 1e-9 and abs(q["geometric_residual_mm_mean"] - 0.2) < 1e-9


@pytest.mark.ros
def test_a_bag_without_ground_truth_gets_its_quality(tmp_path):
    from lapnav.sim import SimConfig, simulate
    from lapnav_ros.sequence import write_sequence_bag

    seq = simulate(SimConfig(width=320, height=256, frames=30, motion="follow", seed=2, glitches=("blackout:10:8",)))
    frames = list(seq.frames)
    for f in frames:  # a recording: no ground truth at all
        f.gt_pose, f.gt_depth = None, None
    write_sequence_bag(tmp_path / "bag", seq.camera, frames, None)
    r = lapnav(["run-bag", str(tmp_path / "bag"), "-o", str(tmp_path / "out"), "--quiet"], tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["trajectory"] is None and rep["depth"] is None  # nothing to compare against
    q = rep["quality"]
    assert q["mapping_frames"] == 21 and 0.2 < q["tracked_share"] < 0.9, q
    lost = sum(q["lost_by_reason"].values())
    assert lost == round((1 - q["tracked_share"]) * 21) and lost >= 4, q  # the blackout's mapping frames
    assert any("valid depth" in k for k in q["lost_by_reason"]), q  # ... for the reason they had
    assert 0.5 < q["depth_density_mean"] < 1.0 and 0.0 < q["confidence_mean"] <= 1.0, q
    assert 0.0 <= q["photometric_residual_mean"] < 0.5 and 0.0 < q["geometric_residual_mm_mean"] < 0.5, q
    md = (tmp_path / "out" / "report.md").read_text()
    assert "## Quality (without ground truth)" in md and "valid depth" in md
    assert (tmp_path / "out" / "timeline.png").stat().st_size > 10_000 and "timeline.png" in md
