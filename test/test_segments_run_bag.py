"""Map segments in the offline pipeline (issue 30 item 4): ``lapnav run-bag`` over a flight whose camera goes on to
new tissue after a gap reports the segments (report.json ``quality``: started, merged, at the end; a tracked share
that counts only frames posed in a verified segment), evaluates the trajectory per segment without mixing frames
of different segments into one alignment, and writes the unmerged segment as ``map/segments/1/`` (a full map
directory). The same evaluation without ROS: ``RunRecord.end_segments`` on the fusion's own results."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_segments import run, segment_flight

from lapnav.evaluation import RunRecord, build_report
from lapnav.fusion import Status


@pytest.fixture(scope="module")
def new_tissue():
    return segment_flight("new_tissue")


def test_report_of_a_run_with_a_new_segment(new_tissue):
    frames, camera, _ = new_tissue
    f, res = run(frames, camera)
    rec = RunRecord()
    for fr, r in zip(frames, res):  # what the offline pipeline records (lapnav_ros.harness.offline)
        rec.map_stamps.append(fr.stamp)
        rec.gt[fr.stamp] = fr.gt_pose
        rec.statuses[fr.stamp] = r.message
        if r.tracked:
            rec.est[fr.stamp] = r.T_map_cam
            rec.add_segment(fr.stamp, r)
    rec.end_segments(f)
    rep, _ = build_report(rec, None, None, {})
    q = rep["quality"]
    n0 = sum(r.tracked and r.segment == 0 for r in res)
    n1 = sum(r.tracked and r.segment == 1 for r in res)
    n_ver = sum(r.verified for r in res)
    assert q["segments"] == 2 and q["segments_started"] == 1 and q["segments_merged"] == 0, q
    assert q["tracked_share"] == pytest.approx(n_ver / len(frames)) and q["unverified_frames"] == n0 + n1 - n_ver
    tr = rep["trajectory"]
    assert tr["segment"] == 0 and tr["tracked_frames"] == n0 and tr["ate_mm"] < 0.1, tr  # segment 0 alone
    (s1,) = tr["segments"]
    assert s1["segment"] == 1 and s1["tracked_frames"] == n1 and s1["ate_mm"] < 0.1, s1  # aligned on its own
    # mixed into one alignment, segment 1's poses (another frame) would be off by centimetres
    from lapnav.metrics import trajectory_errors

    both = [fr.stamp for fr, r in zip(frames, res) if r.tracked]
    est = np.array([r.T_map_cam for r in res if r.tracked])
    mixed = trajectory_errors(est, np.array([rec.gt[s] for s in both]), degenerate_ratio=1.01)["ate_mm"]
    assert mixed > 10 * max(tr["ate_mm"], s1["ate_mm"], 0.01), mixed


@pytest.mark.ros
def test_run_bag_reports_and_writes_segments(new_tissue, tmp_path):
    from helpers.ros import lapnav
    from lapnav.mapdir import read_map
    from lapnav_ros.sequence import write_sequence_bag

    frames, camera, _ = new_tissue
    write_sequence_bag(tmp_path / "bag", camera, frames, None)
    out = tmp_path / "out"
    args = ["run-bag", str(tmp_path / "bag"), "-o", str(out), "--quiet", "--no-rerun"]
    r = lapnav([*args, "--depth-source", "ground_truth", "--map-fraction", "1.0"], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    q = rep["quality"]
    assert q["segments_started"] == 1 and q["segments"] == 2 and q["segments_merged"] == 0, q
    lost = sum(q["lost_by_reason"].values())
    assert q["mapping_frames"] == len(frames) and lost >= 10, q  # the frames over B before the segment
    assert q["tracked_share"] == pytest.approx((len(frames) - lost - q["unverified_frames"]) / len(frames))
    tr = rep["trajectory"]
    assert tr["ate_mm"] < 0.1 and tr["segments"][0]["segment"] == 1 and tr["segments"][0]["ate_mm"] < 0.1, tr
    md = (out / "report.md").read_text()
    assert "Map segments: 1 started" in md and "map_1" in md
    m0, m1 = read_map(out / "map"), read_map(out / "map" / "segments" / "1")
    assert m0.num_surfels > 1000 and m1.num_surfels > 1000 and m1.meta.get("fusion", {}).get("segment") == 1
    assert (out / "map" / "segments" / "1" / "manifest.json").is_file()
    # segment 0's poses only in the trajectory file (the frames of map_1 are not in map)
    lines = (out / "trajectory_tum.txt").read_text().splitlines()
    n_tum = sum(1 for ln in lines if ln.strip() and not ln.startswith("#"))
    assert n_tum == tr["tracked_frames"], (n_tum, tr)
    assert Status.NEW_SEGMENT.value == "new segment"
