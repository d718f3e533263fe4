"""Live operation: newest-input workers, stamp matching by a time window, node statistics, the working
resolution, and the real-time harness (`run-bag --live --realtime`) on a short bag at a rate CI can hold."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

import msg_adapters as ma
from helpers.ros import ros_env
from lapnav_ros.diagnostics import NodeStats
from lapnav_ros.newest import NewestWorker
from lapnav_ros.sync import StampSynchronizer

pytestmark = pytest.mark.ros


def stamped(t, tag=None):
    return SimpleNamespace(header=SimpleNamespace(stamp=ma.sec_to_stamp(t)), tag=tag if tag is not None else t)


# ------------------------------------------------------------------------------------------- newest worker
def test_newest_worker_processes_the_newest_and_counts_the_rest():
    gate = threading.Event()
    done = []

    def work(x):
        if x == 0:
            gate.wait(5)  # the stage is busy with frame 0 while 1..9 arrive
        done.append(x)

    w = NewestWorker(work)
    w.submit(0)
    time.sleep(0.05)
    replaced = [w.submit(x) for x in range(1, 10)]
    gate.set()
    assert w.wait_idle(5)
    assert done == [0, 9]  # never stale work: 1..8 were overtaken by 9
    assert replaced == [False] + [True] * 8 and w.stale == 8 and w.done == 2
    w.stop()


def test_two_workers_overlap_and_take_the_newest():
    """With two workers, a second item runs while the first is still busy; items arriving while both are busy
    are overtaken by the newest, which the first free worker takes."""
    import threading

    gate, started, done = threading.Event(), [], []

    def work(x):
        started.append(x)
        if x in (0, 1):
            gate.wait(5)  # both workers busy with 0 and 1 while 2..9 arrive
        done.append(x)

    w = NewestWorker(work, workers=2)
    w.submit(0)
    time.sleep(0.05)
    w.submit(1)
    time.sleep(0.05)
    assert sorted(started) == [0, 1]  # running at once
    for x in range(2, 10):
        w.submit(x)
    gate.set()
    assert w.wait_idle(5)
    assert sorted(done) == [0, 1, 9] and w.stale == 7 and w.done == 3
    w.stop()
    with pytest.raises(ValueError):
        NewestWorker(work, workers=0)


def test_newest_worker_survives_errors_and_reports_timing():
    times = []
    w = NewestWorker(lambda x: 1 / x, on_done=lambda wait, run: times.append((wait, run)))
    with pytest.raises(ZeroDivisionError):
        w.fn(0)
    w.fn = lambda x: time.sleep(0.02)
    w.submit(1)
    assert w.wait_idle(5) and len(times) == 1 and times[0][1] >= 15
    w.stop()


# ------------------------------------------------------------------------------------ stamp window matching
def test_window_sync_matches_a_late_partner():
    """A depth map coming 10 frames after its image (a slow depth stage) still finds it; images without
    depth expire by stamp age, so memory is bounded by the window, not by a count."""
    out = []
    sync = StampSynchronizer(2, 0.0, queue=1000, window=1.0, callback=lambda d, i: out.append((d.tag, i.tag)))
    for k in range(40):  # 20 fps images
        sync.add(1, stamped(k * 0.05, f"i{k}"))
        if k >= 10 and k % 5 == 0:  # the depth of frame k-10 arrives now
            sync.add(0, stamped((k - 10) * 0.05, f"d{k - 10}"))
    assert out == [(f"d{k}", f"i{k}") for k in (0, 5, 10, 15, 20, 25)]
    # images between two depths were never matched: dropped (counted) when the next depth came or by age
    assert sync.pending()[1] <= 1.0 / 0.05 + 1
    # a long-stalled depth stream: images older than 1 s are dropped
    for k in range(40, 200):
        sync.add(1, stamped(k * 0.05))
    assert sync.pending()[1] <= 21 and sync.dropped > 150


def test_window_sync_restarts_after_a_clock_jump_back():
    out = []
    sync = StampSynchronizer(2, 0.0, queue=100, window=1.0, callback=lambda a, b: out.append(a.tag))
    for k in range(10):
        sync.add(0, stamped(100 + k * 0.1, k))
    sync.add(0, stamped(1.0, "new"))  # a new recording starts at t = 1 s
    sync.add(1, stamped(1.0, "new-b"))
    assert out == ["new"]
    with pytest.raises(ValueError):
        StampSynchronizer(2, window=0.0)


def test_node_stats_snapshot():
    s = NodeStats()
    for _ in range(10):
        s.received("/a")
    for ms in (10.0, 20.0, 30.0):
        s.processed(1.0, ms)
    s.dropped("stale", 7)
    s.set_state(1, "lost: test")
    snap = s.snapshot()
    assert snap["received"] == {"/a": 10} and snap["processed"] == 3 and snap["drops"]["stale"] == 7
    assert snap["service_p50_ms"] == 20.0 and snap["latency_max_ms"] == 31.0
    assert snap["input_hz"]["/a"] > 0 and snap["level"] == 1 and snap["state"] == "lost: test"
    # rates are per interval, latency over the recent processed inputs, totals keep counting
    snap2 = s.snapshot()
    assert snap2["input_hz"]["/a"] == 0 and snap2["processed"] == 3 and snap2["service_p50_ms"] == 20.0


def test_the_final_map_starts_at_its_latest_restart():
    """run-bag --live --realtime scores only the final map's poses: it starts at the latest frame fusion_node
    said started a map (/lapnav/tracking), even when the last /lapnav/path the probe got predates that restart."""
    from lapnav_ros.harness.live import map_start_ns

    tracking = {
        1: {"message": "initialised"},
        5: {"message": "ok"},
        9: {"message": "initialised: map restarted (inlier fraction 0.03 < 0.25)"},
        12: {"message": "lost: inlier fraction 0.10 < 0.25"},
    }
    assert map_start_ns(5, tracking) == 9  # the path came before the restart at 9
    assert map_start_ns(11, tracking) == 11  # a later path start (e.g. a reloaded map) wins
    assert map_start_ns(None, {3: {"message": "ok"}}) is None and map_start_ns(4, {}) == 4


def test_a_pose_in_a_newer_map_segment_is_not_scored_in_map():
    """run-bag --live: a pose in map_1 (a segment started after a lasting loss, not merged) is not put into map's
    trajectory (one alignment of map's poses would mix frames), and its frame says where it was posed."""
    from geometry_msgs.msg import PoseStamped

    from lapnav.evaluation import RunRecord
    from lapnav_ros.harness.live import _record_frame

    class Outputs:
        poses = []

        def pose(self, stamp, T):
            self.poses.append(stamp)

    class Frame:
        def __init__(self, i):
            self.index, self.stamp, self.left = i, 0.1 * i, np.zeros((4, 4, 3), np.uint8)

    rec, out = RunRecord(), Outputs()
    for i, frame_id in enumerate(["map", "map_1", "map"]):
        msg = PoseStamped()
        msg.header.frame_id = frame_id
        msg.pose.orientation.w = 1.0
        _record_frame(rec, out, None, Frame(i), None, (0.0, msg))
    assert sorted(rec.est) == [0.0, 0.2] and out.poses == [0.0, 0.2]
    assert "map_1" in rec.statuses[0.1]


# ------------------------------------------------------------------------------------- working resolution
def test_working_camera_projects_like_the_resized_image():
    from lapnav.camera import StereoCamera
    from lapnav.working_resolution import decimation, working_camera, working_size

    assert [decimation(w, 640) for w in (320, 640, 741, 1279, 1280, 1920)] == [1, 1, 1, 1, 2, 3]
    assert decimation(1280, 0) == 1 and working_size(1280, 1024, 640) == (640, 512)
    cam = StereoCamera.rectified(1280, 1024, 1040.0, 1040.0, 640.3, 511.7, 0.0043)
    small = working_camera(cam, 640)
    assert (small.width, small.height) == (640, 512)
    assert small.baseline == pytest.approx(cam.baseline)
    # a point seen at pixel centre (u, v) in the big image lies at ((u + 0.5) / 2 - 0.5, ...) in the small one
    X = np.array([0.011, -0.007, 0.08])
    u, v = (cam.K @ X)[:2] / X[2]
    us, vs = (small.K @ X)[:2] / X[2]
    assert us == pytest.approx((u + 0.5) / 2 - 0.5, abs=1e-9) and vs == pytest.approx((v + 0.5) / 2 - 0.5, abs=1e-9)
    assert working_camera(cam, 0) is cam


@pytest.fixture(scope="module")
def sim640():
    from lapnav.sim import SimConfig, simulate

    return simulate(SimConfig(width=640, height=512, frames=12, motion="follow", seed=5))


def test_decimated_depth_is_accurate_and_full_size(sim640):
    """working_width 320 on 640x512: matched at 320x256, returned at 640x512 in metres, within 2x the depth
    error of full-resolution matching (half the disparity resolution) and far cheaper."""
    from lapnav.stereo.config import DepthConfig
    from lapnav.stereo.depth import DepthEstimator

    f = sim640.frames[0]
    full = DepthEstimator(DepthConfig(working_width=0)).compute(f.left, f.right, sim640.camera)
    dec = DepthEstimator(DepthConfig(working_width=320)).compute(f.left, f.right, sim640.camera)
    assert dec.depth.shape == full.depth.shape == f.gt_depth.shape
    ok = np.isfinite(f.gt_depth)

    def rmse(d):
        m = ok & np.isfinite(d)
        return float(np.sqrt(np.mean((d[m] - f.gt_depth[m]) ** 2))), m.sum() / ok.sum()

    (e_full, _), (e_dec, n_dec) = rmse(full.depth), rmse(dec.depth)
    assert n_dec > 0.9 and e_dec < 2.0 * e_full + 2e-4, (e_full, e_dec)
    assert dec.d_max == pytest.approx(full.d_max, rel=0.02)
    assert np.nanmedian(dec.disparity / full.disparity) == pytest.approx(1.0, abs=0.02)


def test_decimated_fusion_tracks_in_the_input_frame(sim640):
    """Fusion of 640x512 frames with working_width 320 (fused at 320x256): the same metric trajectory."""
    from lapnav.fusion import Fusion, FusionConfig
    from lapnav.metrics.trajectory import trajectory_errors

    f = Fusion(FusionConfig(working_width=320), sim640.camera)
    assert (f.width, f.height) == (320, 256)
    est, gt = [], []
    for fr in sim640.frames:
        r = f.process(fr.gt_depth, fr.left, fr.stamp)
        assert r.tracked, r.status
        est.append(r.T_map_cam)
        gt.append(fr.gt_pose)
    ate = trajectory_errors(np.array(est), np.array(gt))["ate_mm"]
    assert ate < 0.3, ate
    m = f.to_map_data()
    assert (m.camera.width, m.grid.width) == (640, 320)  # the map records the camera, and apart the grid fused at


# ------------------------------------------------------------------------------------------ real-time run
def test_realtime_run_keeps_up_and_reports_live(sim_bag, tmp_path):
    """The graph fed at 8 frames/s without waiting (a rate CI's two shared cores hold for 320x256): no collapse
    (poses >= 80 % of the depth maps it produced; with image-only tracking more poses than depth maps), bounded
    latency (lenient bounds: figures are bench_live's),
    a `live` section with per-node drops from /diagnostics, and the live poses evaluated."""
    out = tmp_path / "rt"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "lapnav_ros.cli.main",
            "run-bag",
            str(sim_bag),
            "-o",
            str(out),
            "--live",
            "--realtime",
            "--rate",
            "0.53",
            "--no-rerun",
        ],  # the sim bag is 15 fps
        capture_output=True,
        text=True,
        timeout=400,
        env=ros_env(tmp_path),
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    live = rep["live"]
    for k in (
        "frames_in",
        "depth_out",
        "poses_out",
        "pose_fps",
        "latency_pose_p50_ms",
        "latency_pose_p90_ms",
        "latency_pose_max_ms",
        "latency_depth_p50_ms",
        "drops",
        "ate_mm",
    ):
        assert k in live, k
    assert live["frames_in"] == rep["trajectory"]["frames"] > 10
    assert live["depth_out"] >= 0.5 * live["frames_in"]
    assert live["poses_out"] >= 0.8 * live["depth_out"], live
    assert live["latency_pose_p50_ms"] < 2000 and live["latency_pose_max_ms"] < 8000, live
    assert set(live["drops"]) >= {"rectify_node", "depth_node", "fusion_node", "localization_node"}
    # every frame the depth stage skipped is accounted for: as a stale drop, or as still waiting at the end
    assert live["frames_in"] - live["depth_out"] <= live["drops"]["depth_node"]["stale"] + 2
    assert live["ate_mm"] == rep["trajectory"]["ate_mm"] and live["ate_mm"] < 3.0
    assert rep["config"]["mode"] == "live-realtime"
    rows = (out / "live_frames.csv").read_text().splitlines()
    assert len(rows) == live["frames_in"] + 1
    diag = json.loads((out / "logs" / "diagnostics.json").read_text())
    fus = diag["lapnav/fusion_node"]
    assert fus["level"] == 0 and fus["message"].startswith("tracking")
    # every processed depth frame gave a pose (but the first when a newer one came in while fusion warmed up at
    # the camera's size: then dropped as stale), or its image had one already; the images posed from the image
    # alone (track_images) come on top, each stamp once
    processed, image_poses = int(fus["values"]["processed"]), int(float(fus["values"]["image_poses"]))
    assert image_poses > 0 and live["poses_out"] >= processed - 1, (processed, image_poses, live)
    assert live["poses_out"] <= processed + image_poses, (processed, image_poses, live)
    # a young map that restarted (restart_within) leaves its poses out of the ATE, at most restart_within + 1 each
    assert live["map_restarts"] == int(float(fus["values"]["map_restarts"]))
    assert 0 <= live["poses_discarded"] <= live["map_restarts"] * 6


def test_diagnostics_line_names_rates_drops_and_state():
    from lapnav_ros.cli.diagnostics import format_status

    st = {
        "level": 1,
        "message": "lost: inlier fraction 0.10 < 0.25",
        "values": {
            "input_hz /stereo/depth": "9.80",
            "input_hz /stereo/left/image_rect": "20.00",
            "processed_hz": "9.70",
            "latency_p50_ms": "95.0",
            "latency_max_ms": "130.0",
            "drops_stale": "3",
            "drops_unmatched": "0",
            "drops_invalid": "1",
        },
    }
    line = format_status("lapnav/fusion_node", st)
    assert line.startswith("fusion_node") and "WARN" in line and "stereo/depth 9.80/s" in line
    assert "left/image_rect 20.00/s" in line and "stale 3" in line and "invalid 1" in line
    assert "unmatched" not in line and line.endswith("lost: inlier fraction 0.10 < 0.25")
